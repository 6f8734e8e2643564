"""Scan matching speed (models/scan_matching.py, models/laser.py) on real ACES scans.

Prints, for the Austin data set's scans (thesis 7.5.2):
- time per match: IDC one pair at a time, IDC batched (``pairwise_match_errors``), correlative
  matching by branch and bound, and correlative by brute force over the same grid (baseline);
- the full pairwise matrix of the Austin set (31 scans, 930 ordered pairs) with both matchers.
Ratios are against baselines measured in the same run. ``--quick`` uses fewer pairs and skips
the full matrices.

    .venv/bin/python benchmarks/bench_scan_matching.py [--quick] [--device cuda]
    .venv/bin/python benchmarks/bench_scan_matching.py --front-end austin csail   # cold-cache front end
    .venv/bin/python benchmarks/bench_scan_matching.py --front-end ../shared/data/robot/aces-corrected.log.gz
    .venv/bin/python benchmarks/bench_scan_matching.py --ari austin csail          # laser scale by ARI
    .venv/bin/python benchmarks/bench_scan_matching.py --odometry-ari austin csail # odometry prior by ARI

``--front-end``'s library calls and ``--ari`` need an empty ``$IGNOTA_CACHE`` for cold-cache numbers (its
command-line runs each get a fresh one).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from ignota.models.laser import pairwise_match_errors
from ignota.models.robot_data import austin_dataset
from ignota.models.scan_matching import CorrelativeTable, correlative_match, idc


def brute_force_correlative(ref, new, table, translation_window, rotation_step):
    """Every (dtheta, dx, dy) of the grid scored on the fine table (no bounds)."""
    res = table.resolution
    n_t = int(math.floor(translation_window / res + 1e-9))
    n_rot = int(math.ceil(math.pi / rotation_step))
    angles = rotation_step * torch.arange(-n_rot, n_rot, dtype=torch.float64)
    P = torch.as_tensor(new)
    c, s = torch.cos(angles)[:, None], torch.sin(angles)[:, None]
    rot = torch.stack([c * P[:, 0] - s * P[:, 1], s * P[:, 0] + c * P[:, 1]], -1)
    cells = table.cells(rot)
    W = table.shape[1]
    off = torch.arange(-n_t, n_t + 1)
    shifts = (off[:, None] * W + off[None, :]).reshape(-1)
    best = -math.inf
    for a in range(len(angles)):
        best = max(best, float(table.score(cells[a : a + 1], shifts).max()))
    return best


def _clock():
    return time.perf_counter(), time.process_time()


def _since(start):
    w, c = start
    return time.perf_counter() - w, time.process_time() - c


def _cli_map(name: str, iterations: int, device: str, matcher: str | None, fresh_numba: bool = False) -> dict:
    """``ignota map NAME --model itm --iterations N --json`` as a subprocess from a cold cache (a fresh
    ``$IGNOTA_CACHE``): wall and CPU seconds (the child's user + system time) and its JSON.
    ``fresh_numba``: also an empty ``NUMBA_CACHE_DIR`` (the first run after installing, which
    compiles the sampler's kernels)."""
    import json
    import os
    import resource
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    exe = Path(sys.executable).with_name("ignota")
    cmd = [str(exe), "map", name, "--model", "itm", "--iterations", str(iterations), "--json", "--device", device]
    if matcher is not None:
        cmd += ["--matcher", matcher]
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, IGNOTA_CACHE=cache)
        if fresh_numba:
            env["NUMBA_CACHE_DIR"] = str(Path(cache) / "numba")
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall": wall, "cpu": cpu, "json": json.loads(out.stdout)}


def front_end(names, baseline_scans: int, iterations: int, device: str, full_baseline=("austin",),
              fresh_numba: bool = False) -> None:
    """The front end of ``ignota map LOG`` from a cold cache, the previous one (IDC, as the command
    line used before) against the batched correlative one, in one run:

    - library calls: the full pairwise matrix with the batched correlative matcher (the default)
      and with IDC (on the logs in ``full_baseline``; elsewhere IDC and the pair-by-pair
      correlative loop are timed on the matrix of the first ``baseline_scans`` scans and
      extrapolated), pairs matched per CPU second of each; 1000 ITM sweeps on the result;
    - the command line end to end as a subprocess, ``ignota map LOG --model itm --iterations N``
      from a cold cache, with the default matcher and with ``--matcher idc`` (the latter only on
      the logs in ``full_baseline``; elsewhere estimated as the default run with its matching
      time replaced by IDC's extrapolated one). Ratios in CPU and wall seconds."""
    from ignota.inference.map_summary import fit_map
    from ignota.models.laser import LaserSensor
    from ignota.models.robot_data import carmen_dataset, csail_dataset
    from ignota.models.sensors import OdometrySensor, ProductSensor

    torch.set_default_dtype(torch.float64)
    for name in names:
        ds = austin_dataset() if name == "austin" else csail_dataset() if name == "csail" else carmen_dataset(name)
        pts = ds.points()
        T = len(pts)
        n = T * (T - 1)
        sub = pts[:baseline_scans]
        m = len(sub) * (len(sub) - 1)
        full = name in full_baseline
        print(f"{name}: {T} observations, {np.mean([len(p) for p in pts]):.0f} points per scan, {n} ordered pairs")
        rates = {}
        runs = [("idc", "IDC (previous CLI)", dict(method="idc"), pts if full else sub),
                ("loop", "correlative, pair by pair", dict(method="correlative", batched=False), sub)]
        for key, label, kw, scans in runs:
            k = len(scans) * (len(scans) - 1)
            t = _clock()
            pairwise_match_errors(scans, device=device, **kw)
            wall, cpu = _since(t)
            rates[key] = k / cpu
            how = "full matrix" if k == n else f"{k} pairs; full matrix ~{n / (k / cpu):6.0f} CPU s"
            print(f"  {label:28s}: {k / cpu:7.1f} pairs per CPU second ({cpu:.1f} CPU s, {wall:.1f} s wall; {how})")
        t = _clock()
        errors = pairwise_match_errors(pts, "correlative", device=device)
        wall, cpu = _since(t)
        new = n / cpu
        print(f"  {'correlative, batched':28s}: {new:7.1f} pairs per CPU second ({n} pairs: {cpu:.1f} CPU s, {wall:.1f} s wall)"
              f"  -> {new / rates['idc']:.1f}x IDC, {new / rates['loop']:.1f}x the loop")
        odo = ds.odometry[:, :2]
        sensor = ProductSensor(LaserSensor(), OdometrySensor(odo.mean(0).tolist(), 10.0, 3.0))
        t = _clock()
        summary, _, _ = fit_map(sensor, (errors, odo), model="itm", iterations=iterations, truth=ds.labels.tolist())
        swall, scpu = _since(t)
        idc_total = n / rates["idc"] + scpu
        print(f"  {iterations} ITM sweeps: {scpu:.1f} CPU s; best ARI {summary.best_adjusted_rand_index:.3f}")
        print(f"  library, matching + sampling (CPU): batched {cpu + scpu:.1f} s against IDC {idc_total:.0f} s"
              f"{'' if full else ' (extrapolated)'} -> {idc_total / (cpu + scpu):.1f}x")
        cli = _cli_map(name, iterations, device, None)
        print(f"  CLI, cold cache, default matcher: {cli['cpu']:.1f} CPU s, {cli['wall']:.1f} s wall; best ARI "
              f"{cli['json']['best_adjusted_rand_index']:.3f}")
        if fresh_numba:
            first = _cli_map(name, iterations, device, None, fresh_numba=True)
            print(f"  CLI, cold cache, fresh numba cache (first run after installing): {first['cpu']:.1f} CPU s, "
                  f"{first['wall']:.1f} s wall")
        if full:
            old = _cli_map(name, iterations, device, "idc")
            print(f"  CLI, cold cache, --matcher idc : {old['cpu']:.1f} CPU s, {old['wall']:.1f} s wall; best ARI "
                  f"{old['json']['best_adjusted_rand_index']:.3f}")
            print(f"  CLI end to end: {old['cpu'] / cli['cpu']:.1f}x faster in CPU time, {old['wall'] / cli['wall']:.1f}x "
                  f"in wall time")
        else:
            est = cli["cpu"] - cpu + n / rates["idc"]
            print(f"  CLI end to end: ~{est / cli['cpu']:.1f}x faster in CPU time (IDC run estimated at {est:.0f} CPU s:"
                  f" the default run with IDC's extrapolated matching time)")


def laser_scale_ari(names, seeds, iterations: int) -> None:
    """Best-map ARI of the ITM (the CLI's defaults otherwise) for each LaserSensor scale, on data
    sets drawn with several seeds (docs/deviations.md, Chapter 7: the default laser scale)."""
    from ignota.inference.map_summary import fit_map
    from ignota.models.laser import LaserSensor
    from ignota.models.robot_data import csail_dataset
    from ignota.models.sensors import OdometrySensor, ProductSensor

    torch.set_default_dtype(torch.float64)
    for name in names:
        table = {}
        for seed in seeds:
            ds = austin_dataset(seed=seed) if name == "austin" else csail_dataset(seed=seed)
            errors = ds.match_errors("correlative")
            odo = ds.odometry[:, :2]
            for scale in ("std", "rms", "mean"):
                sensor = ProductSensor(LaserSensor(scale=scale), OdometrySensor(odo.mean(0).tolist(), 10.0, 3.0))
                s, _, _ = fit_map(sensor, (errors, odo), model="itm", iterations=iterations, truth=ds.labels.tolist())
                table.setdefault(scale, []).append(s.best_adjusted_rand_index)
        for scale, v in table.items():
            print(f"{name} scale={scale:4s}: best ARI {' '.join(f'{a:.3f}' for a in v)}  mean {np.mean(v):.3f}")


def odometry_prior_ari(names, seeds, sampler_seeds, iterations: int, priors=None,
                       place_separation: float = 8.0) -> None:
    """Best-map ARI of the ITM with the command line's defaults and each odometry prior
    (``load_problem(odometry_prior=...)``, as ``ignota map`` calls it), per data seed and sampler
    seed, with the best map's splits and merges of true places (docs/deviations.md, issue 15)."""
    from ignota.experiments.topological_maps import (
        DEFAULT_LASER_SCALE,
        DEFAULT_MATCHER,
        ODOMETRY_PRIORS,
        load_problem,
    )
    from ignota.inference.map_summary import fit_map

    torch.set_default_dtype(torch.float64)
    for name in names:
        table = {}
        for seed in seeds:
            for prior in priors or ODOMETRY_PRIORS:
                p = load_problem(name, seed=seed, matcher=DEFAULT_MATCHER, laser_scale=DEFAULT_LASER_SCALE,
                                 odometry_prior=prior, place_separation=place_separation)
                truth = np.asarray(p.truth)
                for chain_seed in sampler_seeds:
                    s, _, _ = fit_map(p.sensor, p.observations, model="itm", iterations=iterations, seed=chain_seed,
                                      truth=p.truth)
                    best = np.asarray(s.best_places)
                    splits = sum(len(set(best[truth == k])) - 1 for k in set(truth))
                    merges = sum(len(set(truth[best == k])) - 1 for k in set(best))
                    table.setdefault(prior, []).append(s.best_adjusted_rand_index)
                    print(f"{name} data seed {seed} {prior:6s} sampler seed {chain_seed}: best ARI "
                          f"{s.best_adjusted_rand_index:.3f}, {s.best_num_places} places for {len(set(truth))} "
                          f"({splits} splits, {merges} merges)", flush=True)
        for prior, v in table.items():
            print(f"{name} odometry prior {prior:6s}: mean best ARI {np.mean(v):.3f}, lowest {np.min(v):.3f} ({len(v)} runs)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--front-end", nargs="*", metavar="LOG",
                    help="time the map front end on these logs (austin, csail or CARMEN files such as the shared "
                         "aces-corrected.log.gz; cold cache) and stop")
    ap.add_argument("--baseline-scans", type=int, default=8, help="scans whose matrix times the baselines")
    ap.add_argument("--full-baseline", nargs="*", default=["austin"], metavar="LOG",
                    help="logs whose baseline (IDC) runs on the full matrix and through the CLI (default austin)")
    ap.add_argument("--fresh-numba", action="store_true",
                    help="with --front-end: also time the CLI with an empty numba cache (the first run after installing)")
    ap.add_argument("--ari", nargs="*", metavar="LOG", choices=("austin", "csail"),
                    help="best-map ARI per laser scale on these logs (seeds 0-2) and stop")
    ap.add_argument("--odometry-ari", nargs="*", metavar="LOG",
                    help="best-map ARI per odometry prior on these logs (austin, csail or CARMEN files; data seeds "
                         "0-5, sampler seeds 0-1) and stop")
    ap.add_argument("--data-seeds", type=int, default=6, help="--odometry-ari: data seeds 0..N-1 (default 6)")
    ap.add_argument("--sampler-seeds", type=int, default=2, help="--odometry-ari: sampler seeds 0..N-1 (default 2)")
    ap.add_argument("--priors", nargs="*", default=None, help="--odometry-ari: odometry priors (default all)")
    ap.add_argument("--place-separation", type=float, default=8.0, help="--odometry-ari: place separation (m)")
    ap.add_argument("--iterations", type=int, default=1000)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.front_end is not None:
        front_end(args.front_end or ["austin", "csail"], args.baseline_scans, args.iterations, args.device,
                  args.full_baseline, args.fresh_numba)
        return
    if args.odometry_ari is not None:
        odometry_prior_ari(args.odometry_ari or ["austin", "csail"], range(args.data_seeds), range(args.sampler_seeds),
                           args.iterations, args.priors, args.place_separation)
        return
    if args.ari is not None:
        laser_scale_ari(args.ari or ["austin", "csail"], [0, 1, 2], args.iterations)
        return
    d = austin_dataset()
    pts = d.points()
    T = len(pts)
    rng = np.random.default_rng(0)
    n_pairs = 6 if args.quick else 20
    pairs = [tuple(rng.choice(T, 2, replace=False)) for _ in range(n_pairs)]
    print(f"Austin set: {T} scans, {np.mean([len(p) for p in pts]):.0f} valid points per scan; device {args.device}")

    t = time.perf_counter()
    for i, j in pairs:
        idc(pts[i], pts[j], device=args.device)
    idc_single = (time.perf_counter() - t) / n_pairs
    sub = sorted({k for p in pairs for k in p})[: (5 if args.quick else 10)]
    t = time.perf_counter()
    pairwise_match_errors([pts[k] for k in sub], "idc", device=args.device)
    idc_batched = (time.perf_counter() - t) / (len(sub) * (len(sub) - 1))
    print(f"IDC, one pair at a time : {idc_single * 1e3:8.1f} ms/match")
    print(f"IDC, batched            : {idc_batched * 1e3:8.1f} ms/match  ({idc_single / idc_batched:.2f}x the one-at-a-time loop)")

    window, step = 2.0, math.radians(1.0)
    n_bf = 2 if args.quick else 4
    t_bb = t_bf = 0.0
    agree = 0
    for i, j in pairs[:n_bf]:
        table = CorrelativeTable(pts[i], 0.05, 0.1, window, 4, device=args.device)
        t = time.perf_counter()
        r = correlative_match(pts[i], pts[j], table=table, translation_window=window, rotation_step=step,
                              refine=False, device=args.device)
        t_bb += time.perf_counter() - t
        t = time.perf_counter()
        best = brute_force_correlative(pts[i], pts[j], table, window, step)
        t_bf += time.perf_counter() - t
        agree += abs(best - r.score) <= 1e-4 * max(1.0, abs(best))
    print(f"correlative, brute force: {t_bf / n_bf * 1e3:8.1f} ms/match (360 rotations x 81 x 81 translations)")
    print(f"correlative, B&B        : {t_bb / n_bf * 1e3:8.1f} ms/match  ({t_bf / t_bb:.1f}x brute force; "
          f"same optimum in {agree}/{n_bf})")
    t = time.perf_counter()
    for i, j in pairs[:n_bf]:
        correlative_match(pts[i], pts[j], device=args.device)
    print(f"correlative + IDC refine: {(time.perf_counter() - t) / n_bf * 1e3:8.1f} ms/match")
    if args.quick:
        return
    for method in ("idc", "correlative"):
        t = time.perf_counter()
        pairwise_match_errors(pts, method, device=args.device, progress=False)
        el = time.perf_counter() - t
        print(f"full pairwise matrix, {method:11s}: {el:7.1f} s for {T * (T - 1)} matches ({el / (T * (T - 1)) * 1e3:.0f} ms/match)")


if __name__ == "__main__":
    main()
