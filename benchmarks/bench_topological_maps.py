"""Sweeps per second of the topological-map Gibbs kernels (thesis 7.3.2) and how a sweep's cost
grows with the number of observations.

1. Two Squares (39 observations): ITM (exact and thesis network models) and PTM, the compiled
   sweep against the generic sweep through the sensor objects (the baseline, same draws), and
   the projected time of the thesis' 5000 sweeps.
2. Synthetic data from the ITM generative model (g = 0.9 so that maps have many places; the
   truncation is 350 labels), T = 100 .. 3000: seconds per sweep, per (T x places in use) and
   per (T x capacity), each chain started at the true map (so that the places in use are
   those of the data, not of a poor start).

Run: ``.venv/bin/python benchmarks/bench_topological_maps.py [--quick]``. CPU, one thread.
``--mixing [SWEEPS] --issue15`` compares the default sampler of ``fit_map`` (batched and per
sweep) with the single-site sweeps ``ignota map`` ran before on Two Squares and Austin (issue 15's
mixing requirement). ``--mixing [SWEEPS]`` instead compares, on Two Squares and Austin, today's single-site sweeps with
sweeps plus split-merge moves, plus a blocked sweep, and plus both (effective samples
per CPU second, ratios in one run; sweeps from a single-place start to the mode's number of places;
Austin at the command line's defaults; ``--models itm-thesis`` for the urn network).
``--urn [T ...]`` instead times the thesis' urn network's Gibbs update against its
Metropolis-within-Gibbs update (``thesis_update="metropolis"``) per sweep at those T.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ignota.experiments.topological_maps import TwoSquaresConfig, two_squares_data, two_squares_sensor
from ignota.inference.gibbs_itm import ITMGibbs
from ignota.inference.gibbs_ptm import PTMGibbs
from ignota.inference.map_gibbs import step
from ignota.models.itm import ITMPrior, sample_itm
from ignota.models.sensors import ObstacleSensor, OdometrySensor, ProductSensor


def _time(kernel, sweeps, compiled=True):
    kernel.setup(0)
    state = kernel.state
    g = torch.Generator().manual_seed(0)
    update = getattr(kernel, "thesis_update", "gibbs")
    state = step(state, kernel.data, g, compiled, thesis_update=update)  # compile / warm
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(sweeps):
        state = step(state, kernel.data, g, compiled, thesis_update=update)
    return (time.perf_counter() - wall) / sweeps, (time.process_time() - cpu) / sweeps, state


def two_squares(sweeps: int, baseline_sweeps: int) -> None:
    cfg = TwoSquaresConfig()
    d = two_squares_data(cfg)
    obs = (d["obstacle"], d["odometry"])
    sensor = two_squares_sensor(cfg)
    print("Two Squares, 39 observations")
    print(f"{'kernel':<12} {'generic s/sweep':>16} {'compiled s/sweep':>17} {'ratio':>7} {'5000 sweeps (cpu s)':>20}")
    for name, make in [("itm-exact", lambda: ITMGibbs(sensor, obs, edge_model="exact")),
                       ("itm-thesis", lambda: ITMGibbs(sensor, obs, edge_model="thesis")),
                       ("ptm", lambda: PTMGibbs(sensor, obs, alpha=5.0))]:
        _, base, _ = _time(make(), baseline_sweeps, compiled=False)
        _, fast, _ = _time(make(), sweeps, compiled=True)
        print(f"{name:<12} {base:16.2e} {fast:17.2e} {base / fast:7.1f} {5000 * fast:20.2f}")


def scaling(sizes, sweeps: int) -> None:
    g = 0.9
    K = 350
    sensor = ProductSensor(ObstacleSensor(), OdometrySensor((0.0, 0.0), 100.0, 1.0))
    prior = ITMPrior(g, K)
    print(f"\nSynthetic ITM data, g = {g}, capacity {K} (cpu seconds per sweep)")
    print(f"{'T':>6} {'model':<11} {'places':>7} {'s/sweep':>9} {'us/(T*places)':>14} {'us/(T*K)':>9}")
    for T in sizes:
        gen = torch.Generator().manual_seed(T)
        while True:
            sample = sample_itm(prior, sensor, T, gen)
            if sample.complete:
                break
        obs = tuple(o.numpy() for o in sample.observations)
        for name, kern in [("itm-exact", ITMGibbs(sensor, obs, g=g, capacity=K, edge_model="exact")),
                           ("itm-thesis", ITMGibbs(sensor, obs, g=g, capacity=K, edge_model="thesis")),
                           ("thesis-mh", ITMGibbs(sensor, obs, g=g, capacity=K, edge_model="thesis",
                                                  thesis_update="metropolis")),
                           ("ptm", PTMGibbs(sensor, obs, alpha=5.0))]:
            kern.initial_params = {"assignment": sample.places}  # start at the true map
            n = max(1, sweeps * 300 // T)
            _, cpu, state = _time(kern, n)
            places = int(state.active.sum())
            cap = kern.data.capacity
            print(f"{T:6d} {name:<11} {places:7d} {cpu:9.2e} {1e6 * cpu / (T * places):14.3f} {1e6 * cpu / (T * cap):9.4f}")


def urn_scaling(sizes, sweeps: int, generic_sizes=(100, 300, 1000)) -> None:
    """The thesis' urn network (``edge_model="thesis"``): seconds per sweep of the exact Gibbs
    update (O(T) per observation) against Metropolis-within-Gibbs from the exact network's
    conditional (``thesis_update="metropolis"``), compiled and generic (the sensor object's
    path, as a user-written sensor), on synthetic ITM data (g = 0.9, capacity 350) started at
    the true map; the per-(T x places) cost and the ratio of the two in the same run."""
    g, K = 0.9, 350
    sensor = ProductSensor(ObstacleSensor(), OdometrySensor((0.0, 0.0), 100.0, 1.0))
    prior = ITMPrior(g, K)
    print(f"\nThe thesis' urn network, synthetic ITM data, g = {g}, capacity {K} (cpu seconds per sweep)")
    print(f"{'T':>6} {'path':<9} {'places':>7} {'gibbs s/sweep':>14} {'mh s/sweep':>11} {'gibbs/mh':>9} "
          f"{'mh us/(T*places)':>17}")
    for T in sizes:
        gen = torch.Generator().manual_seed(T)
        while True:
            sample = sample_itm(prior, sensor, T, gen)
            if sample.complete:
                break
        obs = tuple(o.numpy() for o in sample.observations)
        for compiled in (True, False):
            if not compiled and T not in generic_sizes:
                continue
            row = {}
            for update in ("gibbs", "metropolis"):
                kern = ITMGibbs(sensor, obs, g=g, capacity=K, edge_model="thesis", thesis_update=update)
                kern.initial_params = {"assignment": sample.places}
                n = max(1, sweeps * 300 // T) if compiled else max(1, sweeps * 30 // T)
                _, cpu, state = _time(kern, n, compiled)
                row[update] = (cpu, int(state.active.sum()), state)
            places = row["metropolis"][1]
            print(f"{T:6d} {'compiled' if compiled else 'generic':<9} {places:7d} {row['gibbs'][0]:14.2e} "
                  f"{row['metropolis'][0]:11.2e} {row['gibbs'][0] / row['metropolis'][0]:9.1f} "
                  f"{1e6 * row['metropolis'][0] / (T * places):17.3f}",
                  flush=True)


DEFAULT = {"split_merge": 40, "allocation": "sequential", "pair_temperature": 3.0}
"""``fit_map``'s default sampler for the ITM (exact network): 40 sequential split-merge moves a
sweep, half the pairs by similarity at temperature 3."""

SAMPLERS = {
    "single-site": {},
    "single-site per-sweep": {"batch": False},
    "single-site generic": {"compiled": False},
    "default": DEFAULT,
    "default per-sweep": {**DEFAULT, "batch": False},
    "urn metropolis": {"thesis_update": "metropolis"},
    "split-merge": {"split_merge": None},
    "blocked": {"blocked": 1},
    "blocked+split-merge": {"split_merge": None, "blocked": 1},
    "sequential split-merge": {"split_merge": None, "allocation": "sequential"},
    "blocked+sequential split-merge": {"split_merge": None, "blocked": 1, "allocation": "sequential"},
    "sequential split-merge, similar pairs": {"split_merge": None, "allocation": "sequential", "pair_temperature": 3.0},
    "blocked+sequential split-merge, similar pairs": {"split_merge": None, "blocked": 1, "allocation": "sequential",
                                                      "pair_temperature": 3.0},
    "blocked+sequential split-merge, similar pairs, no single-site": {
        "split_merge": None, "blocked": 1, "allocation": "sequential", "pair_temperature": 3.0, "gibbs": False},
    "joint split-merge": {"split_merge": None, "allocation": "joint"},
    "blocked+joint split-merge": {"split_merge": None, "blocked": 1, "allocation": "joint"},
    "restricted split-merge": {"split_merge": None, "allocation": "restricted"},
    "blocked+restricted split-merge": {"split_merge": None, "blocked": 1, "allocation": "restricted"},
}
"""The samplers of ``--mixing``: today's single-site sweeps (with the ITM's label swaps), plus
split-merge moves (random, sequential or restricted-Gibbs allocation), plus a blocked sweep (``None``: ``--moves``).
``run_mcmc`` runs a compiled sensor form's sweeps many per compiled call (its batched path);
``"batch": False`` runs them one per ``pyro.infer.MCMC`` sample as ``ignota map`` did before
(the same draws), and the generic sweep (``compiled=False``, the path of a sensor without a
compiled form, as the laser sensor of the robot logs ran before it had one) always runs so."""

ISSUE15 = {"two-squares": ("single-site per-sweep", "default per-sweep", "default", "single-site"),
           "austin": ("single-site generic", "single-site per-sweep", "default per-sweep", "default", "single-site")}
"""``--issue15``'s samplers per data set, the first the baseline: the thesis' single-site sweeps
as ``ignota map`` ran them before (on Austin the laser sensor's generic sweep, its compiled
per-sweep form next), against the default sampler, batched and per sweep."""


def _mixing_problem(name: str):
    """``(sensor, observations)`` of a data set for ``--mixing``: Two Squares, or Austin (the ACES
    log, 31 observations, the laser sensor on correlative match errors as ``ignota map``; the
    match matrix is read from the cache, or computed once, before any timing)."""
    if name == "two-squares":
        cfg = TwoSquaresConfig()
        d = two_squares_data(cfg)
        return two_squares_sensor(cfg), (d["obstacle"], d["odometry"])
    from ignota.experiments.topological_maps import (DEFAULT_LASER_SCALE, DEFAULT_MATCHER, DEFAULT_ODOMETRY_PRIOR,
                                                     load_problem)

    # the command line's defaults (matcher, laser scale, odometry prior)
    problem = load_problem(name, matcher=DEFAULT_MATCHER, laser_scale=DEFAULT_LASER_SCALE,
                           odometry_prior=DEFAULT_ODOMETRY_PRIOR)
    return problem.sensor, problem.observations


def mixing(sweeps: int, moves: int, datasets=("two-squares", "austin"), block_length: int = 8,
           samplers=("single-site", "split-merge", "blocked", "blocked+split-merge"), chains: int = 4,
           models=("itm", "ptm")) -> None:
    """Effective samples per CPU second of the log joint and the number of places, each sampler
    of :data:`SAMPLERS` against today's single-site sweeps measured in the same run, and the
    sweeps a chain started with every observation at one place takes to first reach the mode's
    number of places (the mode over every random-start chain of the data set and model); per
    sampler ``chains`` random-start chains (ESS, split R-hat) and as many single-place starts,
    all timed."""
    from ignota.inference.map_gibbs import run_mcmc
    from ignota.inference.map_summary import chain_diagnostics

    torch.set_default_dtype(torch.float64)
    for name in datasets:
        sensor, obs = _mixing_problem(name)
        data = sensor.prepare(obs)
        for model in models:
            rows = {}
            for sampler in samplers:
                kw = {k: (moves if v is None else v) for k, v in SAMPLERS[sampler].items()}
                batch = kw.pop("batch", True)
                if "blocked" in kw:
                    kw["block_length"] = block_length
                make = ITMGibbs if model == "itm" else PTMGibbs
                if model == "itm-thesis":
                    def make(*a, **k):
                        return ITMGibbs(*a, edge_model="thesis", **k)
                run_mcmc(make(sensor, data, seed=99, prepared=True, **kw), 3, batch=batch)  # compile before timing
                lj, pl, cpu, reach = [], [], 0.0, []
                for c in range(chains):
                    for init in ("random", "one"):
                        k = make(sensor, data, seed=c, init=init, prepared=True, **kw)
                        t = time.process_time()
                        run_mcmc(k, sweeps, batch=batch)
                        cpu += time.process_time() - t
                        if init == "random":
                            lj.append(k.history["log_joint"])
                            pl.append(k.history["num_places"])
                        else:
                            reach.append(k.history["num_places"])
                r_hat, ess = chain_diagnostics({"log_joint": lj, "num_places": pl})
                rows[sampler] = (ess, cpu, reach, r_hat, pl, lj)
            mode = np.bincount(np.concatenate([np.asarray(v[4]).ravel() for v in rows.values()])).argmax()
            base = rows[samplers[0]]
            for sampler, (ess, cpu, reach, r_hat, pl, lj) in rows.items():
                first = [next((i + 1 for i, v in enumerate(tr) if v == mode), None) for tr in reach]
                per_s = {k: ess[k] / cpu for k in ess}
                ratio = {k: per_s[k] / (base[0][k] / base[1]) for k in ess}
                print(f"{name} {model} {sampler}: {1e3 * cpu / (2 * chains * sweeps):.2f} ms/sweep; ESS/CPU s log joint "
                      f"{per_s['log_joint']:.1f} ({ratio['log_joint']:.2f}x), places {per_s['num_places']:.1f} "
                      f"({ratio['num_places']:.2f}x); ESS per 1000 sweeps {1e3 * ess['log_joint'] / (chains * sweeps):.0f}"
                      f"/{1e3 * ess['num_places'] / (chains * sweeps):.0f}; R-hat {r_hat['log_joint']:.3f}/{r_hat['num_places']:.3f}; best log joint "
                      f"{max(max(c) for c in lj):.1f}; single-place start reaches {mode} places after {first} sweeps; "
                      f"places (random starts, pooled) {_histogram(pl)}", flush=True)


def _histogram(chains) -> dict:
    counts = np.bincount(np.asarray(chains).ravel())
    total = counts.sum()
    return {int(k): round(float(c / total), 3) for k, c in enumerate(counts) if c}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--urn", type=int, nargs="*", metavar="T",
                   help="only the thesis' urn network: Gibbs against Metropolis-within-Gibbs per sweep at these T")
    p.add_argument("--mixing", type=int, nargs="?", const=1000, metavar="SWEEPS",
                   help="only the mixing comparison (single-site against split-merge), SWEEPS per chain")
    p.add_argument("--moves", type=int, default=10, help="split-merge moves per sweep in --mixing")
    p.add_argument("--block-length", type=int, default=8, help="observations per run of a blocked sweep in --mixing")
    p.add_argument("--datasets", nargs="+", default=["two-squares", "austin"], help="data sets of --mixing")
    p.add_argument("--models", nargs="+", default=["itm", "ptm"], choices=["itm", "ptm", "itm-thesis"],
                   help="models of --mixing (itm: the exact network, itm-thesis: the thesis' urn)")
    p.add_argument("--chains", type=int, default=4, help="random-start (and single-place) chains per sampler")
    p.add_argument("--issue15", action="store_true",
                   help="with --mixing: per data set the samplers of ISSUE15 (the default sampler against the "
                        "single-site sweeps ignota map ran before), ITM only unless --models says otherwise")
    p.add_argument("--samplers", nargs="+", default=["single-site", "split-merge", "blocked", "blocked+split-merge"],
                   choices=list(SAMPLERS),
                   help="samplers of --mixing, the first the baseline of the ratios")
    args = p.parse_args()
    if args.urn is not None:
        torch.set_num_threads(1)
        torch.set_default_dtype(torch.float64)
        urn_scaling(args.urn or [100, 300, 1000, 3000], 3 if args.quick else 10)
        return
    if args.mixing and args.issue15:
        torch.set_num_threads(1)
        models = tuple(args.models) if args.models != p.get_default("models") else ("itm",)
        for name in args.datasets:
            mixing(args.mixing, args.moves, (name,), args.block_length, ISSUE15[name], args.chains, models)
        return
    if args.mixing:
        torch.set_num_threads(1)
        mixing(args.mixing, args.moves, tuple(args.datasets), args.block_length, tuple(args.samplers), args.chains,
               tuple(args.models))
        return
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    if args.quick:
        two_squares(100, 10)
        scaling([100, 300], 3)
    else:
        two_squares(1000, 50)
        scaling([100, 300, 1000, 3000], 10)


if __name__ == "__main__":
    main()
