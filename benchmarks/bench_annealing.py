"""Paper-scale population simulated annealing: seconds for one population-10 run (thesis 5.5
protocol: 1000 proposals per individual per temperature step, 10 episodes each, temperature
100 to 0.001 by 0.9, 1-5 states, cloning 0.10, jumping 0.05), one thread, against a baseline
measured in the same run: the same number of episodes of the same controllers through the
straightforward torch batch engine, extrapolated from one iteration.

Run: ``.venv/bin/python benchmarks/bench_annealing.py [WORLD ...]`` (default load-unload m-maze).

``--general [WORLD ...]``: instead, two temperature steps of a small search (population 10, 20
proposals, 10 episodes) on the world's gymnasium view through the compiled kernel and through
the general path (Python chains over ``rollout_env``), env steps per second and their ratio.
"""

from __future__ import annotations

import sys
import time

import torch

from ignota.models.worlds import make_world
from ignota.policies.annealing import AnnealingConfig, population_annealing
from ignota.policies.fsc import FSC
from ignota.policies.rollout import rollout_torch, set_threads


def main(worlds: list[str]) -> None:
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    set_threads(1)
    for name in worlds:
        world = make_world(name)
        t0 = time.perf_counter()
        res = population_annealing(world, AnnealingConfig(), torch.Generator().manual_seed(0), progress=False)
        seconds = time.perf_counter() - t0
        # baseline: torch batch rollouts of a uniform one-state controller, steps per second
        gen = torch.Generator().manual_seed(1)
        t1 = time.perf_counter()
        _, lengths = rollout_torch(world, FSC.uniform(1, world.num_actions, world.num_observations), 10000, gen)
        torch_rate = int(lengths.sum()) / (time.perf_counter() - t1)
        rate = res.env_steps / seconds
        print(f"{name}: {seconds:.1f} s, {res.iterations} temperature steps ({res.stopped}), "
              f"{res.env_steps / 1e6:.0f} M env steps, {rate / 1e6:.1f} M steps/s "
              f"(torch batch {torch_rate / 1e6:.2f} M steps/s: x{rate / torch_rate:.0f}; "
              f"the same run through it would take about {res.env_steps / torch_rate / 3600:.1f} h); "
              f"best estimated return {res.estimated_returns.max().item():.2f}")


def general_vs_fast(worlds: list[str]) -> None:
    from ignota.models.gym_env import make_env

    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    set_threads(1)
    cfg = AnnealingConfig(proposals=20, max_iterations=2)
    for name in worlds:
        env = make_env(make_world(name))
        rates = {}
        for engine in ("fast", "general"):
            population_annealing(env, AnnealingConfig(proposals=1, max_iterations=1), torch.Generator(), engine=engine)
            t0 = time.perf_counter()
            res = population_annealing(env, cfg, torch.Generator().manual_seed(0), engine=engine, progress=False)
            rates[engine] = res.env_steps / (time.perf_counter() - t0)
        print(f"{name}: kernel {rates['fast'] / 1e6:.2f} M steps/s, general path {rates['general'] / 1e3:.1f} k steps/s "
              f"(kernel / general = {rates['fast'] / rates['general']:.0f})")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--general"]:
        general_vs_fast(sys.argv[2:] or ["load-unload"])
    else:
        main(sys.argv[1:] or ["load-unload", "m-maze"])
