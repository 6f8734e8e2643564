"""POMCP simulations per second on Tiger (issue 14, part 5), ours beside pomdp-py's in one run.

    .venv/bin/python benchmarks/bench_pomcp.py [--simulations 1000] [--repeats 20]
        [--pomdp-py /path/to/python-with-pomdp_py]

For each depth (3, 20 and 90, the last where ``0.95^d`` falls below 0.01) one planning call
of ``--simulations`` simulations from the uniform belief, timed ``--repeats`` times after a
warm-up call; prints the median seconds per call and simulations per second of

- ``ignota compiled``: :class:`ignota.policies.pomcp.POMCP` on the numba path (the default for
  a tabular model),
- ``ignota python``: the same planner with ``compiled=False`` (any generative model),
- ``pomdp-py POMCP``: pomdp-py's POMCP on its own Tiger (Cython), in a subprocess of the
  interpreter given by ``--pomdp-py`` (skipped without it; pomdp-py is not a dependency:
  ``python -m venv /tmp/ppy && /tmp/ppy/bin/pip install pomdp-py``),

and the ratios against pomdp-py measured in the same run. The machine is shared and noisy:
compare ratios, not seconds.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import textwrap
import time

DEPTHS = (3, 20, 90)

POMDP_PY = textwrap.dedent("""
    import json, random, statistics, sys, time
    import pomdp_py
    from pomdp_py.problems.tiger.tiger_problem import TigerState, make_tiger
    sims, repeats = int(sys.argv[1]), int(sys.argv[2])
    random.seed(0)
    out = {}
    for depth in (3, 20, 90):
        times = []
        for k in range(repeats + 1):
            tiger = make_tiger(init_state="tiger-left")
            belief = pomdp_py.Histogram({TigerState("tiger-left"): 0.5, TigerState("tiger-right"): 0.5})
            tiger.agent.set_belief(pomdp_py.Particles.from_histogram(belief, num_particles=1000), prior=True)
            planner = pomdp_py.POMCP(max_depth=depth, discount_factor=0.95, num_sims=sims,
                                     exploration_const=110, rollout_policy=tiger.agent.policy_model)
            start = time.perf_counter()
            planner.plan(tiger.agent)
            if k:
                times.append(time.perf_counter() - start)
        out[depth] = statistics.median(times)
    print(json.dumps(out))
""")


def ours(compiled: bool, sims: int, repeats: int) -> dict[int, float]:
    import torch

    from ignota.models.worlds import tiger
    from ignota.policies.pomcp import POMCP

    p = tiger()
    out = {}
    for depth in DEPTHS:
        agent = POMCP(p, simulations=sims, max_depth=depth, compiled=compiled)
        agent.reset(0, torch.Generator().manual_seed(0))
        agent.search()  # warm-up (compilation)
        times = []
        for _ in range(repeats):
            agent.reset(0, torch.Generator().manual_seed(len(times)))
            start = time.perf_counter()
            agent.search()
            times.append(time.perf_counter() - start)
        out[depth] = statistics.median(times)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--simulations", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--pomdp-py", default=None, metavar="PYTHON")
    args = parser.parse_args(argv)
    rows = {"ignota compiled": ours(True, args.simulations, args.repeats),
            "ignota python": ours(False, args.simulations, max(3, args.repeats // 5))}
    if args.pomdp_py:
        done = subprocess.run([args.pomdp_py, "-c", POMDP_PY, str(args.simulations), str(args.repeats)],
                              capture_output=True, text=True, timeout=3600)
        if done.returncode == 0:
            rows["pomdp-py POMCP"] = {int(k): v for k, v in json.loads(done.stdout.strip().splitlines()[-1]).items()}
        else:
            print(f"pomdp-py failed: {done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
    base = rows.get("pomdp-py POMCP")
    print(f"Tiger, {args.simulations} simulations per planning call, median of {args.repeats}")
    print(f"{'planner':18s}" + "".join(f" | depth {d:2d}: ms, sims/s" + (", x pomdp-py" if base else "") for d in DEPTHS))
    for name, times in rows.items():
        cells = []
        for d in DEPTHS:
            cell = f"{1e3 * times[d]:9.3f}, {args.simulations / times[d]:10.0f}"
            if base:
                cell += f", {base[d] / times[d]:6.1f}"
            cells.append(cell)
        print(f"{name:18s} | " + " | ".join(cells))
    print(json.dumps({"simulations": args.simulations, "seconds_per_call": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
