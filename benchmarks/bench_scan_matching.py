"""Scan matching speed (models/scan_matching.py, models/laser.py) on real ACES scans.

Prints, for the Austin data set's scans (thesis 7.5.2):
- time per match: IDC one pair at a time, IDC batched (``pairwise_match_errors``), correlative
  matching by branch and bound, and correlative by brute force over the same grid (baseline);
- the full pairwise matrix of the Austin set (31 scans, 930 ordered pairs) with both matchers.
Ratios are against baselines measured in the same run. ``--quick`` uses fewer pairs and skips
the full matrices.

    .venv/bin/python benchmarks/bench_scan_matching.py [--quick] [--device cuda]
    .venv/bin/python benchmarks/bench_scan_matching.py --front-end austin csail   # cold-cache front end
    .venv/bin/python benchmarks/bench_scan_matching.py --ari austin csail          # laser scale by ARI

``--front-end`` and ``--ari`` need an empty ``$IGNOTA_CACHE`` for cold-cache numbers.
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


def front_end(names, baseline_scans: int, iterations: int, device: str) -> None:
    """The front end of ``ignota map LOG`` from a cold cache, today's against the batched one,
    in one run: the full pairwise matrix with the batched correlative matcher (the default),
    pairs per second of the IDC matcher (today's command line) and of the pair-by-pair
    correlative loop on the matrix of the first ``baseline_scans`` scans (the full IDC matrix of
    a 345-point log is many CPU minutes), and 1000 sweeps of the ITM on the result."""
    from ignota.inference.map_summary import fit_map
    from ignota.models.laser import LaserSensor
    from ignota.models.robot_data import csail_dataset
    from ignota.models.sensors import OdometrySensor, ProductSensor

    torch.set_default_dtype(torch.float64)
    for name in names:
        ds = austin_dataset() if name == "austin" else csail_dataset()
        pts = ds.points()
        T = len(pts)
        n = T * (T - 1)
        sub = pts[:baseline_scans]
        m = len(sub) * (len(sub) - 1)
        print(f"{name}: {T} observations, {np.mean([len(p) for p in pts]):.0f} points per scan, {n} ordered pairs")
        rates = {}
        for key, label, kw in (("idc", "IDC (today's CLI)", dict(method="idc")),
                               ("loop", "correlative, pair by pair", dict(method="correlative", batched=False))):
            t = _clock()
            pairwise_match_errors(sub, device=device, **kw)
            wall, cpu = _since(t)
            rates[key] = m / cpu
            print(f"  {label:28s}: {m / cpu:7.1f} pairs per CPU second ({m} pairs; full matrix ~{n / (m / cpu):6.0f} CPU s)")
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
        print(f"  end to end (CPU): batched {cpu + scpu:.1f} s against IDC ~{idc_total:.0f} s -> {idc_total / (cpu + scpu):.1f}x")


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--front-end", nargs="*", metavar="LOG", choices=("austin", "csail"),
                    help="time the map front end on these shared logs (cold cache) and stop")
    ap.add_argument("--baseline-scans", type=int, default=8, help="scans whose matrix times the baselines")
    ap.add_argument("--ari", nargs="*", metavar="LOG", choices=("austin", "csail"),
                    help="best-map ARI per laser scale on these logs (seeds 0-2) and stop")
    ap.add_argument("--iterations", type=int, default=1000)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.front_end is not None:
        front_end(args.front_end or ["austin", "csail"], args.baseline_scans, args.iterations, args.device)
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
