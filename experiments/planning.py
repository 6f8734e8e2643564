"""Thesis chapter 2 experiment: planning in known POMDPs, beside established solvers.

One registered :class:`~ignota.experiments.registry.Experiment`, ``planning`` (chapter ``ch2``),
whose units are independent problems:

- ``exact-tiger.95``: exact POMDP value iteration with incremental pruning (thesis 2.6.3,
  :func:`ignota.policies.exact_value_iteration.exact_value_iteration`) on ``tiger.95.POMDP``,
  against pomdp-solve's V(b0) = 19.371368 (9 alpha vectors).
- ``tiger-horizons``: the d-step values of Tiger (discount 0.95, accuracy 0.85, b = (0.5, 0.5)) by
  exact value iteration run for d epochs and by depth-d lookahead search (thesis 2.6.4,
  :func:`ignota.policies.lookahead.lookahead`), against the reference table.
- ``hsvi-<problem>``: HSVI (Smith and Simmons 2004, thesis 2.6.4) on the problems of
  ``../shared/reference/values.md``, bounds beside SARSOP 0.96 and ZMDP 1.1.7 (tiger.95 and
  4x3.95 to a gap of 0.01; hallway, hallway2 and tiger-grid for 60 s at paper scale).
- ``mouse-maze``: MDP value iteration (thesis 2.4.2, ``valueIteration``) on the mouse maze of
  2.3.3, against the closed-form value of following a shortest path (every move succeeds with
  probability p, so the number of attempts per move is geometric), the exact value of its
  greedy policy (a linear solve) and a Monte Carlo estimate of it.

Every unit computes in float64 whatever torch's default dtype (the runner's worker processes keep
torch's float32 default, in which value iteration to 1e-10 and the reference digits are out of
reach). The ``.POMDP`` files are read from ``../shared/data/pomdp`` (the repository's sibling
``shared``; the environment variable ``IGNOTA_SHARED`` overrides it); a unit whose file is absent
returns ``{"skipped": reason}``. The thesis itself prints no numbers for these problems (its
chapter 2 is expository), so the comparison is with the reference solvers.

For notebooks: :class:`PlanningConfig` and :func:`planning_experiment`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch

from ignota.experiments import verdicts
from ignota.experiments.registry import Experiment, Section, Unit, check_scale, register

__all__ = [
    "PlanningConfig",
    "REFERENCE",
    "TIGER_HORIZON_REFERENCE",
    "shared_dir",
    "exact_run",
    "horizon_run",
    "hsvi_run",
    "mouse_maze_run",
    "mouse_maze_closed_form",
    "planning_experiment",
]

#: pomdp-solve's exact V(b0) of tiger.95 (../shared/reference/values.md).
TIGER_EXACT = 19.371368
TIGER_EXACT_VECTORS = 9

#: Exact d-step lookahead values of Tiger at b = (0.5, 0.5), discount 0.95, accuracy 0.85
#: (../shared/reference/values.md, "Finite-horizon values").
TIGER_HORIZON_REFERENCE = {1: -1.0, 2: -1.95, 3: 2.3098, 4: 1.795544, 5: 2.763096, 10: 6.693368}

#: Bounds on V(b0) reported by SARSOP 0.96 and ZMDP 1.1.7 HSVI2 on this kind of machine
#: (../shared/reference/values.md): ``{problem: {"file", "sarsop": [(seconds, lower, upper)],
#: "zmdp": [...], "exact": value or None}}``. For tiger.95 and 4x3.95 the solvers stopped at
#: gap 0.01 (times are when they stopped).
REFERENCE: dict[str, dict] = {
    "tiger.95": {"file": "tiger.95.POMDP", "exact": TIGER_EXACT,
                 "sarsop": [(0.01, 19.3711, 19.3721)], "zmdp": [(0.03, 19.3710, 19.3720)]},
    "4x3.95": {"file": "4x3.95.POMDP", "exact": None,
               "sarsop": [(0.09, 1.88988, 1.89085)], "zmdp": [(0.03, 1.8897, 1.8907)]},
    "tiger-grid": {"file": "tiger-grid.pomdp", "exact": None,
                   "sarsop": [(10, 2.158, 2.541), (30, 2.239, 2.534), (60, 2.2553, 2.5315), (120, 2.2627, 2.5289)],
                   "zmdp": [(10, 1.845, 2.538), (30, 1.970, 2.535), (60, 2.0472, 2.5294)]},
    "hallway": {"file": "hallway.pomdp", "exact": None,
                "sarsop": [(10, 0.972, 1.219), (30, 0.988, 1.209), (60, 0.9941, 1.2064), (120, 0.9956, 1.2055)],
                "zmdp": [(10, 0.862, 1.208), (30, 0.913, 1.203), (60, 0.9259, 1.1995)]},
    "hallway2": {"file": "hallway2.pomdp", "exact": None,
                 "sarsop": [(10, 0.297, 0.924), (30, 0.339, 0.908), (60, 0.3569, 0.9035), (120, 0.3710, 0.9000)],
                 "zmdp": [(10, 0.298, 0.907), (30, 0.314, 0.899), (60, 0.3302, 0.8941)]},
}

_SMALL = ("tiger.95", "4x3.95")
_LARGE = ("hallway", "hallway2", "tiger-grid")


def shared_dir() -> Path:
    """The shared data folder: ``$IGNOTA_SHARED`` or the repository's sibling ``shared``."""
    env = os.environ.get("IGNOTA_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared"


@contextmanager
def _float64():
    """Build worlds in float64: some world functions take ``dtype=`` but build through
    ``TabularPOMDP.from_arrays``, which uses torch's default dtype, so the probabilities
    (0.9, 0.85) would be rounded to float32 before any cast."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


def _pomdp_file(name: str) -> Path:
    return shared_dir() / "data" / "pomdp" / name


def _skipped(path: Path) -> dict:
    return {"skipped": f"shared data not found at {path} (clone the project beside ../shared or set IGNOTA_SHARED)"}


@dataclass(frozen=True)
class PlanningConfig:
    """Thesis chapter 2: the planners on Tiger, the reference problems and the mouse maze."""

    exact_epsilon: float = 1e-6
    """Exact VI stops when the weak Bellman residual is below this; V(b0) is then within
    ``epsilon * gamma / (1 - gamma)`` (1.9e-5 for tiger.95) of the optimum."""
    exact_time_limit: float | None = None
    """Seconds for exact VI on tiger.95 (None: until converged). pomdp-solve needs 476 epochs."""
    horizons: tuple[int, ...] = (1, 2, 3, 4, 5, 10)
    """The Tiger finite-horizon table's d."""
    hsvi_problems: tuple[str, ...] = _SMALL + _LARGE
    """Keys of :data:`REFERENCE` to run HSVI on."""
    hsvi_gap: float = 0.01
    """Target gap at b0 for the small problems (tiger.95, 4x3.95), as the reference runs."""
    hsvi_small_time_limit: float = 30.0
    """Time limit on the small problems (the goal is the gap within 1 s)."""
    hsvi_large_time_limit: float = 60.0
    """Time limit on hallway, hallway2 and tiger-grid (the reference solvers' 60 s)."""
    mouse_discount: float = 0.95
    mouse_success: float = 0.9
    mouse_episodes: int = 10_000
    """Monte Carlo episodes of the mouse maze's greedy policy."""
    seed: int = 0

    @classmethod
    def quick(cls) -> "PlanningConfig":
        return cls(exact_time_limit=15.0, hsvi_problems=_SMALL, hsvi_small_time_limit=10.0, mouse_episodes=2000)

    @classmethod
    def paper(cls) -> "PlanningConfig":
        return cls()

    @classmethod
    def for_scale(cls, scale: str) -> "PlanningConfig":
        return cls.quick() if check_scale(scale) == "quick" else cls.paper()

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "PlanningConfig":
        data = dict(data)
        data["horizons"] = tuple(data["horizons"])
        data["hsvi_problems"] = tuple(data["hsvi_problems"])
        return cls(**data)


# =========================================================================== units
def exact_run(file: str, epsilon: float, time_limit: float | None) -> dict:
    """Exact value iteration (incremental pruning) on a shared ``.POMDP`` file, from V_0 = 0.

    Returns ``value`` V(b0), ``vectors``, ``epochs``, ``residual``, ``converged``, ``seconds``,
    ``sizes`` (vectors after each epoch); or ``{"skipped": ...}`` without the shared data."""
    from ignota.models import read_pomdp
    from ignota.policies.exact_value_iteration import exact_value_iteration

    torch.set_num_threads(1)
    path = _pomdp_file(file)
    if not path.exists():
        return _skipped(path)
    pomdp = read_pomdp(path).to(dtype=torch.float64)
    result = exact_value_iteration(pomdp, epsilon=epsilon, time_limit=time_limit)
    return {"file": file, "value": result.value(pomdp.initial_belief), "vectors": len(result.alpha),
            "epochs": result.epochs, "residual": result.residual, "converged": result.converged,
            "seconds": result.seconds, "sizes": result.sizes, "discount": pomdp.discount,
            "error_bound": result.residual * pomdp.discount / (1 - pomdp.discount)}


def horizon_run(horizons: list[int]) -> dict:
    """Tiger's d-step values at b0 by exact VI (d epochs from zero) and by depth-d lookahead."""
    from ignota.models.worlds import make_world
    from ignota.policies.exact_value_iteration import exact_value_iteration
    from ignota.policies.lookahead import LookaheadPolicy

    torch.set_num_threads(1)
    with _float64():
        world = make_world("tiger", discount=0.95, accuracy=0.85)
    rows = []
    for d in horizons:
        start = time.perf_counter()
        exact = exact_value_iteration(world, horizon=int(d))
        t_exact = time.perf_counter() - start
        start = time.perf_counter()
        look = LookaheadPolicy(world, int(d)).value(world.initial_belief)
        t_look = time.perf_counter() - start
        rows.append({"d": int(d), "exact": exact.value(world.initial_belief), "vectors": len(exact.alpha),
                     "lookahead": look, "exact_seconds": t_exact, "lookahead_seconds": t_look})
    return {"rows": rows}


def hsvi_run(problem: str, gap: float, time_limit: float) -> dict:
    """HSVI on a reference problem: final bounds on V(b0), time, and the bounds against time."""
    if problem not in REFERENCE:
        raise ValueError(f"unknown planning problem {problem!r}; expected one of {', '.join(REFERENCE)}")
    from ignota.models import read_pomdp
    from ignota.policies.hsvi import hsvi

    torch.set_num_threads(1)
    path = _pomdp_file(REFERENCE[problem]["file"])
    if not path.exists():
        return _skipped(path)
    pomdp = read_pomdp(path).to(dtype=torch.float64)
    start = time.perf_counter()
    # bounds up to 1000 times a run (each trial at most), so that the figure shows them tighten
    result = hsvi(pomdp, gap=gap, time_limit=time_limit, log_every=min(1.0, time_limit / 1000))
    seconds = time.perf_counter() - start  # includes building the initial bounds
    setup = seconds - result.seconds
    lower, upper = float(result.lower), float(result.upper)
    trace = [(setup + t["seconds"], float(t["lower"]), float(t["upper"])) for t in result.trace]
    return {"problem": problem, "file": path.name, "lower": lower, "upper": upper, "seconds": seconds,
            "converged": bool(result.converged), "gap_target": gap, "time_limit": time_limit, "trace": trace,
            "trials": result.trials, "alpha_vectors": len(result.alpha), "upper_points": result.upper_points,
            "states": pomdp.num_states, "actions": pomdp.num_actions, "observations": pomdp.num_observations}


def _shortest_moves(transition: torch.Tensor, start: int, goal: int) -> int:
    """Breadth-first number of moves from ``start`` to ``goal`` along positive-probability
    transitions to *other* squares (a failed move stays put)."""
    moves = ((transition > 0).any(0)) & ~torch.eye(transition.shape[1], dtype=torch.bool)
    dist = {start: 0}
    queue = deque([start])
    while queue:
        s = queue.popleft()
        for n in torch.nonzero(moves[s]).flatten().tolist():
            if n not in dist:
                dist[n] = dist[s] + 1
                queue.append(n)
    if goal not in dist:
        raise ValueError(f"square {goal + 1} is not reachable from {start + 1}")
    return dist[goal]


def mouse_maze_closed_form(moves: int, success: float, discount: float, goal_reward: float = 100.0,
                           step_reward: float = -1.0) -> float:
    """Value of walking a shortest path of ``moves`` moves, each succeeding with probability p.

    Each move takes N ~ Geometric(p) attempts, E[gamma^N] = G = p gamma / (1 - (1 - p) gamma);
    with tau the total steps, the return is ``step * (1 - gamma^tau) / (1 - gamma) + (goal -
    step) gamma^(tau - 1)`` and E[gamma^tau] = G^moves."""
    g = success * discount / (1 - (1 - success) * discount)
    gt = g ** moves
    return step_reward * (1 - gt) / (1 - discount) + (goal_reward - step_reward) * gt / discount


def mouse_maze_run(discount: float, success: float, episodes: int, seed: int) -> dict:
    """MDP value iteration on the mouse maze (thesis 2.3.3, 2.4.2) and three checks of it."""
    from ignota.models.worlds import make_world
    from ignota.models.worlds.mouse_maze import CHEESE, START
    from ignota.policies.value_iteration import evaluate_policy, simulate_state_policy, value_iteration

    torch.set_num_threads(1)
    with _float64():
        world = make_world("mouse-maze-mdp", discount=discount, success=success)
    start = time.perf_counter()
    result = value_iteration(world, epsilon=1e-10)
    seconds = time.perf_counter() - start
    s0 = START - 1
    moves = _shortest_moves(world.transition, s0, CHEESE - 1)
    exact = float(evaluate_policy(world, result.policy)[s0])
    rollouts = simulate_state_policy(world, result, episodes, torch.Generator().manual_seed(seed))
    d = rollouts.discounted_returns
    return {"value": float(result.values[s0]), "iterations": result.iterations, "seconds": seconds,
            "moves": moves, "closed_form": mouse_maze_closed_form(moves, success, discount),
            "policy_value": exact, "monte_carlo": float(d.mean()),
            "monte_carlo_se": float(d.std() / math.sqrt(len(d))), "episodes": episodes,
            "mean_steps": float(rollouts.lengths.double().mean()),
            "values": result.values.tolist(), "policy": result.policy.tolist()}


def _units(scale: str, config: PlanningConfig | None = None) -> list[Unit]:
    cfg = config or PlanningConfig.for_scale(scale)
    units = [
        Unit("exact-tiger.95", exact_run, {"file": "tiger.95.POMDP", "epsilon": cfg.exact_epsilon,
                                           "time_limit": cfg.exact_time_limit}),
        Unit("tiger-horizons", horizon_run, {"horizons": list(cfg.horizons)}),
    ]
    for p in cfg.hsvi_problems:
        small = p in _SMALL
        units.append(Unit(f"hsvi-{p}", hsvi_run, {
            "problem": p, "gap": cfg.hsvi_gap if small else 1e-6,
            "time_limit": cfg.hsvi_small_time_limit if small else cfg.hsvi_large_time_limit}))
    units.append(Unit("mouse-maze", mouse_maze_run, {"discount": cfg.mouse_discount, "success": cfg.mouse_success,
                                                     "episodes": cfg.mouse_episodes, "seed": cfg.seed}))
    return units


# =========================================================================== summary
def _fmt(x, digits: int = 6) -> str:
    return "—" if x is None else f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def _interval(lo: float, hi: float, digits: int = 6) -> str:
    return f"[{lo:.{digits}g}, {hi:.{digits}g}]"


def _bounds_at(trace: list, seconds: float) -> tuple[float, float] | None:
    """The last (lower, upper) of an anytime trace reported at or before ``seconds``."""
    best = None
    for t, lo, hi in trace:
        if t <= seconds + 1e-9:
            best = (lo, hi)
    return best


def _save_figure(fig, path: Path) -> Path:
    """Write a :class:`matplotlib.figure.Figure` atomically (no pyplot: the backend of a notebook
    that calls the summary is left alone)."""
    from ignota.experiments.plotting import save_figure

    return save_figure(fig, path, dpi=100)


def _exact_section(r: dict | None, rows: list) -> list[str]:
    lines = ["### Exact value iteration on tiger.95 (thesis 2.6.3; incremental pruning)", ""]
    if r is None or "skipped" in r:
        return lines + [f"Not run: {r['skipped'] if r else 'no result'}.", ""]
    diff = r["value"] - TIGER_EXACT
    within = abs(diff) <= r["error_bound"] + 1e-6
    lines += [
        "| | ours | pomdp-solve (reference) |",
        "|---|---|---|",
        f"| V(b0) | {r['value']:.6f} | {TIGER_EXACT} |",
        f"| alpha vectors | {r['vectors']} | {TIGER_EXACT_VECTORS} |",
        f"| epochs | {r['epochs']} | 476 |",
        f"| seconds | {r['seconds']:.1f} | about 1.8 |",
        f"| converged (weak residual < epsilon) | {r['converged']} (residual {r['residual']:.3g}) | yes |",
        "",
    ]
    if r["converged"]:
        verdict = ("agrees" if within else "differs") + (
            f": |ours - reference| = {abs(diff):.2g}, within the stopping rule's bound "
            f"residual * gamma / (1 - gamma) = {r['error_bound']:.2g}" if within else
            f": |ours - reference| = {abs(diff):.2g} exceeds the stopping rule's bound {r['error_bound']:.2g}")
        agrees = within and r["vectors"] == TIGER_EXACT_VECTORS
        if r["vectors"] != TIGER_EXACT_VECTORS:
            verdict += f"; the value function has {r['vectors']} vectors where pomdp-solve has {TIGER_EXACT_VECTORS}"
    else:
        verdict = (f"stopped by the time limit after {r['epochs']} epochs, not converged: V_t is within "
                   f"{r['error_bound']:.3g} of V*, so the reference "
                   + ("lies inside that bracket" if within else "lies OUTSIDE that bracket (a bug)")
                   + "; the paper scale runs to convergence")
        agrees = None if within else False
    lines += [f"Ours {verdict}.", ""]
    # the verdict: the reference within our bound (converged or stopped by the time limit)
    rows.append({"experiment": "planning", "quantity": "exact VI V(b0), tiger.95", "ours": round(r["value"], 6),
                 "thesis": f"{TIGER_EXACT} (pomdp-solve)", "agrees": agrees,
                 **verdicts.exact(within and (not r["converged"] or r["vectors"] == TIGER_EXACT_VECTORS))})
    return lines


def _horizon_section(r: dict | None, rows: list) -> list[str]:
    lines = ["### Tiger, finite horizons (discount 0.95, accuracy 0.85, b = (0.5, 0.5))", ""]
    if r is None:
        return lines + ["Not run.", ""]
    lines += ["| d | exact VI, d epochs | vectors | lookahead, depth d | reference | agrees |", "|---|---|---|---|---|---|"]
    all_ok = True
    for row in r["rows"]:
        ref = TIGER_HORIZON_REFERENCE.get(row["d"])
        ok = None if ref is None else (abs(row["exact"] - ref) < 1e-4 and abs(row["lookahead"] - ref) < 1e-4)
        all_ok = all_ok and ok is not False
        lines.append(f"| {row['d']} | {row['exact']:.6f} | {row['vectors']} | {row['lookahead']:.6f} | "
                     f"{'—' if ref is None else ref} | {'yes' if ok else 'no' if ok is False else '—'} |")
    lines += ["", "The two planners are independent (alpha-vector backups with pruning; a tree of beliefs) and "
              "agree with the reference table to its printed digits" + ("." if all_ok else " EXCEPT where marked 'no'."), ""]
    last = max(r["rows"], key=lambda x: x["d"])
    if last["d"] in TIGER_HORIZON_REFERENCE:
        ok = abs(last["exact"] - TIGER_HORIZON_REFERENCE[last["d"]]) < 1e-4
        rows.append({"experiment": "planning", "quantity": f"Tiger {last['d']}-step value", "ours": round(last["exact"], 6),
                     "thesis": f"{TIGER_HORIZON_REFERENCE[last['d']]} (reference)", "agrees": ok, **verdicts.exact(ok)})
    return lines


def _hsvi_section(results: dict[str, dict], rows: list) -> list[str]:
    lines = ["### HSVI on the reference problems (thesis 2.6.4; Smith and Simmons 2004)", "",
             "Bounds on V(b0) at the end of each run; SARSOP and ZMDP as measured on this kind of machine "
             "(`../shared/reference/values.md`, at the time each stopped: gap 0.01 for the small problems, "
             "60 s for the others). *Consistent*: our interval overlaps both solvers' intervals (and contains the "
             "exact value where one is known). *Goal* (issue 3): gap 0.01 within 1 s on the small problems; "
             "after 60 s a lower bound within 5% of SARSOP's and a gap no wider than its.", "",
             "| problem | (S, A, O) | ours | seconds | SARSOP | ZMDP | consistent | goal met |",
             "|---|---|---|---|---|---|---|---|"]
    later = []
    if not any(f"hsvi-{p}" in results for p in REFERENCE):
        return lines[:2] + ["Not run.", ""]
    for p, ref in REFERENCE.items():
        r = results.get(f"hsvi-{p}")
        if r is None:
            continue
        if "skipped" in r:
            lines.append(f"| {p} | — | skipped: {r['skipped']} | | | | | |")
            continue
        small = p in _SMALL
        sar = ref["sarsop"][-1] if small else next(x for x in ref["sarsop"] if x[0] == 60)
        zm = ref["zmdp"][-1]
        lo, hi = r["lower"], r["upper"]
        tol = 1e-4
        consistent = all(lo <= b + tol and hi >= a - tol for _, a, b in (sar, zm))
        if ref["exact"] is not None:
            consistent = consistent and lo - tol <= ref["exact"] <= hi + tol
        if small:
            goal = (hi - lo) <= 0.01 + 1e-12 and r["seconds"] <= 1.0
        else:
            goal = lo >= 0.95 * sar[1] and (hi - lo) <= (sar[2] - sar[1]) + 1e-12
        lines.append(f"| {p} | ({r['states']}, {r['actions']}, {r['observations']}) | {_interval(lo, hi)} | "
                     f"{r['seconds']:.2f} | {_interval(sar[1], sar[2])} in {sar[0]:g} s | "
                     f"{_interval(zm[1], zm[2])} in {zm[0]:g} s | {'yes' if consistent else 'NO'} | "
                     f"{'yes' if goal else 'no'} |")
        rows.append({"experiment": "planning", "quantity": f"HSVI bounds on V(b0), {p} (overlap SARSOP and ZMDP)",
                     "ours": _interval(lo, hi), "thesis": f"SARSOP {_interval(sar[1], sar[2])}", "agrees": consistent,
                     **verdicts.exact(consistent)})
        # the time goals (issue 3) stay in this table only: seconds on a shared machine, against
        # SARSOP's measured elsewhere, are no verdict on the thesis
        if not small:
            at = {t: _bounds_at(r["trace"], t) for t in (10, 30)}
            refs = {t: ([x for x in ref["sarsop"] if x[0] == t] + [None])[0] for t in (10, 30)}
            zrefs = {t: ([x for x in ref["zmdp"] if x[0] == t] + [None])[0] for t in (10, 30)}
            cells = []
            for t in (10, 30):
                ours = _interval(*at[t]) if at[t] else "—"
                cells += [ours, _interval(refs[t][1], refs[t][2]) if refs[t] else "—",
                          _interval(zrefs[t][1], zrefs[t][2]) if zrefs[t] else "—"]
            later.append(f"| {p} | " + " | ".join(cells) + " |")
    if later:
        lines += ["", "Anytime bounds of the long runs:", "",
                  "| problem | ours at 10 s | SARSOP at 10 s | ZMDP at 10 s | ours at 30 s | SARSOP at 30 s | ZMDP at 30 s |",
                  "|---|---|---|---|---|---|---|", *later]
    lines.append("")
    return lines


def _mouse_section(r: dict | None, rows: list) -> list[str]:
    lines = ["### Value iteration on the mouse maze MDP (thesis 2.3.3, 2.4.2)", ""]
    if r is None:
        return lines + ["Not run.", ""]
    mc_ok = abs(r["monte_carlo"] - r["value"]) <= 4 * r["monte_carlo_se"]
    cf_ok = abs(r["closed_form"] - r["value"]) < 1e-6
    pv_ok = abs(r["policy_value"] - r["value"]) < 1e-6
    lines += [
        "The thesis gives the maze's rules but no layout or numbers; ignota's layout (`models/worlds/layouts/"
        "mouse_maze.txt`) fits every fact the text states. Start square 46, cheese 4, moves succeed with "
        "probability 0.9, reward -1 per step and 100 on reaching the cheese.",
        "",
        "| quantity | value | agrees with value iteration |",
        "|---|---|---|",
        f"| V(46) by value iteration ({r['iterations']} backups, {r['seconds'] * 1000:.1f} ms) | {r['value']:.6f} | — |",
        f"| closed form for a shortest path of {r['moves']} moves (geometric attempts) | {r['closed_form']:.6f} | "
        f"{'yes' if cf_ok else 'NO'} |",
        f"| exact value of the greedy policy (linear solve, eq. 2.6) | {r['policy_value']:.6f} | {'yes' if pv_ok else 'NO'} |",
        f"| Monte Carlo, {r['episodes']} episodes (± s.e.) | {r['monte_carlo']:.4f} ± {r['monte_carlo_se']:.4f} | "
        f"{'yes' if mc_ok else 'NO'} (within 4 s.e.) |",
        f"| mean steps to the cheese | {r['mean_steps']:.2f} | (shortest path: {r['moves']} moves / 0.9 = "
        f"{r['moves'] / 0.9:.2f}) |",
        "",
    ]
    rows.append({"experiment": "planning", "quantity": "mouse maze V(46), value iteration", "ours": round(r["value"], 6),
                 "thesis": f"{r['closed_form']:.6f} (closed form)", "agrees": cf_ok and pv_ok and mc_ok,
                 **verdicts.exact(cf_ok and pv_ok and mc_ok)})
    return lines


def _figures(results: dict[str, dict], out_dir: Path) -> list[Path]:
    from matplotlib.figure import Figure

    figures = []
    runs = [(p, results[f"hsvi-{p}"]) for p in REFERENCE
            if f"hsvi-{p}" in results and "skipped" not in results[f"hsvi-{p}"]]
    if runs:
        cols = min(3, len(runs))
        rows_ = math.ceil(len(runs) / cols)
        fig = Figure(figsize=(4.4 * cols, 3.6 * rows_))
        axes = fig.subplots(rows_, cols, squeeze=False).ravel()
        for ax in axes[len(runs):]:
            ax.set_visible(False)
        for ax, (p, r) in zip(axes, runs):
            t = [max(x[0], 1e-4) for x in r["trace"]]
            ax.step(t, [x[1] for x in r["trace"]], where="post", color="C0", label="HSVI lower")
            ax.step(t, [x[2] for x in r["trace"]], where="post", color="C3", label="HSVI upper")
            for name, colour, dx in (("sarsop", "k", 1.0), ("zmdp", "0.5", 1.15)):
                for i, (ts, lo, hi) in enumerate(REFERENCE[p][name]):
                    ax.errorbar([ts * dx], [(lo + hi) / 2], yerr=[[(hi - lo) / 2], [(hi - lo) / 2]], fmt="none",
                                ecolor=colour, capsize=3, label=name.upper() if i == 0 else None)
            if REFERENCE[p]["exact"] is not None:
                ax.axhline(REFERENCE[p]["exact"], color="C2", ls=":", label="exact")
            ax.set_xscale("log")
            # zoom on the bounds once their gap is within 30 times the final gap or SARSOP's (the
            # first bounds, from the blind policy and the fast informed bound, are far apart)
            final = max(r["upper"] - r["lower"], *(hi - lo for _, lo, hi in REFERENCE[p]["sarsop"][-1:]), 1e-3)
            shown = [x for x in r["trace"] if x[2] - x[1] <= 30 * final] or r["trace"][-1:]
            lo_all, hi_all = min(x[1] for x in shown), max(x[2] for x in shown)
            pad = max(0.05 * (hi_all - lo_all), 1e-3)
            ax.set_ylim(lo_all - pad, hi_all + pad)
            first = r["trace"][0]
            if first[2] - first[1] > 30 * final:
                ax.text(0.02, 0.02, f"first bounds [{first[1]:.4g}, {first[2]:.4g}] at {first[0]:.2g} s",
                        transform=ax.transAxes, fontsize=6, va="bottom")
            ax.set(title=f"{p}: {len(r['trace'])} bounds in {r['seconds']:.2g} s", xlabel="seconds (log)",
                   ylabel="bound on V(b0)")
            ax.legend(fontsize=7)
        fig.tight_layout()
        figures.append(_save_figure(fig, out_dir / "hsvi-bounds.png"))
    h = results.get("tiger-horizons")
    if h:
        fig = Figure(figsize=(5, 3.4))
        ax = fig.subplots()
        d = [row["d"] for row in h["rows"]]
        ax.plot(d, [row["exact"] for row in h["rows"]], "o-", label="exact VI (d epochs)")
        ax.plot(d, [row["lookahead"] for row in h["rows"]], "x--", label="lookahead (depth d)")
        ref = sorted(TIGER_HORIZON_REFERENCE.items())
        ax.plot([k for k, _ in ref], [v for _, v in ref], "s", mfc="none", color="k", label="reference")
        ax.set(xlabel="horizon d", ylabel="V_d(b0)", title="Tiger, finite horizons")
        ax.legend(fontsize=8)
        fig.tight_layout()
        figures.append(_save_figure(fig, out_dir / "tiger-horizons.png"))
    m = results.get("mouse-maze")
    if m:
        import numpy as np

        v = np.array(m["values"]).reshape(7, 7)
        pi = np.array(m["policy"]).reshape(7, 7)
        fig = Figure(figsize=(4.6, 4.2))
        ax = fig.subplots()
        im = ax.imshow(v, cmap="viridis")
        arrows = {0: (0, -0.3), 1: (0, 0.3), 2: (-0.3, 0), 3: (0.3, 0)}  # up, down, left, right (image rows)
        for r_ in range(7):
            for c in range(7):
                sq = 7 * r_ + c + 1
                if sq == 4:
                    ax.text(c, r_, "C", ha="center", va="center", color="w")
                    continue
                dx, dy = arrows[int(pi[r_, c])]
                ax.arrow(c - dx / 2, r_ - dy / 2, dx, dy, head_width=0.15, color="w", length_includes_head=True)
        from ignota.experiments.plotting import draw_walls
        from ignota.models.worlds.mouse_maze import mouse_maze_walls

        draw_walls(ax, mouse_maze_walls(), 7, color="w")
        ax.set(title="mouse maze: V, greedy policy and walls", xticks=[], yticks=[])
        fig.colorbar(im, ax=ax, fraction=0.046)
        fig.tight_layout()
        figures.append(_save_figure(fig, out_dir / "mouse-maze-values.png"))
    return figures


def _summarise(scale: str, results: dict[str, dict], out_dir: Path) -> Section:
    out_dir = Path(out_dir)
    rows: list[dict] = []
    lines = [f"Chapter 2 planners at {scale} scale. The thesis prints no numbers for these problems; the "
             "references are pomdp-solve (exact), SARSOP 0.96 and ZMDP 1.1.7 (`../shared/reference/values.md`).", ""]
    lines += _exact_section(results.get("exact-tiger.95"), rows)
    lines += _horizon_section(results.get("tiger-horizons"), rows)
    lines += _hsvi_section(results, rows)
    lines += _mouse_section(results.get("mouse-maze"), rows)
    figures = _figures(results, out_dir)
    data = {k: {kk: vv for kk, vv in v.items() if kk not in ("values", "policy")} for k, v in results.items()}
    return Section("\n".join(lines) + "\n", data, figures, rows)


def planning_experiment(config: PlanningConfig | None = None, out_dir: Path | str | None = None) -> Section:
    """Run every unit in this process (for notebooks) and summarise."""
    cfg = config or PlanningConfig.quick()
    results = {u.key: u.fn(**u.kwargs) for u in _units("quick", cfg)}
    return _summarise("quick", results, Path(out_dir or "."))


register(Experiment(
    name="planning",
    chapter="ch2",
    title="Planning in known POMDPs: exact VI, lookahead and HSVI beside pomdp-solve, SARSOP and ZMDP; the mouse maze",
    units=_units,
    summarise=_summarise,
    estimated_seconds=lambda scale: 45.0 if scale == "quick" else 1200.0,
))
