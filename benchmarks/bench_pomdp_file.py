""".POMDP parsing and the gymnasium view, against baselines measured in the same run.

- Parsing: ``parse_pomdp`` on a generated dense file (60 states, outcome-dependent reward,
  about 3 MB of matrices) and on a file of single entries (``T: a : s : s' p`` lines, the style
  of ``aloha-10max``), against the floor of any text reader: ``float`` of every number token
  (``np.array(text.split()[numbers], dtype=float)``) with no grammar at all. Also the shared
  ``machine.pomdp`` and ``hallway2.pomdp`` when ``../shared`` is present.
- Sampling: ``POMDPEnv.step`` steps per second on Tunnels against ``sample_episode`` with a
  random agent (``torch.multinomial`` per draw) on the same model.

    .venv/bin/python benchmarks/bench_pomdp_file.py
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import torch

from ignota.models import RandomAgent, TabularPOMDP, sample_episode
from ignota.models.gym_env import POMDPEnv
from ignota.models.pomdp_file import format_pomdp, parse_pomdp
from ignota.models.worlds import make_world

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "pomdp"


def best_of(fn, repeats=3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def float_floor(text: str) -> float:
    """Seconds to convert every number token of ``text`` to float, no grammar (the floor)."""
    def run():
        tokens = re.sub(r"#[^\n]*", "", text).replace(":", " ").split()
        numbers = [t for t in tokens if t[0] in "0123456789-+."]
        np.array(numbers, dtype=np.float64)
    return best_of(run)


def stochastic(rng, shape):
    x = rng.random(shape)
    return x / x.sum(-1, keepdims=True)


def parse_rows():
    rng = np.random.default_rng(0)
    S, A, O = 60, 2, 21
    dense = TabularPOMDP(torch.as_tensor(stochastic(rng, (A, S, S))), torch.as_tensor(stochastic(rng, (A, S, O))),
                         torch.as_tensor(rng.normal(size=(A, S, S, O))), torch.full((S,), 1 / S), 0.95)
    S, A, O = 120, 8, 3
    t = stochastic(rng, (A, S, S)) * (rng.random((A, S, S)) < 0.1)
    t[..., 0] += 1e-3
    sparse = TabularPOMDP(torch.as_tensor(t / t.sum(-1, keepdims=True)), torch.as_tensor(stochastic(rng, (A, S, O))),
                          torch.as_tensor(rng.normal(size=(A, S, 1, 1))), torch.full((S,), 1 / S), 0.95)
    texts = [("dense 60 states, R(a,s,s',o) matrices", format_pomdp(dense)),
             ("single entries, 120 states (aloha style)", format_pomdp(sparse))]
    for name in ("machine.pomdp", "hallway2.pomdp"):
        if (SHARED / name).exists():
            texts.append((f"shared {name}", (SHARED / name).read_text()))
    for label, text in texts:
        floor = float_floor(text)
        ours = best_of(lambda: parse_pomdp(text))
        print(f"| parse {label} ({len(text) / 1e6:.2f} MB) | float() of every number {floor:.3f} s "
              f"| parse_pomdp {ours:.3f} s | x{ours / floor:.1f} slower |")


def sampling_rows():
    model = make_world("tunnels")
    steps = 20_000
    env = POMDPEnv(model, max_steps=steps)
    rng = np.random.default_rng(0)
    actions = rng.integers(model.num_actions, size=steps)

    def run_env():
        env.reset(seed=0)
        for a in actions:
            _, _, terminated, truncated, _ = env.step(int(a))
            if terminated or truncated:
                env.reset()

    def run_sample_episode():
        generator = torch.Generator().manual_seed(0)
        agent = RandomAgent(model.num_actions)
        done = 0
        while done < steps:
            done += len(sample_episode(model, agent, generator, max_steps=steps - done).actions)

    env_time = best_of(run_env, 2)
    base_time = best_of(run_sample_episode, 2)
    print(f"| {steps} random steps on Tunnels | sample_episode {steps / base_time:,.0f} steps/s "
          f"| POMDPEnv.step {steps / env_time:,.0f} steps/s | x{base_time / env_time:.1f} faster |")


if __name__ == "__main__":
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    print("| task | baseline | ignota | ratio |")
    print("|---|---|---|---|")
    parse_rows()
    sampling_rows()
