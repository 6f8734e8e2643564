"""The report's verdicts: each rule on cases whose answer is known, every paper-scale figure keyed
by a row the summaries write, and a rendered summary where every row is a verdict."""

from pathlib import Path

import pytest
from scipy.stats import ttest_ind_from_stats

from ignota.experiments import bayesian_pomdp as bp
from ignota.experiments import policy_search as ps
from ignota.experiments import verdicts
from ignota.experiments.registry import Experiment, Section
from ignota.experiments.runner import render_report


def test_a_thesis_row_agrees_disagrees_or_needs_runs():
    assert verdicts.matches_row(0.3, 10)["verdict"] == "agrees"
    assert verdicts.matches_row(0.01, 10)["verdict"] == "disagrees"
    assert verdicts.matches_row(0.01, 2)["verdict"] == "disagrees"  # significant even with few runs
    assert verdicts.matches_row(0.3, 2)["verdict"] == "not enough runs (2)"
    assert verdicts.matches_row(None, 0) == {"verdict": "not enough runs (0)", "p": None, "n": 0}
    # the p of the chapter 5 rows: ours -9.32 (2.54, 39 runs) against the thesis' -7.62 (2.20, 39)
    p = ttest_ind_from_stats(-9.32, 2.54, 39, -7.62, 2.20, 39, equal_var=False).pvalue
    assert verdicts.matches_row(p, 39)["verdict"] == "disagrees"


def test_a_claim_needs_its_direction_and_the_thesis_run_count():
    assert verdicts.claim(3.0, 0.001, 5, 30)["verdict"] == "agrees"
    assert verdicts.claim(-3.0, 0.001, 5, 30)["verdict"] == "disagrees"
    assert verdicts.claim(0.5, 0.6, 5, 30)["verdict"] == "not enough runs (5)"
    assert verdicts.claim(0.5, 0.6, 30, 30)["verdict"] == "disagrees"  # as many runs as the thesis, no effect


def test_counts_by_fisher_exact_test():
    assert verdicts.counts(0, 4, 34, 40)["verdict"] == "disagrees"  # 0 of 4 against 34 of 40
    assert verdicts.counts(4, 4, 34, 40)["verdict"] == "agrees"
    assert verdicts.counts(0, 2, 0, 40)["verdict"] == "not enough runs (2)"
    assert verdicts.counts(0, 0, 0, 40)["verdict"] == "not enough runs (0)"


def test_every_paper_figure_has_a_command_and_the_rows_find_theirs(tmp_path):
    for experiment, rows in verdicts.paper_results()["results"].items():
        for key, fig in rows.items():
            assert fig["command"] and fig["verdict"], (experiment, key)
    cfg = ps.PolicySearchConfig.paper()
    for summarise in (ps._summarise_5_3, ps._summarise_5_4, ps._summarise_5_5):
        for row in summarise("paper", {}, tmp_path, cfg).summary_rows:
            assert verdicts.paper_figure(row["experiment"], row.get("key", row["quantity"])), row["quantity"]
    assert verdicts.paper_figure("fig-6.1", "mean return VBEM - BAPOMDP, first 10 episodes (Tiger)")
    assert bp.TigerConfig.for_scale("quick").episodes == bp.TigerConfig.paper().episodes


def _section(rows):
    return Section(markdown="x", summary_rows=rows)


def test_the_summary_has_a_verdict_on_every_row_and_the_paper_figure_beside_it():
    e = Experiment(name="table-5.4", chapter="ch5", title="t", units=lambda s: [], summarise=None)
    rows = [{"experiment": "table-5.4", "quantity": "m-maze: sharing beats no-sharing", "ours": "t = 2.1",
             "thesis": "significant", **verdicts.claim(2.1, 0.09, 4, 30)},
            {"experiment": "table-5.4", "quantity": "an old row", "ours": 1.0, "thesis": 1.0, "agrees": None},
            {"experiment": "table-5.4", "quantity": "a flag row", "ours": 1.0, "thesis": 1.0, "agrees": True}]
    text = render_report([(e, _section(rows))], "quick", Path("."))
    summary = text.split("## Summary")[1].split("## Chapter")[0]
    body = [line for line in summary.splitlines() if line.startswith("| table-5.4")]
    assert len(body) == 3 and "n/a" not in summary
    assert "not enough runs (4) | 0.09 | t = 20.23 | agrees (n = 30, p = 5e-05) | `ignota reproduce table-5.4 --scale paper`" in body[0]
    assert "| not enough runs (0) |" in body[1] and "not recorded" in body[1]
    assert "| agrees |" in body[2]
