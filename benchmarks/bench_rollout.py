"""Rollout engine throughput against the two baselines of the issue, measured side by side.

Two settings, each with a 5-state stochastic FSC (weights U[0.1, 2], tau 1):

- ``dense-10``: a random dense POMDP with 10 states, 2 actions, 3 observations and no terminal
  state, every episode 200 steps (the setting of ``../shared/reference/values.md``'s baseline
  figures: sample action, next state, observation, next memory state; the torch batch stays full);
- ``load-unload``: the goal task of thesis 5.4 (10 states), episodes ending at the goal or after
  1000 steps (the setting of the annealing runs; the torch batch empties unevenly).

Engines: baseline 1, a straightforward Python loop over precomputed cumulative tables
(:func:`ignota.policies.rollout.rollout_python`); baseline 2, a straightforward torch batch of
10,000 episodes advanced in lock step (:func:`ignota.policies.rollout.rollout_torch`); ignota's
compiled kernel (:func:`ignota.policies.rollout.rollout`) with 1 and 2 threads; and the general
path (:func:`ignota.policies.rollout.rollout_env`, what any gymnasium environment without a
tabular model gets) on the same world as ignota's ``POMDPEnv``, single and as a sync vector env of
8, so its cost per step against the fast path is measured in the same run.

Run: ``.venv/bin/python benchmarks/bench_rollout.py`` (env steps per second and ratios).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ignota.models import TabularPOMDP
from ignota.models.worlds import make_world
from ignota.policies.fsc import FSC
from ignota.policies.rollout import rollout, rollout_python, rollout_torch, set_threads, world_tables


def dense_world(gen: torch.Generator) -> TabularPOMDP:
    T = torch.rand(2, 10, 10, generator=gen) + 0.05
    O = torch.rand(2, 10, 3, generator=gen) + 0.05
    R = torch.randn(2, 10, 1, 1, generator=gen)
    return TabularPOMDP(T / T.sum(-1, keepdim=True), O / O.sum(-1, keepdim=True), R,
                        torch.full((10,), 0.1), 0.95, name="dense-10")


def best_of(fn, repeats: int = 3) -> tuple[float, int]:
    best, steps = float("inf"), 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        steps = fn()
        best = min(best, time.perf_counter() - t0)
    return best, steps


def bench(world: TabularPOMDP, max_steps: int, gen: torch.Generator) -> list[tuple[str, float]]:
    fsc = FSC.random(5, world.num_actions, world.num_observations, gen)
    tables = world_tables(world)
    rollout(tables, fsc, 100, gen, max_steps=max_steps)  # compile (cached on disk after the first run)
    rng = np.random.default_rng(0)
    t_py, n_py = best_of(lambda: int(rollout_python(tables, fsc, 1000, rng, max_steps)[1].sum()), 2)
    t_th, n_th = best_of(lambda: int(rollout_torch(world, fsc, 10000, gen, max_steps)[1].sum()), 2)
    rows = [("python loop (baseline 1)", n_py / t_py), ("torch batch of 10,000 (baseline 2)", n_th / t_th)]
    for threads in (1, 2):
        set_threads(threads)
        t, n = best_of(lambda: rollout(tables, fsc, 10000, gen, max_steps=max_steps).env_steps)
        rows.append((f"ignota kernel, {threads} thread(s), 10,000 episodes", n / t))
    import gymnasium

    from ignota.models.gym_env import make_env

    env = make_env(world, max_steps=max_steps)
    t, n = best_of(lambda: rollout(env, fsc, 200, gen, max_steps=max_steps, engine="general").env_steps, 2)
    rows.append(("general path, POMDPEnv, 200 episodes", n / t))
    venv = gymnasium.vector.SyncVectorEnv([lambda: make_env(world, max_steps=max_steps)] * 8)
    t, n = best_of(lambda: rollout(venv, fsc, 200, gen, max_steps=max_steps, engine="general").env_steps, 2)
    rows.append(("general path, SyncVectorEnv x 8, 200 episodes", n / t))
    return rows


def main() -> None:
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    gen = torch.Generator().manual_seed(0)
    for world, max_steps in ((dense_world(gen), 200), (make_world("load-unload"), 1000)):
        rows = bench(world, max_steps, gen)
        print(f"\n{world.name}: {'engine':50s} {'steps/s':>10s} {'x python':>9s} {'x torch':>8s} {'/ kernel 1':>10s}")
        kernel = rows[2][1]
        for name, rate in rows:
            print(f"  {name:60s} {rate / 1e6:8.3f} M {rate / rows[0][1]:9.2f} {rate / rows[1][1]:8.2f} "
                  f"{kernel / rate:10.1f}")


if __name__ == "__main__":
    main()
