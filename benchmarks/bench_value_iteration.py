"""Value iteration and oracle rollouts: ignota's vectorised torch code against plain baselines
measured in the same run.

- Value iteration to epsilon 1e-10 on the Tunnels Maze (165 states) and the mouse maze:
  ``ignota.policies.value_iteration.value_iteration`` against the thesis' pseudo-code
  (``oneValueIteration``: loops over states and actions) written in plain Python over nested
  lists.
- 1000 oracle episodes on the Tunnels Maze: ``simulate_state_policy`` (all episodes at once)
  against a per-step Python loop that draws state and observation with ``torch.multinomial``
  as ``ignota.models.sample_episode`` does (whose agents cannot see the state).

    .venv/bin/python benchmarks/bench_value_iteration.py
"""

from __future__ import annotations

import time

import torch

from ignota.models.worlds import make_world
from ignota.policies.value_iteration import simulate_state_policy, value_iteration


def thesis_value_iteration(T, R, terminal, gamma, epsilon):
    n_a, n_s = len(T), len(T[0])
    v = [0.0] * n_s
    while True:
        new = [0.0] * n_s
        for s in range(n_s):
            if terminal[s]:
                continue
            best = None
            for a in range(n_a):
                row = T[a][s]
                q = R[a][s] + gamma * sum(row[t] * v[t] for t in range(n_s))
                best = q if best is None or q > best else best
            new[s] = best
        change = max(abs(x - y) for x, y in zip(new, v))
        v = new
        if change < epsilon:
            return v


def best_of(fn, repeats=3):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return min(times), out


def main():
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    print("value iteration to epsilon 1e-10 (seconds, best of 3)")
    for name in ("mouse-maze", "tunnels"):
        world = make_world(name)
        T, R = world.transition.tolist(), world.expected_reward.tolist()
        term = world.terminal.tolist()
        base, v_base = best_of(lambda: thesis_value_iteration(T, R, term, world.discount, 1e-10), 1)
        ours, result = best_of(lambda: value_iteration(world, epsilon=1e-10))
        err = max(abs(a - b) for a, b in zip(v_base, result.values.tolist()))
        print(f"  {name:12s} S={world.num_states:3d}: plain loops {base:.4f}  torch {ours:.5f}  "
              f"speed-up x{base / ours:.0f}  (max |dV| = {err:.1e}, {result.iterations} iterations)")

    print("1000 oracle episodes on tunnels (seconds)")
    world = make_world("tunnels")
    result = value_iteration(world)
    policy = result.policy.tolist()
    holder = {}

    def loop():
        g = torch.Generator().manual_seed(0)
        returns = []
        for _ in range(1000):
            state = int(torch.multinomial(world.initial_belief, 1, generator=g))
            total = 0.0
            while not bool(world.terminal[state]):
                a = policy[state]
                nxt = int(torch.multinomial(world.transition[a, state], 1, generator=g))
                int(torch.multinomial(world.observation[a, nxt], 1, generator=g))
                total += float(world.full_reward[a, state, nxt, 0])
                state = nxt
            returns.append(total)
        holder["loop"] = sum(returns) / len(returns)

    base, _ = best_of(loop, 1)
    ours, runs = best_of(lambda: simulate_state_policy(world, result, 1000, torch.Generator().manual_seed(0)))
    print(f"  per-step loop {base:.3f}  vectorised {ours:.4f}  speed-up x{base / ours:.0f}  "
          f"(means {holder['loop']:.3f} and {runs.mean_return():.3f}; exact "
          f"{float(world.initial_belief @ result.values):.3f})")


if __name__ == "__main__":
    main()
