"""POMCP simulations per second on Tiger and RockSample[7,8] (issue 14, part 5), ours beside
pomdp-py's in one run.

    .venv/bin/python benchmarks/bench_pomcp.py [--simulations 1000] [--repeats 20]
        [--problems tiger rocksample] [--pomdp-py /path/to/python-with-pomdp_py]

For each depth (3, 20 and 90, the last where ``0.95^d`` falls below 0.01) one planning call
of ``--simulations`` simulations from the initial belief, timed ``--repeats`` times after a
warm-up call; prints the median seconds per call and simulations per second of

- ``ignota compiled``: :class:`ignota.policies.pomcp.POMCP` on the numba path (the default for
  a tabular model): Tiger from ``ignota.models.worlds.tiger``, RockSample[7,8] from SARSOP's
  ``RockSample_7_8.pomdpx`` read as a sparse table (12,800 states),
- ``ignota python``: the same planner with ``compiled=False`` (any generative model); on
  RockSample it plans in the hand-written simulator ``ignota.models.worlds.rocksample`` (a
  user's simulator, no table),
- ``ignota preferred`` (RockSample only): the compiled path with Silver and Veness' preferred
  actions (``RockSample.preferred_actions(tree=True)``, :data:`PREFERRED`) as rollout and tree
  prior, the setting whose returns benchmarks/README.md reports (pomdp-py's rows stay random
  rollouts: it ships no preferred-action rollout for RockSample),
- ``pomdp-py POMCP``: pomdp-py's POMCP on its own Tiger and its cythonized RockSample (same
  grid, rocks and start as the file; its variant forbids nothing and exits to the east only),
  in a subprocess of the interpreter given by ``--pomdp-py`` (skipped without it; pomdp-py is
  not a dependency: ``python -m venv /tmp/ppy && /tmp/ppy/bin/pip install pomdp-py``).
  pomdp-py's ``max_depth=d`` simulates ``d + 1`` steps (it stops at ``depth > max_depth``), so
  it is given ``d - 1``: both simulate ``d`` steps,

all with exploration constant 110 and uniformly random rollouts (but the preferred row), and
the ratios against pomdp-py measured in the same run. Times are the process's CPU seconds
(``time.process_time``), both for ours and in pomdp-py's subprocess: on a loaded machine
wall-clock time penalises long calls more than short ones (a 10 ms search is preempted, a 0.6 ms
one mostly not), which skewed the ratios of earlier runs. Compare ratios, not seconds.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

DEPTHS = (3, 20, 90)
PREFERRED = {"tree": True, "prior_count": 0}  # RockSample.preferred_actions(**PREFERRED)
ROCKSAMPLE_FILE = Path(__file__).resolve().parents[2] / "shared" / "data" / "pomdp" / "RockSample_7_8.pomdpx"

POMDP_PY = textwrap.dedent("""
    import json, random, statistics, sys, time
    import pomdp_py
    sims, repeats, problem = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    random.seed(0)
    if problem == "tiger":
        from pomdp_py.problems.tiger.tiger_problem import TigerState, make_tiger

        def make():
            tiger = make_tiger(init_state="tiger-left")
            belief = pomdp_py.Histogram({TigerState("tiger-left"): 0.5, TigerState("tiger-right"): 0.5})
            tiger.agent.set_belief(pomdp_py.Particles.from_histogram(belief, num_particles=1000), prior=True)
            return tiger
    else:  # the cythonized RockSample on the grid, rocks and start of RockSample_7_8.pomdpx
        from pomdp_py.problems.rocksample.cythonize import rocksample_problem as rs
        rocks = {(2, 0): 0, (0, 1): 1, (3, 1): 2, (6, 3): 3, (2, 4): 4, (3, 4): 5, (5, 5): 6, (1, 6): 7}

        def make():
            state = rs.RSState((0, 3), tuple(rs.RockType.random() for _ in range(8)), False)
            return rs.RockSampleProblem(7, 8, state, rocks, rs.init_particles_belief(8, 200, state))
    out = {}
    for depth in (3, 20, 90):
        times = []
        for k in range(repeats + 1):
            world = make()
            planner = pomdp_py.POMCP(max_depth=depth - 1, discount_factor=0.95, num_sims=sims,
                                     exploration_const=110, rollout_policy=world.agent.policy_model)
            start = time.process_time()
            planner.plan(world.agent)
            if k:
                times.append(time.process_time() - start)
        out[depth] = statistics.median(times)
    print(json.dumps(out))
""")


def _model(problem: str, compiled: bool):
    if problem == "tiger":
        from ignota.models.worlds import tiger

        return tiger()
    if compiled:
        from ignota.models.pomdpx import read_pomdpx

        return read_pomdpx(ROCKSAMPLE_FILE)
    from ignota.models.worlds.rocksample import RockSample

    return RockSample()


def ours(problem: str, compiled: bool, sims: int, repeats: int, preferred: bool = False) -> dict[int, float]:
    """Median seconds per planning call of ``sims`` simulations, per depth."""
    import torch

    from ignota.policies.pomcp import POMCP

    model = _model(problem, compiled)
    first = 0 if problem == "tiger" else None
    rollout = "random"
    if preferred:
        from ignota.models.worlds.rocksample import RockSample

        rollout = RockSample().preferred_actions(**PREFERRED)
    out = {}
    for depth in DEPTHS:
        agent = POMCP(model, simulations=sims, max_depth=depth, compiled=compiled, exploration=110.0,
                      rollout=rollout)
        agent.reset(first, torch.Generator().manual_seed(0))
        agent.search()  # warm-up (compilation)
        times = []
        for _ in range(repeats):
            agent.reset(first, torch.Generator().manual_seed(len(times)))
            start = time.process_time()
            agent.search()
            times.append(time.process_time() - start)
        out[depth] = statistics.median(times)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--simulations", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--problems", nargs="+", default=["tiger", "rocksample"], choices=["tiger", "rocksample"])
    parser.add_argument("--pomdp-py", default=None, metavar="PYTHON")
    args = parser.parse_args(argv)
    report = {}
    for problem in args.problems:
        rows = {"ignota compiled": ours(problem, True, args.simulations, args.repeats),
                "ignota python": ours(problem, False, args.simulations, max(3, args.repeats // 5))}
        if problem == "rocksample":
            rows["ignota preferred"] = ours(problem, True, args.simulations, args.repeats, preferred=True)
        if args.pomdp_py:
            done = subprocess.run([args.pomdp_py, "-c", POMDP_PY, str(args.simulations), str(args.repeats), problem],
                                  capture_output=True, text=True, timeout=3600)
            if done.returncode == 0:
                rows["pomdp-py POMCP"] = {int(k): v for k, v in json.loads(done.stdout.strip().splitlines()[-1]).items()}
            else:
                print(f"pomdp-py failed: {done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
        base = rows.get("pomdp-py POMCP")
        print(f"{problem}, {args.simulations} simulations per planning call, median of {args.repeats}")
        print(f"{'planner':18s}" + "".join(f" | depth {d:2d}: ms, sims/s" + (", x pomdp-py" if base else "")
                                           for d in DEPTHS))
        for name, times in rows.items():
            cells = []
            for d in DEPTHS:
                cell = f"{1e3 * times[d]:9.3f}, {args.simulations / times[d]:10.0f}"
                if base:
                    cell += f", {base[d] / times[d]:6.1f}"
                cells.append(cell)
            print(f"{name:18s} | " + " | ".join(cells))
        report[problem] = rows
    print(json.dumps({"simulations": args.simulations, "seconds_per_call": report}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
