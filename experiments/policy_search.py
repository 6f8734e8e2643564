"""Thesis chapter 5: model-free population-based policy search, Tables 5.3, 5.4 and 5.5.

Each unit is one population simulated annealing run (:func:`ignota.policies.annealing.population_annealing`)
on one world with one operator mix. Per run we keep the estimated return of every member of the
final population and the exact value (linear solve over world state x internal state, episodes
cut at the 1000-step limit as in the runs) of the member with the best estimate.

Reading of the thesis' columns. "Best, worst, mean and standard deviation of the estimated
return in the final population" over ``RUNS`` runs: we take one number per run, the estimated
return of the best member of its final population, and report the maximum, minimum, mean and
sample standard deviation over runs (for Small Maze with 3 runs, -12.5, -12.6, -12.6 reproduce the
printed -12.57 and 0.06 exactly). The exact values of the same controllers are reported beside
them, since a 10-episode estimate kept as the quality of the incumbent is biased upward.
Beside it the caption's reading ("the mean and standard deviation of the estimated return in the
final population"): each run's final-population mean, its mean and sd over runs
(:func:`caption_summary`); on Table 5.4's Load/Unload rows at the thesis' run counts this reading
matches the thesis' no-cloning level (-10.88 against -10.09) where the per-run best does not
(-4.31), and only it reproduces "cloning helps" (docs/chapter5_paper_tables.md).

Significance: Welch's t-test at 0.05 on the per-run numbers for the claims of 5.4 (cloning
helps) and 5.5 (GAPS with cloning beats GAPS without; the GAPS/perturbation hybrid beats GAPS),
and a Welch test of our runs against the thesis' printed mean, sd and runs; the report's verdicts
(:mod:`ignota.experiments.verdicts`) come from these tests. The quick scale runs the thesis'
per-run protocol with about a tenth of its runs, on the Load/Unload and M-Maze rows of population
10 (a Small Maze run takes 400-600 s, a Tunnels run about 1800 s).
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ignota.models import TabularPOMDP

from . import verdicts
from .registry import Experiment, Section, Unit, check_scale, register

__all__ = [
    "PolicySearchConfig",
    "annealing_run",
    "bounds_run",
    "random_controller_returns",
    "run_policy_search",
    "population_means",
    "caption_summary",
    "TABLE_5_3",
    "TABLE_5_4",
    "TABLE_5_5",
    "PAPER_STORES",
    "stored_results",
    "paper_tables",
    "write_paper_tables",
    "run_paper_stores",
    "table_5_3_results",
    "paper_verdict_rows",
    "update_paper_results",
    "CLAIMS_5_3",
]

# (world, population, runs, best, worst, mean, sd, optimal) as printed in Table 5.3
TABLE_5_3 = [
    ("load-unload", 10, 30, -4.3, -12.9, -5.36, 1.57, -4.0),
    ("m-maze", 10, 39, -4.0, -14.4, -7.62, 2.20, -4.0),
    ("m-maze", 20, 39, -4.0, -12.2, -7.76, 2.04, -4.0),
    ("m-maze", 40, 40, -4.0, -10.8, -6.67, 1.79, -4.0),
    ("m-maze", 80, 7, -4.0, -8.4, -5.91, 1.69, -4.0),
    ("small-maze", 10, 30, -13.0, -27.2, -17.52, 3.39, -12.0),
    ("small-maze", 20, 27, -12.0, -20.3, -15.80, 3.22, -12.0),
    ("small-maze", 40, 3, -12.5, -12.6, -12.57, 0.06, -12.0),
    ("small-maze-stochastic", 10, 28, -12.3, -26.3, -17.17, 3.34, -10.0),
    ("tunnels", 10, 30, -38.4, -101.3, -57.41, 14.58, -33.0),
]
# (world, variant, population, runs, max, min, mean, sd); variants name operator mixes below
TABLE_5_4 = [
    ("load-unload", "sharing", 10, 30, -4.3, -12.9, -5.36, 1.57),
    ("load-unload", "no-sharing", 10, 35, -4.9, -14.0, -10.09, 3.33),
    ("m-maze", "sharing", 10, 39, -4.0, -14.4, -7.62, 2.20),
    ("m-maze", "no-sharing", 10, 30, -7.7, -13.7, -9.86, 1.48),
]
TABLE_5_5 = [
    ("m-maze", "gaps-no-sharing", 10, 23, -4.0, -9.2, -6.25, 1.49),
    ("m-maze", "gaps", 10, 26, -4.0, -6.9, -5.14, 0.81),
    ("m-maze", "gaps-perturbation", 10, 25, -4.0, -6.8, -4.69, 0.86),
]
#: operator probabilities (cloning, jumping, gaps); perturbation has the rest (5.5)
VARIANTS = {
    "sharing": (0.10, 0.05, 0.0),
    "no-sharing": (0.0, 0.05, 0.0),
    "gaps-no-sharing": (0.0, 0.05, 0.95),
    "gaps": (0.10, 0.05, 0.85),
    "gaps-perturbation": (0.10, 0.05, 0.425),
}
VARIANT_NAMES = {
    "sharing": "Information sharing", "no-sharing": "No information sharing",
    "gaps-no-sharing": "GAPS, no information sharing", "gaps": "GAPS", "gaps-perturbation": "GAPS and perturbation",
}
#: the worlds of the quick scale (one run of the thesis' protocol takes 10-40 s of CPU there)
QUICK_WORLDS = ("load-unload", "m-maze")
#: bounds quoted in 5.4: (random controllers, oracle)
BOUNDS = {"small-maze-stochastic": (-681.3, -10.0), "tunnels": (-917.8, -33.0)}


@dataclass
class PolicySearchConfig:
    """The annealing protocol shared by every run of the three tables (thesis 5.5)."""

    proposals: int = 1000
    """Proposals per individual per temperature step."""
    episodes: int = 10
    """Episodes per return estimate."""
    initial_temperature: float = 100.0
    final_temperature: float = 0.001
    cooling: float = 0.9
    max_steps: int = 1000
    tau: float = 1.0
    """Boltzmann temperature of the controllers (not given in the thesis)."""
    gaps_step_size: float = 0.001
    """GAPS step size alpha (not given in the thesis)."""
    cloning_source: str = "iteration-start"
    """Whom cloning copies (see :class:`~ignota.policies.annealing.AnnealingConfig`)."""
    reestimate: bool = False
    """Re-estimate the incumbent's return at every proposal (Algorithm 5.1 read literally;
    see :class:`~ignota.policies.annealing.AnnealingConfig`)."""
    acceptance: str = "text"
    """Acceptance rule of worse proposals (``"text"``, ``"printed"``, ``"metropolis"``; see
    :class:`~ignota.policies.annealing.AnnealingConfig`)."""
    gaps_update: str = "episode"
    """GAPS step after every episode (``"episode"``, default since 2026-12-25) or along the batch
    average (``"batch"``)."""
    runs_fraction: float = 1.0
    """Fraction of the thesis' number of runs to do (at least 2 per row)."""
    population_override: int | None = None
    """Use this population size for every row (quick scale) instead of the thesis' sizes."""

    @classmethod
    def paper(cls) -> "PolicySearchConfig":
        return cls()

    @classmethod
    def quick(cls) -> "PolicySearchConfig":
        """Tiny runs that only show the pipeline works (tests, notebooks)."""
        return cls(proposals=12, episodes=4, cooling=0.4, runs_fraction=0.0, population_override=4)

    @classmethod
    def fewer_runs(cls) -> "PolicySearchConfig":
        """The thesis' per-run protocol with a tenth of its runs (at least 2 per row): the quick scale
        of ``ignota reproduce``."""
        return cls(runs_fraction=0.1)

    @classmethod
    def for_scale(cls, scale: str) -> "PolicySearchConfig":
        return cls.fewer_runs() if check_scale(scale) == "quick" else cls.paper()

    def runs(self, thesis_runs: int) -> int:
        return max(2, int(round(thesis_runs * self.runs_fraction)))

    def population(self, thesis_population: int) -> int:
        return self.population_override or thesis_population


def _seed(*parts) -> int:
    h = 1469598103934665603
    for part in parts:
        for ch in str(part):
            h = ((h ^ ord(ch)) * 1099511628211) % (1 << 61)
    return h


def annealing_run(world: str, population: int, cloning: float, jumping: float, gaps: float, seed: int,
                  config: dict) -> dict:
    """One population annealing run (a Unit): final estimated returns, sizes, exact values."""
    from ignota.models.worlds import make_world
    from ignota.policies.annealing import AnnealingConfig, population_annealing
    from ignota.policies.fsc_evaluation import fsc_value
    from ignota.policies.rollout import set_threads

    torch.set_num_threads(1)
    set_threads(1)
    cfg = PolicySearchConfig(**{**_LATER_FIELDS, **config})
    pomdp = make_world(world)
    acfg = AnnealingConfig(population=population, proposals=cfg.proposals, episodes=cfg.episodes,
                           cloning=cloning, jumping=jumping, gaps=gaps,
                           initial_temperature=cfg.initial_temperature, final_temperature=cfg.final_temperature,
                           cooling=cfg.cooling, max_steps=cfg.max_steps, tau=cfg.tau, gaps_step_size=cfg.gaps_step_size,
                           reestimate=cfg.reestimate, cloning_source=cfg.cloning_source,
                           acceptance=cfg.acceptance, gaps_update=cfg.gaps_update)
    cpu0 = time.process_time()
    result = population_annealing(pomdp, acfg, torch.Generator().manual_seed(seed), progress=False)
    cpu_seconds = time.process_time() - cpu0
    best = result.best_index
    member = result.population.member(best)
    with torch.no_grad():
        exact = float(fsc_value(pomdp, member, horizon=cfg.max_steps))
        try:
            exact_inf = float(fsc_value(pomdp, member))
        except ValueError:
            exact_inf = None
        # every member's truncated exact value, for the caption's (population) reading
        exact_all = [float(fsc_value(pomdp, m, horizon=cfg.max_steps)) for m in result.population.members()]
    out = result.to_json()
    out.update({
        "world": world, "population": population, "seed": seed, "cpu_seconds": cpu_seconds,
        "best_exact_value": exact, "best_exact_value_infinite_horizon": exact_inf, "exact_values": exact_all,
        "history": [{k: h[k] for k in ("temperature", "acceptance_rate", "best_estimated_return",
                                       "mean_estimated_return", "env_steps")} for h in result.history],
    })
    return out


def random_controller_returns(pomdp: TabularPOMDP, seed: int, controllers: int = 1000, episodes: int = 10,
                              max_steps: int = 1000) -> torch.Tensor:
    """Mean return per controller of ``controllers`` random 1-5-state controllers (sizes uniform
    on 1..5, weights U[0.1, 2]), ``episodes`` episodes each, one thread, from ``seed`` (5.4's
    random-controller bound)."""
    from ignota.policies.fsc import FSCPopulation
    from ignota.policies.rollout import rollout, set_threads

    torch.set_num_threads(1)
    set_threads(1)
    gen = torch.Generator().manual_seed(seed)
    sizes = torch.randint(1, 6, (controllers,), generator=gen)
    a, o = pomdp.num_actions, pomdp.num_observations
    aw = 0.1 + 1.9 * torch.rand(controllers, 5, a, generator=gen, dtype=torch.float64)
    tw = 0.1 + 1.9 * torch.rand(controllers, 5, o, 5, generator=gen, dtype=torch.float64)
    mask = torch.arange(5)[None, :] < sizes[:, None]
    aw = aw * mask[:, :, None]
    tw = tw * (mask[:, :, None, None] & mask[:, None, None, :])
    res = rollout(pomdp, FSCPopulation(aw, tw, sizes), episodes, gen, max_steps=max_steps)
    return res.mean_returns(controllers)


def bounds_run(world: str, seed: int, controllers: int = 1000, episodes: int = 10, max_steps: int = 1000) -> dict:
    """The bounds of 5.4: mean return of ``controllers`` random 1-5-state controllers (weights
    U[0.1, 2], ``episodes`` episodes each) and the oracle (optimal MDP policy, exact value)."""
    from ignota.models.worlds import make_world
    from ignota.policies.value_iteration import expected_return, value_iteration

    pomdp = make_world(world)
    per = random_controller_returns(pomdp, seed, controllers, episodes, max_steps)
    vi = value_iteration(pomdp)
    return {
        "world": world, "random_mean": float(per.mean()), "random_se": float(per.std() / math.sqrt(controllers)),
        "oracle": expected_return(vi, pomdp.initial_belief), "controllers": controllers, "episodes": episodes,
    }


def run_policy_search(world: str, population: int = 10, runs: int = 1, variant: str = "sharing",
                      config: PolicySearchConfig | None = None, seed: int = 0) -> list[dict]:
    """Notebook entry point: ``runs`` annealing runs of one table row (thesis 5.5 protocol)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    config = config or PolicySearchConfig()
    c, j, g = VARIANTS[variant]
    return [annealing_run(world, population, c, j, g, _seed(seed, world, population, variant, r), asdict(config))
            for r in range(runs)]


# --------------------------------------------------------------------------- units
#: config fields added after results were stored, with the value they had before: left out of a
#: unit's kwargs at that value, so stored runs stay current (the runner compares kwargs)
_LATER_FIELDS = {"acceptance": "text", "gaps_update": "batch"}
"""Each field's value when it was absent: a unit that omits it ran with that value, whatever the
default is now (``gaps_update``'s default became ``"episode"`` on 2026-12-25)."""


def _unit_config(cfg: PolicySearchConfig, gaps: float = 1.0) -> dict:
    """``cfg`` as a unit's kwargs: later fields left out at their old values, and ``gaps_update``
    left out of runs without GAPS proposals (``gaps == 0``), which it cannot change."""
    return {k: v for k, v in asdict(cfg).items()
            if not (k in _LATER_FIELDS and v == _LATER_FIELDS[k]) and not (k == "gaps_update" and gaps == 0)}


def _row_units(prefix: str, world: str, variant: str, population: int, runs: int, cfg: PolicySearchConfig) -> list[Unit]:
    c, j, g = VARIANTS[variant]
    pop = cfg.population(population)
    return [Unit(f"{prefix}-{world}-{variant}-pop{pop}-run{r}", annealing_run,
                 dict(world=world, population=pop, cloning=c, jumping=j, gaps=g,
                      seed=_seed(world, pop, variant, r), config=_unit_config(cfg, g)))
            for r in range(cfg.runs(runs))]


def _units_5_3(scale: str, config: PolicySearchConfig | None = None) -> list[Unit]:
    cfg = config or PolicySearchConfig.for_scale(scale)
    rows = TABLE_5_3 if scale == "paper" else [r for r in TABLE_5_3 if r[1] == 10 and r[0] in QUICK_WORLDS]
    units = []
    for world, pop, runs, *_ in rows:
        units += _row_units("t53", world, "sharing", pop, runs, cfg)
    for world in BOUNDS:
        n = 1000 if scale == "paper" else 50
        units.append(Unit(f"bounds-{world}", bounds_run, dict(world=world, seed=_seed("bounds", world), controllers=n)))
    return units


def _units_5_4(scale: str, config: PolicySearchConfig | None = None) -> list[Unit]:
    cfg = config or PolicySearchConfig.for_scale(scale)
    units = []
    for world, variant, pop, runs, *_ in TABLE_5_4:
        units += _row_units("t54", world, variant, pop, runs, cfg)
    return units


def _units_5_5(scale: str, config: PolicySearchConfig | None = None) -> list[Unit]:
    cfg = config or PolicySearchConfig.for_scale(scale)
    units = []
    for world, variant, pop, runs, *_ in TABLE_5_5:
        units += _row_units("t55", world, variant, pop, runs, cfg)
    return units


# --------------------------------------------------------------------------- summaries
def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "best": None, "worst": None, "mean": None, "sd": None}
    return {"n": int(v.size), "best": float(v.max()), "worst": float(v.min()), "mean": float(v.mean()),
            "sd": float(v.std(ddof=1)) if v.size > 1 else 0.0}


def _collect(results: dict[str, dict], prefix: str, world: str, variant: str, pop: int) -> list[dict]:
    head = f"{prefix}-{world}-{variant}-pop{pop}-run"
    return [r for k, r in sorted(results.items()) if k.startswith(head)]


def _welch_vs_thesis(ours: dict, mean: float, sd: float, n: int) -> float | None:
    from scipy.stats import ttest_ind_from_stats

    if ours["n"] < 2 or ours["sd"] is None:
        return None
    if ours["sd"] == 0 and sd == 0:
        return 1.0 if ours["mean"] == mean else 0.0
    return float(ttest_ind_from_stats(ours["mean"], ours["sd"], ours["n"], mean, sd, n, equal_var=False).pvalue)


def _welch(a: list[float], b: list[float]) -> tuple[float | None, float | None]:
    """(t, two-sided p) of Welch's test, a minus b."""
    from scipy.stats import ttest_ind_from_stats

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.size < 2 or b.size < 2 or (a.std() == 0 and b.std() == 0):
        return None, None
    # from the moments: the same test as ttest_ind, without its warning when one arm is constant
    # (every run's best at the optimum -4.0, as happens on M-Maze)
    res = ttest_ind_from_stats(a.mean(), a.std(ddof=1), a.size, b.mean(), b.std(ddof=1), b.size, equal_var=False)
    return float(res.statistic), float(res.pvalue)


def _f(x, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _figure(path: Path, labels: list[str], ours: list[dict], thesis: list[tuple[float, float]], title: str) -> Path:
    from ignota.experiments.plotting import new_figure, save_figure

    fig, ax = new_figure(figsize=(max(5, 1.2 * len(labels)), 3.5))
    x = np.arange(len(labels))
    ax.errorbar(x - 0.12, [t[0] for t in thesis], yerr=[t[1] for t in thesis], fmt="s", label="thesis", capsize=3)
    ax.errorbar(x + 0.12, [o["mean"] if o["mean"] is not None else np.nan for o in ours],
                yerr=[o["sd"] or 0 for o in ours], fmt="o", label="ours (estimated)", capsize=3)
    ax.set_xticks(x, labels, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("return of the best final controller")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def _row_summary(rows_in: list[dict]) -> tuple[dict, dict, dict]:
    est = _stats([r["best_estimated_return"] for r in rows_in])
    exact = _stats([r["best_exact_value"] for r in rows_in])
    pooled = _stats([q for r in rows_in for q in r["estimated_returns"]])
    return est, exact, pooled


def population_means(rows_in: list[dict]) -> list[float]:
    """The caption's reading of Tables 5.3-5.5 ("the mean ... of the estimated return in the final
    population"): one number per run, the mean estimated return over its final population."""
    return [float(np.mean(r["estimated_returns"])) for r in rows_in]


def caption_summary(rows_in: list[dict]) -> dict:
    """The caption's reading, per run and pooled: ``per_run`` (stats over runs of each run's
    population mean), ``within_sd`` (mean over runs of each run's population sd), ``pooled`` (stats
    over every final member of every run) and ``exact`` (stats over runs of each run's mean exact
    value of its members, when the run stored them: ``exact_values``)."""
    within = [float(np.std(r["estimated_returns"], ddof=1)) for r in rows_in if len(r["estimated_returns"]) > 1]
    exact = [float(np.mean(r["exact_values"])) for r in rows_in if r.get("exact_values")]
    return {"per_run": _stats(population_means(rows_in)), "within_sd": float(np.mean(within)) if within else None,
            "pooled": _stats([q for r in rows_in for q in r["estimated_returns"]]), "exact": _stats(exact)}


def _summarise_5_3(scale: str, results: dict[str, dict], out_dir: Path, config: PolicySearchConfig | None = None,
                   table=TABLE_5_3) -> Section:
    cfg = config or PolicySearchConfig.for_scale(scale)
    lines = ["### Table 5.3: scalability (perturbation, jumping, cloning)", "",
             "Per run: the estimated return of the best member of the final population (our best, worst, "
             "mean and sd over runs), and that controller's exact value (1000-step limit). Thesis in brackets.", "",
             "Caption's reading beside it: each run's final-population mean (mean and sd over runs), the sd "
             "within a population (mean over runs), the members' exact values where stored.", "",
             "| world | pop. | runs | best | worst | mean | sd | exact mean | exact sd | optimal | Welch p vs thesis "
             "| pop. mean | pop. mean sd | within sd | pop. exact mean | Welch p vs thesis (caption) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    data, rows, labels, ours, thesis = {}, [], [], [], []
    for world, pop, runs, best, worst, mean, sd, optimal in table:
        p = cfg.population(pop)
        got = _collect(results, "t53", world, "sharing", p)
        key = f"{world} pop {pop}: mean best estimated return"
        if not got:
            lines.append(f"| {world} | {pop} | 0 [{runs}] | not run at this scale [{best}] | [{worst}] | [{mean}] "
                         f"| [{sd}] | | | {optimal} | | [{mean}] | | [{sd}] | | |")
            rows.append({"experiment": "table-5.3", "quantity": key, "ours": None, "thesis": mean,
                         **verdicts.matches_row(None, 0)})
            continue
        est, exact, pooled = _row_summary(got)
        cap = caption_summary(got)
        pval = _welch_vs_thesis(est, mean, sd, runs)
        pval_cap = _welch_vs_thesis(cap["per_run"], mean, sd, runs)
        # only the thesis' protocol (the same population) is compared with its row
        agrees = None if (pval is None or p != pop) else pval > 0.05
        verdict = verdicts.matches_row(pval if p == pop else None, est["n"] if p == pop else 0)
        lines.append(f"| {world} | {p} [{pop}] | {est['n']} [{runs}] | {_f(est['best'], 1)} [{best}] | {_f(est['worst'], 1)} [{worst}] "
                     f"| {_f(est['mean'])} [{mean}] | {_f(est['sd'])} [{sd}] | {_f(exact['mean'])} | {_f(exact['sd'])} | {optimal} "
                     f"| {_f(pval, 3)} | {_f(cap['per_run']['mean'])} [{mean}] | {_f(cap['per_run']['sd'])} "
                     f"| {_f(cap['within_sd'])} [{sd}] | {_f(cap['exact']['mean'])} | {_f(pval_cap, 3)} |")
        data[f"{world}-pop{p}"] = {"estimated": est, "exact": exact, "final_population": pooled, "welch_p_vs_thesis": pval,
                                   "caption": cap, "welch_p_vs_thesis_caption": pval_cap,
                                   "seconds_mean": float(np.mean([r["seconds"] for r in got])),
                                   "env_steps_mean": float(np.mean([r["env_steps"] for r in got]))}
        rows.append({"experiment": "table-5.3", "key": key, "ours": est["mean"], "thesis": mean, "agrees": agrees,
                     "quantity": key if p == pop else f"{key} (ours: pop {p})", **verdict})
        labels.append(f"{world}\npop {p}")
        ours.append(est)
        thesis.append((mean, sd))
    lines += _population_claims(results, cfg, table, data, rows)
    if any(f"bounds-{world}" in results for world in BOUNDS):
        lines += ["", "Bounds quoted in 5.4 (random: mean over random 1-5-state controllers, 10 episodes each; "
                  "oracle: optimal policy of the underlying MDP, exact):", "",
                  "| world | random controllers | thesis | oracle | thesis |", "|---|---|---|---|---|"]
    for world, (rand_t, oracle_t) in BOUNDS.items():
        b = results.get(f"bounds-{world}")
        if b is None:
            continue
        lines.append(f"| {world} | {b['random_mean']:.1f} ± {b['random_se']:.1f} ({b['controllers']} controllers) "
                     f"| {rand_t} | {b['oracle']:.2f} | {oracle_t} |")
        data[f"bounds-{world}"] = b
        oracle_ok = abs(b["oracle"] - oracle_t) < 1.0
        random_ok = abs(b["random_mean"] - rand_t) < 0.1 * abs(rand_t)
        rows.append({"experiment": "table-5.3", "quantity": f"{world}: oracle return", "ours": b["oracle"],
                     "thesis": oracle_t, "agrees": oracle_ok, **verdicts.exact(oracle_ok)})
        rows.append({"experiment": "table-5.3", "quantity": f"{world}: random controllers (within 10%)",
                     "ours": b["random_mean"], "thesis": rand_t, "agrees": random_ok,
                     **verdicts.from_flag(random_ok, b["controllers"])})
    lines += _timing_lines(results, "t53")
    if scale == "quick":
        lines += ["", _QUICK_NOTE]
    figures = []
    if ours:
        out_dir.mkdir(parents=True, exist_ok=True)
        figures.append(_figure(out_dir / "table_5_3.png", labels, ours, thesis, "Table 5.3"))
    return Section("\n".join(lines), data, figures, rows)


#: Table 5.3's claim (5.5: "increased population size is associated with improvement in the mean
#: policy and decreased variance across the population"): (world, larger, smaller) populations; the
#: pairs marked True (the extremes) are the summary's verdict rows, the others are shown only
CLAIMS_5_3 = [("m-maze", 20, 10, False), ("m-maze", 40, 20, False), ("m-maze", 80, 40, False), ("m-maze", 80, 10, True),
              ("small-maze", 20, 10, False), ("small-maze", 40, 20, False), ("small-maze", 40, 10, True)]


def _population_claims(results: dict[str, dict], cfg: PolicySearchConfig, table, data: dict, rows: list) -> list[str]:
    """Welch's tests of Table 5.3's population claim for each pair of :data:`CLAIMS_5_3` whose two rows
    have runs: the larger population minus the smaller under the per-run-best reading, the caption's
    (population means) and the sd within a population (smaller minus larger: positive when the larger
    population is less spread), beside the same test on the thesis' printed figures."""
    from scipy.stats import ttest_ind_from_stats

    printed = {(w, pop): (mean, sd, runs) for w, pop, runs, _b, _w, mean, sd, _o in table}
    lines = []
    for world, big, small, verdict_row in CLAIMS_5_3:
        if cfg.population(big) == cfg.population(small):
            continue
        got = {pop: _collect(results, "t53", world, "sharing", cfg.population(pop)) for pop in (big, small)}
        if not got[big] or not got[small] or (world, big) not in printed or (world, small) not in printed:
            continue
        t_e, p_e = _welch([r["best_estimated_return"] for r in got[big]], [r["best_estimated_return"] for r in got[small]])
        t_c, p_c = _welch(population_means(got[big]), population_means(got[small]))
        within = {pop: [float(np.std(r["estimated_returns"], ddof=1)) for r in got[pop] if len(r["estimated_returns"]) > 1]
                  for pop in (big, small)}
        t_w, p_w = _welch(within[small], within[big])
        (m1, s1, n1), (m0, s0, n0) = printed[(world, big)], printed[(world, small)]
        thesis = ttest_ind_from_stats(m1, s1, n1, m0, s0, n0, equal_var=False)
        t_t, p_t = float(thesis.statistic), float(thesis.pvalue)
        holds = None if p_e is None else bool(p_e < 0.05 and t_e > 0)
        holds_cap = None if p_c is None else bool(p_c < 0.05 and t_c > 0)
        if not lines:
            lines = ["", "Population size (5.5: larger populations improve the mean policy and decrease the variance "
                     "across the population). Welch's t-test, two-sided, 0.05, larger population minus smaller; "
                     "`within sd`: each run's sd inside its population, smaller minus larger; `thesis`: the same "
                     "test on the thesis' printed mean, sd and runs:", "",
                     "| world | claim | runs | t (per-run best) | p (per-run best) | holds | t (caption) | p (caption) "
                     "| holds (caption) | t (within sd) | p (within sd) | t (thesis) | p (thesis) |",
                     "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        lines.append(f"| {world} | pop {big} > pop {small} | {len(got[big])} [{n1}], {len(got[small])} [{n0}] "
                     f"| {_f(t_e)} | {_f(p_e, 4)} | {holds} | {_f(t_c)} | {_f(p_c, 4)} | {holds_cap} | {_f(t_w)} "
                     f"| {_f(p_w, 4)} | {_f(t_t)} | {_f(p_t, 4)} |")
        data[f"claim-{world}-pop{big}-vs-pop{small}"] = {
            "world": world, "larger": big, "smaller": small, "t_estimated": t_e, "p_estimated": p_e, "holds": holds,
            "t_caption": t_c, "p_caption": p_c, "holds_caption": holds_cap, "t_within_sd": t_w, "p_within_sd": p_w,
            "t_thesis": t_t, "p_thesis": p_t}
        if verdict_row:
            n = min(len(got[big]), len(got[small]))
            for suffix, t, p, h in (("", t_e, p_e, holds), (" (caption: population means)", t_c, p_c, holds_cap)):
                rows.append({"experiment": "table-5.3", "quantity": f"{world}: pop {big} beats pop {small}{suffix}",
                             "ours": "-" if t is None else f"t = {t:.2f}", "thesis": f"t = {t_t:.2f}", "agrees": h,
                             **verdicts.claim(t, p, n, min(n0, n1))})
    return lines


_QUICK_NOTE = ("_Quick scale: the thesis' per-run protocol (population 10, 1000 proposals, 10 episodes, "
               "temperature 100 to 0.001 by 0.9) with about a tenth of its runs, Load/Unload and M-Maze only; "
               "the verdicts say where so few runs cannot decide._")


def _timing_lines(results: dict[str, dict], prefix: str) -> list[str]:
    per = {}
    for k, r in results.items():
        if k.startswith(prefix + "-") and "seconds" in r:
            per.setdefault((r["world"], r["population"]), []).append((r["seconds"], r.get("cpu_seconds")))
    if not per:
        return []
    def fmt(v):
        cpu = [c for _, c in v if c is not None]
        text = f"{np.mean([w for w, _ in v]):.1f} s wall"
        return text + (f", {np.mean(cpu):.1f} s CPU" if cpu else "")
    return ["", "Mean time per run (one thread each): " + "; ".join(
        f"{w} pop {p}: {fmt(v)}" for (w, p), v in sorted(per.items()))]


def _variant_table(title: str, table, prefix: str, scale: str, results: dict[str, dict],
                   cfg: PolicySearchConfig, claims: list[tuple[str, str, str]], name: str, out_dir: Path) -> Section:
    lines = [f"### {title}", "",
             "Two readings of the thesis' columns (thesis in brackets, compared with both). Per-run best: each "
             "run's best final member (max, min, mean, sd over runs; its exact value beside). Caption: \"the mean "
             "and standard deviation of the estimated return in the final population\": each run's population "
             "mean (mean and sd over runs), the sd within a population (mean over runs), and the members' exact "
             "values where the runs stored them.", "",
             "| world | variant | pop. | runs | max | min | mean | sd | exact mean | exact sd | Welch p vs thesis "
             "| pop. mean | pop. mean sd | within sd | pop. exact mean | Welch p vs thesis (caption) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    data, rows, labels, ours, thesis, per_run, thesis_runs = {}, [], [], [], [], {}, {}
    for world, variant, pop, runs, mx, mn, mean, sd in table:
        p = cfg.population(pop)
        got = _collect(results, prefix, world, variant, p)
        key = f"{world} {variant}: mean best estimated return"
        thesis_runs[(world, variant)] = runs
        if not got:
            lines.append(f"| {world} | {VARIANT_NAMES[variant]} | {pop} | 0 [{runs}] | not run at this scale [{mx}] "
                         f"| [{mn}] | [{mean}] | [{sd}] | | | |")
            rows.append({"experiment": name, "quantity": key, "ours": None, "thesis": mean, **verdicts.matches_row(None, 0)})
            continue
        est, exact, pooled = _row_summary(got)
        cap = caption_summary(got)
        per_run[(world, variant)] = ([r["best_estimated_return"] for r in got], [r["best_exact_value"] for r in got],
                                     population_means(got))
        pval = _welch_vs_thesis(est, mean, sd, runs)
        pval_cap = _welch_vs_thesis(cap["per_run"], mean, sd, runs)
        lines.append(f"| {world} | {VARIANT_NAMES[variant]} | {p} [{pop}] | {est['n']} [{runs}] | {_f(est['best'], 1)} [{mx}] "
                     f"| {_f(est['worst'], 1)} [{mn}] | {_f(est['mean'])} [{mean}] | {_f(est['sd'])} [{sd}] "
                     f"| {_f(exact['mean'])} | {_f(exact['sd'])} | {_f(pval, 3)} | {_f(cap['per_run']['mean'])} [{mean}] "
                     f"| {_f(cap['per_run']['sd'])} | {_f(cap['within_sd'])} [{sd}] | {_f(cap['exact']['mean'])} "
                     f"| {_f(pval_cap, 3)} |")
        data[f"{world}-{variant}"] = {"estimated": est, "exact": exact, "final_population": pooled, "welch_p_vs_thesis": pval,
                                      "caption": cap, "welch_p_vs_thesis_caption": pval_cap}
        comparable = pval is not None and p == pop
        rows.append({"experiment": name, "quantity": key if p == pop else f"{key} (ours: pop {p})", "key": key,
                     "ours": est["mean"], "thesis": mean, "agrees": pval > 0.05 if comparable else None,
                     **verdicts.matches_row(pval if comparable else None, est["n"] if comparable else 0)})
        labels.append(f"{world}\n{variant}")
        ours.append(est)
        thesis.append((mean, sd))
    lines += ["", "Claims (Welch's t-test, two-sided, 0.05; the thesis reports all as significant), under the "
              "per-run-best reading (estimated and exact) and the caption's (population means):", "",
              "| world | claim | t (estimated) | p (estimated) | t (exact) | p (exact) | holds here "
              "| t (caption) | p (caption) | holds (caption) | reading that agrees with the thesis |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for world, better, worse in claims:
        if (world, better) not in per_run or (world, worse) not in per_run:
            continue
        t_e, p_e = _welch(per_run[(world, better)][0], per_run[(world, worse)][0])
        t_x, p_x = _welch(per_run[(world, better)][1], per_run[(world, worse)][1])
        t_c, p_c = _welch(per_run[(world, better)][2], per_run[(world, worse)][2])
        holds = None if p_e is None else bool(p_e < 0.05 and t_e > 0)
        holds_cap = None if p_c is None else bool(p_c < 0.05 and t_c > 0)
        agreeing = [name for name, h in (("per-run best", holds), ("caption", holds_cap)) if h]
        lines.append(f"| {world} | {VARIANT_NAMES[better]} > {VARIANT_NAMES[worse]} | {_f(t_e)} | {_f(p_e, 4)} "
                     f"| {_f(t_x)} | {_f(p_x, 4)} | {holds} | {_f(t_c)} | {_f(p_c, 4)} | {holds_cap} "
                     f"| {', '.join(agreeing) or 'neither'} |")
        data[f"claim-{world}-{better}-vs-{worse}"] = {"world": world, "better": better, "worse": worse, "t_estimated": t_e, "p_estimated": p_e, "t_exact": t_x,
                                                      "p_exact": p_x, "holds": holds, "t_caption": t_c,
                                                      "p_caption": p_c, "holds_caption": holds_cap}
        n = min(len(per_run[(world, better)][0]), len(per_run[(world, worse)][0]))
        rows.append({"experiment": name, "quantity": f"{world}: {better} beats {worse}",
                     "ours": "-" if t_e is None else f"t = {t_e:.2f}", "thesis": "significant", "agrees": holds,
                     **verdicts.claim(t_e, p_e, n, min(thesis_runs[(world, better)], thesis_runs[(world, worse)]))})
        rows.append({"experiment": name, "quantity": f"{world}: {better} beats {worse} (caption: population means)",
                     "ours": "-" if t_c is None else f"t = {t_c:.2f}", "thesis": "significant", "agrees": holds_cap,
                     **verdicts.claim(t_c, p_c, n, min(thesis_runs[(world, better)], thesis_runs[(world, worse)]))})
    lines += _timing_lines(results, prefix)
    if scale == "quick":
        lines += ["", _QUICK_NOTE]
    figures = []
    if ours:
        out_dir.mkdir(parents=True, exist_ok=True)
        figures.append(_figure(out_dir / f"{name.replace('.', '_').replace('-', '_')}.png", labels, ours, thesis, title))
    return Section("\n".join(lines), data, figures, rows)


def _summarise_5_4(scale, results, out_dir, config=None) -> Section:
    cfg = config or PolicySearchConfig.for_scale(scale)
    claims = [("load-unload", "sharing", "no-sharing"), ("m-maze", "sharing", "no-sharing")]
    return _variant_table("Table 5.4: information sharing (cloning) against none", TABLE_5_4, "t54", scale,
                          results, cfg, claims, "table-5.4", out_dir)


def _summarise_5_5(scale, results, out_dir, config=None) -> Section:
    cfg = config or PolicySearchConfig.for_scale(scale)
    claims = [("m-maze", "gaps", "gaps-no-sharing"), ("m-maze", "gaps-perturbation", "gaps")]
    return _variant_table("Table 5.5: GAPS with and without cloning, and the GAPS/perturbation hybrid", TABLE_5_5,
                          "t55", scale, results, cfg, claims, "table-5.5", out_dir)


#: rough CPU seconds per population-10 run of the thesis protocol on one core (benchmarks/README.md)
_PAPER_SECONDS = {"load-unload": 11, "m-maze": 35, "small-maze": 400, "small-maze-stochastic": 600, "tunnels": 1800}


def _estimate(units_fn):
    def estimate(scale: str) -> float:
        total = 0.0
        for u in units_fn(scale):
            if u.fn is annealing_run:
                total += _PAPER_SECONDS[u.kwargs["world"]] * u.kwargs["population"] / 10 * (1.5 if u.kwargs["gaps"] else 1.0)
            else:
                total += 30
        return total
    return estimate


# revision 1: the Small Maze and Tunnels layouts searched again for the random-controller figures
# of 5.4 (issue 13; docs/deviations.md), so runs stored on the old layouts are recomputed
register(Experiment("table-5.3", "ch5", "Population simulated annealing: scalability (Table 5.3) and the bounds of 5.4",
                    _units_5_3, _summarise_5_3, _estimate(_units_5_3), revision=1))
register(Experiment("table-5.4", "ch5", "Information sharing against none (Table 5.4)",
                    _units_5_4, _summarise_5_4, _estimate(_units_5_4)))
register(Experiment("table-5.5", "ch5", "GAPS with population annealing (Table 5.5)",
                    _units_5_5, _summarise_5_5, _estimate(_units_5_5)))


# --------------------------------------------------------------------------- paper tables
#: the stores of docs/chapter5_paper_tables.md: folder name under the root, config overrides of
#: the thesis protocol, the tables run with them
PAPER_STORES = (
    ("text", {}, ("table-5.4", "table-5.5")),
    ("printed", {"acceptance": "printed"}, ("table-5.4", "table-5.5")),
    ("metropolis", {"acceptance": "metropolis"}, ("table-5.4", "table-5.5")),
    # the GAPS step along the batch average, the default until 2026-12-25, under each rule
    ("batch", {"gaps_update": "batch"}, ("table-5.5",)),
    ("printed-batch", {"acceptance": "printed", "gaps_update": "batch"}, ("table-5.5",)),
    ("metropolis-batch", {"acceptance": "metropolis", "gaps_update": "batch"}, ("table-5.5",)),
    ("store", {}, ("table-5.3",)),
)
#: the store of Table 5.3 (``ignota reproduce table-5.3 --scale paper --out ROOT/store``): every row but
#: Load/Unload and M-Maze at population 10, which may come from the text store's Table 5.4 sharing units
TABLE_5_3_STORE = "store"
#: everything after this line of docs/chapter5_paper_tables.md is kept when it is regenerated
KEEP_MARKER = "<!-- end of the generated tables; sections below this line are kept on regeneration -->"
_UNITS = {"table-5.3": _units_5_3, "table-5.4": _units_5_4, "table-5.5": _units_5_5}
#: sections an earlier session wrote below the marker by hand, now generated above it: dropped from the
#: kept tail on regeneration (start line, end line)
_RETIRED = [("## Table 5.3: Small Maze and Tunnels rows", "<!-- end of: Table 5.3: Small Maze and Tunnels rows -->")]


def stored_results(root: Path | str, config: PolicySearchConfig,
                   tables: tuple[str, ...] = ("table-5.4", "table-5.5")) -> dict[str, dict]:
    """``{experiment: {key: result}}`` of the paper-scale units of ``tables`` under ``config``
    that are stored in ``root`` (an ``ignota reproduce --scale paper --out ROOT`` folder) and
    current (same arguments, ignota version and revision, as the runner decides); missing units
    are left out."""
    from .registry import experiments
    from .runner import ResultStore

    store = ResultStore(Path(root), "paper", {n: getattr(e, "revision", 0) for n, e in experiments().items()})
    out: dict[str, dict] = {}
    for table in tables:
        got = {u.key: store.load(table, u) for u in _UNITS[table]("paper", config)}
        out[table] = {k: v["result"] for k, v in got.items() if v is not None}
    return out


def _paper_jobs(stores: tuple[str, ...] | None = None, tables: tuple[str, ...] | None = None,
                worlds: tuple[str, ...] | None = None) -> list[tuple[str, str, Unit]]:
    """``(store, table, unit)`` of the chosen paper stores, interleaved by run index: run r of every
    store's every arm before run r + 1, so that a run stopped early leaves balanced counts."""
    arms = []
    for label, overrides, store_tables in PAPER_STORES:
        if stores is not None and label not in stores:
            continue
        cfg = replace(PolicySearchConfig.paper(), **overrides)
        for table in store_tables:
            if tables is not None and table not in tables:
                continue
            for u in _UNITS[table]("paper", cfg):
                if worlds is not None and u.kwargs["world"] not in worlds:
                    continue
                arm = (label, table, u.key.rsplit("-run", 1)[0])
                if not arms or arms[-1][0] != arm:
                    arms.append((arm, []))
                arms[-1][1].append((label, table, u))
    longest = max((len(units) for _, units in arms), default=0)
    return [units[r] for r in range(longest) for _, units in arms if r < len(units)]


def run_paper_stores(root: Path | str, stores: tuple[str, ...] | None = None, tables: tuple[str, ...] | None = None,
                     worlds: tuple[str, ...] | None = None, log: Callable[[str], None] | None = None) -> int:
    """Run, one unit at a time in this process, the paper-scale units of the chosen
    :data:`PAPER_STORES` (all by default; ``tables``, ``worlds`` narrow them) that ``root/<store>``
    does not hold yet, each stored as it finishes by the runner's store (as ``ignota reproduce
    --scale paper --out root/<store> --workers 1`` would, under that store's protocol), interleaved
    as :func:`_paper_jobs` orders them. ``log(line)`` hears of each finished unit. Returns how
    many units ran."""
    from .registry import experiments
    from .runner import ResultStore, run_units

    revisions = {n: getattr(e, "revision", 0) for n, e in experiments().items()}
    ran = 0
    for label, table, unit in _paper_jobs(stores, tables, worlds):
        store = ResultStore(Path(root) / label, "paper", revisions)
        if store.load(table, unit) is not None:
            continue
        run_units([(table, unit)], store, workers=1, progress=False)
        ran += 1
        if log is not None:
            log(f"{time.strftime('%H:%M:%S')} {label} {unit.key}")
    return ran


def table_5_3_results(root: Path | str) -> tuple[dict[str, dict], dict]:
    """Table 5.3's stored units under ``root``: ``root/store``'s, and for each unit it lacks whose twin in
    the text store's Table 5.4 (the Load/Unload and M-Maze pop-10 information-sharing rows, key
    ``t54-...`` for ``t53-...``) is stored and is the same call (same function and arguments: world,
    population, operators, seed, config), that twin's result. Returns ``(results, provenance)``:
    provenance counts ``store`` units, ``reused`` twins and lists twins ``refused`` as different calls."""
    root = Path(root)
    cfg = PolicySearchConfig.paper()
    results: dict[str, dict] = {}
    if (root / TABLE_5_3_STORE).is_dir():
        results = dict(stored_results(root / TABLE_5_3_STORE, cfg, ("table-5.3",))["table-5.3"])
    prov = {"store": sum(1 for k in results if k.startswith("t53-")), "reused": 0, "refused": []}
    text = stored_results(root / "text", cfg, ("table-5.4",))["table-5.4"] if (root / "text").is_dir() else {}
    twins = {u.key: u for u in _units_5_4("paper", cfg)}
    for u in _units_5_3("paper", cfg):
        twin = twins.get("t54-" + u.key[4:])
        if u.key in results or twin is None or twin.key not in text:
            continue
        if twin.fn is not u.fn or twin.kwargs != u.kwargs:
            prov["refused"].append(u.key)
            continue
        results[u.key] = text[twin.key]
        prov["reused"] += 1
    return results, prov


def _cpu_table(results: dict[str, dict]) -> list[str]:
    lines = ["| world | pop. | runs [thesis] | CPU s per run: mean | min | max | wall s per run: mean |",
             "|---|---|---|---|---|---|---|"]
    for world, pop, runs, *_ in TABLE_5_3:
        got = _collect(results, "t53", world, "sharing", pop)
        cpu = [r["cpu_seconds"] for r in got if r.get("cpu_seconds") is not None]
        if not cpu:
            lines.append(f"| {world} | {pop} | {len(got)} [{runs}] | | | | |")
            continue
        lines.append(f"| {world} | {pop} | {len(got)} [{runs}] | {np.mean(cpu):.1f} | {min(cpu):.1f} | {max(cpu):.1f} "
                     f"| {np.mean([r['seconds'] for r in got]):.1f} |")
    return lines


def _table_5_3_section(root: Path, figures: Path) -> tuple[list[str], Section | None, str]:
    results, prov = table_5_3_results(root)
    runs = sum(1 for k in results if k.startswith("t53-"))
    count = (f"`{TABLE_5_3_STORE}` 5.3 {prov['store']} of {sum(1 for u in _units_5_3('paper') if u.key.startswith('t53-'))}"
             + (f" (and {prov['reused']} from `text`'s 5.4)" if prov["reused"] else ""))
    if not results:
        return [], None, count
    sec = _summarise_5_3("paper", results, figures, PolicySearchConfig.paper())
    reuse = (f"{prov['reused']} of them are the text store's Table 5.4 information-sharing units (Load/Unload and "
             "M-Maze, population 10), reused because each is the same call as the Table 5.3 unit it stands for "
             "(same function and arguments: world, population, operators, seed, config; checked unit by unit; "
             "table-5.3's revision 1 changed only the Small Maze and Tunnels layouts)" if prov["reused"] else
             "none of them is reused from Table 5.4")
    if prov["refused"]:
        reuse += f"; {len(prov['refused'])} Table 5.4 units were not reused, their arguments differ ({', '.join(prov['refused'][:3])}, ...)"
    md = sec.markdown.replace("### Table 5.3: scalability (perturbation, jumping, cloning)\n\n", "")
    lines = ["## Table 5.3: every row", "",
             f"{runs} runs (the `runs` column: ours [thesis']), {prov['store']} of them stored in `{TABLE_5_3_STORE}` "
             f"(`ignota reproduce table-5.3 --scale paper --out ROOT/{TABLE_5_3_STORE}`: the text rule, table-5.3 "
             f"revision 1, the searched Small Maze and Tunnels layouts); {reuse}. Rows short of the thesis' count "
             "were not run further (no padding); where an earlier session ran them, its per-run-best figures are below the "
             "marker line (\"Earlier paper-scale runs\"). The random-controller rows are the paper unit's 1000 controllers.",
             "", md, "", "CPU time per run (one thread; wall time on the shared machine is several times it):", "",
             *_cpu_table(results)]
    return lines, sec, count


def _rule_rows(label: str, sections: dict[str, Section]) -> tuple[list[str], list[str]]:
    """One line per table row and one per claim, for the comparison of the stores."""
    rows, claims = [], []
    for name, table in (("table-5.4", TABLE_5_4), ("table-5.5", TABLE_5_5)):
        if name not in sections:
            continue
        data = sections[name].data
        for world, variant, _, runs, _, _, mean, sd in table:
            d = data.get(f"{world}-{variant}")
            if d is None:
                rows.append(f"| {label} | {name[6:]} | {world} | {VARIANT_NAMES[variant]} | 0 [{runs}] | | | | | | | {mean} ({sd}) |")
                continue
            c, e = d["caption"], d["estimated"]
            rows.append(f"| {label} | {name[6:]} | {world} | {VARIANT_NAMES[variant]} | {e['n']} [{runs}] "
                        f"| {_f(c['per_run']['mean'])} ({_f(c['per_run']['sd'])}) | {_f(c['exact']['mean'])} "
                        f"| {_f(d['welch_p_vs_thesis_caption'], 3)} | {_f(e['mean'])} ({_f(e['sd'])}) "
                        f"| {_f(d['exact']['mean'])} | {_f(d['welch_p_vs_thesis'], 3)} | {mean} ({sd}) |")
        for key, d in data.items():
            if key.startswith("claim-"):
                world, better, worse = d["world"], d["better"], d["worse"]
                claims.append(f"| {label} | {world} | {VARIANT_NAMES[better]} > {VARIANT_NAMES[worse]} "
                              f"| {_f(d['t_caption'])} | {_f(d['p_caption'], 4)} | {d['holds_caption']} "
                              f"| {_f(d['t_estimated'])} | {_f(d['p_estimated'], 4)} | {d['holds']} |")
    return rows, claims


def paper_tables(root: Path | str) -> str:
    """docs/chapter5_paper_tables.md from the stores under ``root`` (``root/<name>`` for each of
    :data:`PAPER_STORES` that exists): the comparison of the stores, then each store's Tables
    5.3 (the Load/Unload and M-Maze pop-10 rows, which are the same units as 5.4's sharing rows),
    5.4 and 5.5 as the summaries of this module print them. Table 5.3 in full comes first, from
    :func:`table_5_3_results` (``root/store`` and the reusable 5.4 units), with its population claims."""
    root = Path(root)
    body, rows, claims, counts = [], [], [], []
    with tempfile.TemporaryDirectory() as figures:
        t53, _sec, count = _table_5_3_section(root, Path(figures))
        body += ["", *t53] if t53 else []
        for label, overrides, tables in PAPER_STORES:
            if label == TABLE_5_3_STORE:
                counts.append(count)
                continue
            if not (root / label).is_dir():
                continue
            cfg = replace(PolicySearchConfig.paper(), **overrides)
            results = stored_results(root / label, cfg, tables)
            if not any(results.values()):
                continue
            what = ", ".join(f"{k}={v!r}" for k, v in overrides.items()) or "the defaults"
            body += ["", f"## Store `{label}`: {what}", ""]
            sections = {}
            if results.get("table-5.4"):
                t53 = {"t53-" + k[4:]: r for k, r in results["table-5.4"].items() if "-sharing-pop" in k
                       and "-no-sharing-pop" not in k}
                sec = _summarise_5_3("paper", t53, Path(figures), cfg,
                                     [r for r in TABLE_5_3 if r[0] in QUICK_WORLDS and r[1] == 10])
                body += [sec.markdown.replace("### Table 5.3: scalability (perturbation, jumping, cloning)",
                                              "### Table 5.3: scalability (Load/Unload and M-Maze, pop 10: Table 5.4's "
                                              "information-sharing units)"), ""]
                sections["table-5.4"] = _summarise_5_4("paper", results["table-5.4"], Path(figures), cfg)
            if results.get("table-5.5"):
                sections["table-5.5"] = _summarise_5_5("paper", results["table-5.5"], Path(figures), cfg)
            for sec in sections.values():
                body += [sec.markdown, ""]
            r, c = _rule_rows(label, sections)
            rows += r
            claims += c
            counts.append(f"`{label}` " + ", ".join(
                f"{name[6:]} {len(res)} of {len(_UNITS[name]('paper', cfg))}" for name, res in results.items()))
    head = ["# Chapter 5 at the thesis' protocol", "",
            "Generated by `python -m ignota.experiments.policy_search tables ROOT --write "
            "docs/chapter5_paper_tables.md` from the paper-scale units stored under ROOT (one `ignota reproduce "
            "--scale paper` folder per acceptance rule / GAPS update, same unit keys, seeds and configs as "
            "`ignota reproduce ch5 --scale paper`; thesis protocol: population 10, 1000 proposals, 10 episodes, "
            "temperature 100 to 0.001 by 0.9, tau 1). Thesis figures in brackets. Two readings of the columns: "
            "the caption's (each run's final-population mean of estimated returns, mean and sd over runs; "
            "`within sd` is the sd inside a population) and the per-run best (each run's best final member); the "
            "exact value (1000-step limit) beside each. Runs stored per store and table (of the thesis' count): "
            + "; ".join(counts) + ". Rows with fewer runs than the thesis' say so in their `runs` column.", "",
            "## The stores side by side", "",
            "| store | table | world | variant | runs | caption: pop. mean (sd) | caption: exact | p vs thesis "
            "(caption) | per-run best: mean (sd) | best: exact | p vs thesis (best) | thesis mean (sd) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|", *rows, "",
            "Claims (Welch, two-sided, 0.05; the thesis reports each as significant):", "",
            "| store | world | claim | t (caption) | p (caption) | holds (caption) | t (per-run best) "
            "| p (per-run best) | holds (per-run best) |", "|---|---|---|---|---|---|---|---|---|", *claims]
    return "\n".join(head + body).rstrip() + "\n"


def write_paper_tables(root: Path | str, path: Path | str) -> None:
    """Write :func:`paper_tables` to ``path``, keeping whatever follows :data:`KEEP_MARKER` there."""
    path = Path(path)
    tail = ""
    if path.exists():
        old = path.read_text(encoding="utf-8")
        if KEEP_MARKER in old:
            tail = old.split(KEEP_MARKER, 1)[1]
        for head, end in _RETIRED:
            if head in tail and end in tail.split(head, 1)[1]:
                before, rest = tail.split(head, 1)
                tail = before.rstrip("\n") + "\n\n" + rest.split(end, 1)[1].lstrip("\n")
                tail = tail if tail.strip() else "\n"
    path.write_text(paper_tables(root) + "\n" + KEEP_MARKER + tail, encoding="utf-8")


def paper_verdict_rows(root: Path | str) -> list[dict]:
    """The summary rows (with verdicts) of the paper-scale stores under ``root``, under the default
    rule: Table 5.3 in full (:func:`table_5_3_results`) and the text store's Tables 5.4 and 5.5."""
    root = Path(root)
    cfg = PolicySearchConfig.paper()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as figures:
        results, _prov = table_5_3_results(root)
        if results:
            rows += _summarise_5_3("paper", results, Path(figures), cfg).summary_rows
        if (root / "text").is_dir():
            got = stored_results(root / "text", cfg)
            if got["table-5.4"]:
                rows += _summarise_5_4("paper", got["table-5.4"], Path(figures), cfg).summary_rows
            if got["table-5.5"]:
                rows += _summarise_5_5("paper", got["table-5.5"], Path(figures), cfg).summary_rows
    return rows


def _recorded_p(p: float | None, digits: int) -> float | None:
    """``p`` as the tables print it (``digits`` decimals); one that prints as zero is recorded as half
    the last printed digit (p < 10^-digits), as the earlier entries were."""
    if p is None or not math.isfinite(p):
        return None
    return round(p, digits) or 0.5 * 10.0 ** -digits


def update_paper_results(root: Path | str, path: Path | str | None = None, write: bool = False) -> list[str]:
    """Set ``experiments/paper_results.json``'s chapter 5 entries (or ``path``'s) from
    :func:`paper_verdict_rows`: each row with runs replaces the entry of its key when it has at least
    as many runs as the entry records (entries made from more runs, in earlier sessions, stay); rows
    without an entry are added. Returns one line per entry set; ``write`` writes the file."""
    import json

    path = Path(path) if path is not None else Path(__file__).with_name("paper_results.json")
    raw = path.read_text(encoding="utf-8")
    doc = json.loads(raw)
    changed = []
    for row in paper_verdict_rows(root):
        n = row.get("n")
        if row.get("verdict") is None or (n is not None and n < 1):
            continue
        name, key = row["experiment"], row.get("key", row["quantity"])
        old = doc["results"].setdefault(name, {}).get(key)
        if old is not None and (old.get("n") or 0) > (n or 0):
            continue
        claim = " beats " in key
        ours = row.get("ours")
        new = {"ours": round(ours, 2) if isinstance(ours, float) else ours, "verdict": row["verdict"],
               "p": _recorded_p(row.get("p"), 4 if claim else 3), "n": n, "source": "docs/chapter5_paper_tables.md",
               "command": (old or {}).get("command", f"ignota reproduce {name} --scale paper")}
        if new != old:
            doc["results"][name][key] = new
            changed.append(f"{name} | {key}: {new['ours']} {new['verdict']} (n {n}, p {new['p']})"
                           + ("" if old is None else f" [was {old.get('ours')} {old.get('verdict')}, n {old.get('n')}]"))
    if write:
        path.write_text(json.dumps(doc, indent=1) + ("\n" if raw.endswith("\n") else ""),
                        encoding="utf-8")
    return changed


def _main(argv: list[str] | None = None) -> None:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m ignota.experiments.policy_search",
                                     description="Chapter 5 tables from stored paper-scale runs.")
    sub = parser.add_subparsers(dest="command", required=True)
    tables = sub.add_parser("tables", help="print (or --write) docs/chapter5_paper_tables.md")
    tables.add_argument("root", help="folder holding one ignota reproduce --out folder per store: "
                        + ", ".join(name for name, *_ in PAPER_STORES))
    tables.add_argument("--write", metavar="FILE", help="write FILE, keeping what follows its marker line")
    verdict = sub.add_parser("verdicts", help="set experiments/paper_results.json's chapter 5 verdicts from ROOT's "
                             "stores (prints each entry set; --write writes the file)")
    verdict.add_argument("root", help="folder of the stores")
    verdict.add_argument("--file", help="the paper_results.json to update (default: the package's)")
    verdict.add_argument("--write", action="store_true", help="write the file (default: only print)")
    run = sub.add_parser("run", help="run the paper-scale units missing from ROOT's stores, one at a time")
    run.add_argument("root", help="folder of the stores (created)")
    run.add_argument("--store", action="append", choices=[name for name, *_ in PAPER_STORES],
                     help="only this store (repeatable; default all)")
    run.add_argument("--table", action="append", choices=sorted(_UNITS), help="only this table (repeatable)")
    run.add_argument("--world", action="append", choices=sorted({w for w, *_ in TABLE_5_3}),
                     help="only this world (repeatable)")
    args = parser.parse_args(argv)
    if args.command == "verdicts":
        if args.file is not None and not Path(args.file).is_file():
            parser.error(f"--file {args.file}: no such file")
        for line in update_paper_results(args.root, args.file, write=args.write):
            print(line)
    elif args.command == "run":
        tup = lambda v: tuple(v) if v else None  # noqa: E731
        run_paper_stores(args.root, tup(args.store), tup(args.table), tup(args.world), log=lambda line: print(line, flush=True))
    elif args.write:
        write_paper_tables(args.root, args.write)
    else:
        print(paper_tables(args.root), end="")


if __name__ == "__main__":
    _main()
