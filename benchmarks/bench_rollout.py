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

Two more baselines, on Load/Unload (issue 13's performance row): a numpy batch of 10,000 episodes
advanced in lock step (:func:`rollout_numpy`, this file: the reference figures' "numpy batch"), and
pomdp-py's simulator (its ``Environment`` stepping its ``TabularTransitionModel`` and
``TabularObservationModel`` built from the same tables, the controller sampled with ``random``), run
in a subprocess of the interpreter given by ``--pomdp-py`` (default ``/tmp/ppy/bin/python``; skipped
with a message when it is absent or has no ``pomdp_py``; pomdp-py is not a dependency of ignota:
``python -m venv /tmp/ppy && /tmp/ppy/bin/pip install pomdp-py``). Each row prints its mean return
beside its rate, so a baseline that simulated another task would show.

Run: ``.venv/bin/python benchmarks/bench_rollout.py [--pomdp-py PYTHON]`` (env steps per second and
ratios).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import textwrap
import time
from pathlib import Path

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


def rollout_numpy(world: TabularPOMDP, fsc: FSC, episodes: int, rng: np.random.Generator,
                  max_steps: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """Baseline: a numpy batch of ``episodes`` episodes advanced in lock step (finished ones dropped),
    each draw an inverse-CDF lookup by comparison counting. Returns ``(returns, lengths)``, shape
    ``(episodes,)``."""
    with torch.no_grad():
        mu_a, mu_c = (x.double().numpy() for x in fsc())
    cum_t = np.cumsum(world.transition.double().numpy(), -1)  # (A, S, S')
    cum_o = np.cumsum(world.observation.double().numpy(), -1)  # (A, S', O)
    cum_a, cum_c = np.cumsum(mu_a, -1), np.cumsum(mu_c, -1)  # (M, A), (M, O, M')
    reward = world.full_reward.double().numpy()  # (A, S, S', O)
    terminal = world.terminal.numpy()
    gamma = float(world.discount)

    def draw(rows: np.ndarray) -> np.ndarray:
        u = rng.random(rows.shape[0])
        return np.minimum((rows <= u[:, None]).sum(-1), rows.shape[-1] - 1)

    s = draw(np.broadcast_to(np.cumsum(world.initial_belief.double().numpy()), (episodes, world.num_states)))
    m = np.full(episodes, fsc.initial_state)
    returns, lengths = np.zeros(episodes), np.zeros(episodes, dtype=np.int64)
    active = np.flatnonzero(~terminal[s])
    disc = 1.0
    for _ in range(max_steps):
        if active.size == 0:
            break
        sa, ma = s[active], m[active]
        a = draw(cum_a[ma])
        s2 = draw(cum_t[a, sa])
        o = draw(cum_o[a, s2])
        returns[active] += disc * reward[a, sa, s2, o]
        lengths[active] += 1
        disc *= gamma
        s[active], m[active] = s2, draw(cum_c[ma, o])
        active = active[~terminal[s2]]
    return returns, lengths


POMDP_PY = textwrap.dedent("""
    import json, random, sys, time
    import pomdp_py
    from pomdp_py.utils.templates import (SimpleAction, SimpleObservation, SimpleState, TabularObservationModel,
                                          TabularRewardModel, TabularTransitionModel)
    w = json.loads(sys.stdin.read())
    random.seed(0)
    S = [SimpleState(i) for i in range(len(w["b0"]))]
    A = [SimpleAction(str(i)) for i in range(len(w["T"]))]
    O = [SimpleObservation(i) for i in range(len(w["O"][0][0]))]
    T = TabularTransitionModel({(S[s], A[a], S[t]): w["T"][a][s][t]
                                for a in range(len(A)) for s in range(len(S)) for t in range(len(S))})
    Z = TabularObservationModel({(S[t], A[a], O[o]): w["O"][a][t][o]
                                 for a in range(len(A)) for t in range(len(S)) for o in range(len(O))})
    R = TabularRewardModel({(S[s], A[a], S[t]): w["R"][a][s][t]
                            for a in range(len(A)) for s in range(len(S)) for t in range(len(S))})
    terminal = {S[i] for i, x in enumerate(w["terminal"]) if x}
    mu_a, mu_c, m0, max_steps = w["mu_a"], w["mu_c"], w["m0"], w["max_steps"]
    memory = range(len(mu_a))
    index = {z: k for k, z in enumerate(O)}
    env = pomdp_py.Environment(S[0], T, R)
    steps, total, episodes = 0, 0.0, 0
    start = time.perf_counter()
    while steps < w["min_steps"]:
        env.apply_transition(random.choices(S, weights=w["b0"])[0])
        m, t, g, disc = m0, 0, 0.0, 1.0
        while env.state not in terminal and t < max_steps:
            a = random.choices(A, weights=mu_a[m])[0]
            g += disc * env.state_transition(a, execute=True)
            o = env.provide_observation(Z, a)
            m = random.choices(memory, weights=mu_c[m][index[o]])[0]
            disc *= w["discount"]
            t += 1
        steps += t
        total += g
        episodes += 1
    print(json.dumps({"seconds": time.perf_counter() - start, "steps": steps, "mean_return": total / episodes,
                      "episodes": episodes}))
""")


def pomdp_py_rate(python: str | None, world: TabularPOMDP, fsc: FSC, max_steps: int,
                  min_steps: int = 20000) -> tuple[float, float] | str:
    """(steps/s, mean return) of pomdp-py's simulator in a subprocess of ``python``, or why not."""
    if not python or not Path(python).exists():
        return f"pomdp-py skipped: no interpreter at {python} (python -m venv /tmp/ppy && /tmp/ppy/bin/pip install pomdp-py)"
    R = world.full_reward.double()
    if not torch.equal(R, R[..., :1].expand_as(R)):
        return "pomdp-py skipped: the reward depends on the observation (its tabular reward model cannot say so)"
    with torch.no_grad():
        mu_a, mu_c = fsc()
    spec = {"T": world.transition.tolist(), "O": world.observation.tolist(), "R": R[..., 0].tolist(),
            "b0": world.initial_belief.tolist(), "terminal": world.terminal.tolist(), "discount": float(world.discount),
            "mu_a": mu_a.tolist(), "mu_c": mu_c.tolist(), "m0": int(fsc.initial_state), "max_steps": max_steps,
            "min_steps": min_steps}
    try:
        done = subprocess.run([python, "-c", POMDP_PY], input=json.dumps(spec), capture_output=True, text=True,
                              timeout=600)
    except (OSError, subprocess.TimeoutExpired) as error:
        return f"pomdp-py skipped: {error}"
    if done.returncode != 0:
        return f"pomdp-py skipped: {(done.stderr.strip().splitlines() or ['failed'])[-1]}"
    got = json.loads(done.stdout.strip().splitlines()[-1])
    return got["steps"] / got["seconds"], got["mean_return"]


def bench(world: TabularPOMDP, max_steps: int, gen: torch.Generator,
          pomdp_py: str | None = None) -> tuple[list[tuple[str, float]], dict[str, tuple[float, float]], list[str]]:
    """Rows ``(engine, steps/s)``; on Load/Unload also the lockstep rows ``{engine: (steps/s, mean
    return)}`` (numpy batch, pomdp-py, the kernel) and the messages of skipped baselines."""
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
    lockstep, skipped = {}, []
    if world.name == "load-unload":
        set_threads(1)
        out = {}
        t, n = best_of(lambda: out.update(r=rollout(tables, fsc, 10000, gen, max_steps=max_steps)) or out["r"].env_steps)
        lockstep["ignota kernel, 1 thread, 10,000 episodes"] = (n / t, float(out["r"].returns.mean()))
        t, n = best_of(lambda: out.update(r=rollout_numpy(world, fsc, 10000, rng, max_steps)) or int(out["r"][1].sum()), 2)
        lockstep["numpy lockstep batch of 10,000"] = (n / t, float(out["r"][0].mean()))
        got = pomdp_py_rate(pomdp_py, world, fsc, max_steps)
        if isinstance(got, str):
            skipped.append(got)
        else:
            lockstep["pomdp-py simulator (Environment, tabular models)"] = got
    return rows, lockstep, skipped


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pomdp-py", default="/tmp/ppy/bin/python", metavar="PYTHON",
                        help="interpreter with pomdp_py for its simulator's row (default /tmp/ppy/bin/python)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    gen = torch.Generator().manual_seed(0)
    for world, max_steps in ((dense_world(gen), 200), (make_world("load-unload"), 1000)):
        rows, lockstep, skipped = bench(world, max_steps, gen, args.pomdp_py)
        print(f"\n{world.name}: {'engine':50s} {'steps/s':>10s} {'x python':>9s} {'x torch':>8s} {'/ kernel 1':>10s}")
        kernel = rows[2][1]
        for name, rate in rows:
            print(f"  {name:60s} {rate / 1e6:8.3f} M {rate / rows[0][1]:9.2f} {rate / rows[1][1]:8.2f} "
                  f"{kernel / rate:10.1f}")
        if lockstep:
            k = lockstep["ignota kernel, 1 thread, 10,000 episodes"][0]
            base = lockstep.get("pomdp-py simulator (Environment, tabular models)", (None,))[0]
            numpy_rate = lockstep["numpy lockstep batch of 10,000"][0]
            print(f"\n{world.name}, same controller: {'engine':40s} {'steps/s':>10s} {'mean return':>12s} "
                  f"{'/ kernel 1':>10s} {'x numpy':>8s} {'x pomdp-py':>10s}")
            for name, (rate, mean) in lockstep.items():
                print(f"  {name:58s} {rate / 1e6:8.4f} M {mean:12.2f} {k / rate:10.1f} {rate / numpy_rate:8.2f} "
                      + (f"{rate / base:10.1f}" if base else f"{'-':>10s}"))
        for line in skipped:
            print(f"  {line}")


if __name__ == "__main__":
    main()
