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
    state = step(state, kernel.data, g, compiled)  # compile / warm
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(sweeps):
        state = step(state, kernel.data, g, compiled)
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
                           ("ptm", PTMGibbs(sensor, obs, alpha=5.0))]:
            kern.initial_params = {"assignment": sample.places}  # start at the true map
            n = max(1, sweeps * 300 // T)
            _, cpu, state = _time(kern, n)
            places = int(state.active.sum())
            cap = kern.data.capacity
            print(f"{T:6d} {name:<11} {places:7d} {cpu:9.2e} {1e6 * cpu / (T * places):14.3f} {1e6 * cpu / (T * cap):9.4f}")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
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
