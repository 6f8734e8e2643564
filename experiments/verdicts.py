"""Verdicts for the report's summary rows: each claim of the thesis tested with the statistic the
paper-scale run uses, answered "agrees", "disagrees" or "not enough runs (n)".

Rules (:data:`RULES` is printed above the summary table):

- a row of the thesis (ours equals its mean; Welch's t-test on our runs against its printed mean,
  sd and run count): ``p <= ALPHA`` disagrees; otherwise agrees, once there are at least
  :data:`MIN_RUNS` runs;
- a comparison the thesis reports as significant (A beats B; Welch's t-test, two-sided): ``p <=
  ALPHA`` in the thesis' direction agrees, in the other direction disagrees; no significant
  difference disagrees only with at least the thesis' own number of runs, else it is not enough runs;
- counts (runs that reach the optimum; Fisher's exact test against the thesis' k of N): as a row;
- an exact value against a reference (no randomness): within the tolerance agrees, else disagrees.

Each verdict is a dict ``{"verdict", "p", "n"}`` that a summary row carries (``row.update(...)``).
"""

from __future__ import annotations

import math

__all__ = ["ALPHA", "MIN_RUNS", "RULES", "matches_row", "claim", "counts", "exact", "from_flag", "paper_figure", "paper_results"]

ALPHA = 0.05
MIN_RUNS = 3

RULES = (f"Verdicts test each claim with the statistic of the paper-scale run, at {ALPHA}: a thesis row by "
         f"Welch's t-test against its printed mean, sd and runs (disagrees if p <= {ALPHA}, agrees otherwise "
         f"with at least {MIN_RUNS} runs); a comparison the thesis found significant by Welch's t-test "
         "between our two arms (agrees if significant its way, disagrees if significant the other way or "
         "not significant with the thesis' run count); counts by Fisher's exact test; exact values by "
         "their tolerance. \"not enough runs (n)\" says the test could not decide with the n runs made.")


def _not_enough(n: int, p: float | None = None) -> dict:
    return {"verdict": f"not enough runs ({n})", "p": p, "n": n}


def matches_row(p: float | None, n: int) -> dict:
    """Ours against a thesis row: ``p`` from Welch's test of our ``n`` runs against the row."""
    if p is None or not math.isfinite(p) or n < 2:
        return _not_enough(n, p)
    if p <= ALPHA:
        return {"verdict": "disagrees", "p": p, "n": n}
    if n < MIN_RUNS:
        return _not_enough(n, p)
    return {"verdict": "agrees", "p": p, "n": n}


def claim(t: float | None, p: float | None, n: int, thesis_runs: int) -> dict:
    """The thesis' "A beats B" with Welch's ``t`` (A minus B) and two-sided ``p``; ``n`` is the
    smaller arm's run count, ``thesis_runs`` the thesis' own (smaller arm)."""
    if p is None or t is None or not math.isfinite(p) or n < 2:
        return _not_enough(n, p)
    if p <= ALPHA:
        return {"verdict": "agrees" if t > 0 else "disagrees", "p": p, "n": n}
    if n >= thesis_runs:
        return {"verdict": "disagrees", "p": p, "n": n}
    return _not_enough(n, p)


def counts(k: int, n: int, thesis_k: int, thesis_n: int) -> dict:
    """Our ``k`` of ``n`` runs against the thesis' ``thesis_k`` of ``thesis_n`` (Fisher's exact test)."""
    from scipy.stats import fisher_exact

    if n < 1:
        return _not_enough(n)
    p = float(fisher_exact([[k, n - k], [thesis_k, thesis_n - thesis_k]]).pvalue)
    return matches_row(p, n)


def exact(ok: bool) -> dict:
    """A deterministic check (a value within its tolerance of a reference)."""
    return {"verdict": "agrees" if ok else "disagrees", "p": None, "n": None}


def from_flag(agrees: bool | None, n: int | None = None) -> dict:
    """A row that only says whether it agrees (True/False) or could not tell (None)."""
    if agrees is None:
        return _not_enough(n or 0)
    return {"verdict": "agrees" if agrees else "disagrees", "p": None, "n": n}


def paper_results() -> dict:
    """The whole of ``experiments/paper_results.json`` (read from disk at each call)."""
    import json
    from pathlib import Path

    return json.loads(Path(__file__).with_name("paper_results.json").read_text())


_PAPER: dict | None = None


def paper_figure(experiment: str, key: str) -> dict | None:
    """The paper-scale result of one summary row (``experiments/paper_results.json``): ``{"ours",
    "verdict", "p", "n", "source", "command"}``, or None where none is recorded."""
    global _PAPER
    if _PAPER is None:
        _PAPER = paper_results()["results"]
    return _PAPER.get(experiment, {}).get(key)
