"""Batched rollouts of finite state controllers in tabular POMDPs (thesis 5.3.1, eq. 5.1).

Many (controller, episode) pairs are simulated at once by a compiled kernel (numba). Each
episode is exact: ``s_1 ~ b0``; then ``a_t ~ mu_a(m_t)``, ``(s_{t+1}, o_{t+1})`` drawn jointly
from ``T[a_t, s_t, s'] O[a_t, s', o]``, reward ``R(a_t, s_t, s_{t+1}, o_{t+1})``,
``m_{t+1} ~ mu_c(m_t, o_{t+1})``; the episode ends on entering a terminal state or after
``max_steps`` actions (1000 in the thesis, 5.5). The return is ``sum_t gamma^t r_t``.

How it is fast (see ``benchmarks/README.md`` for the measurements): the world is flattened once
into a table of outcomes per ``(a, s)`` (only the ``(s', o)`` pairs of positive probability, with
cumulative probabilities, next state, observation and reward), so one step costs one uniform
for the action, one for the outcome and one for the memory move, each an inverse-CDF lookup in
a handful of entries. Each pair (or each controller, when gradients are accumulated) has its own
splitmix64 stream seeded from the caller's ``torch.Generator``, so the numbers do not depend on
the number of threads.

:func:`rollout` also runs on any gymnasium environment with ``Discrete`` observation and
action spaces, single or vector (:func:`rollout_env`, the general path: the controller is
sampled in numpy and the environment is stepped as it is). When the environment exposes its
tabular model (ignota's :class:`~ignota.models.gym_env.POMDPEnv`, worlds and ``.POMDP`` files, also
inside wrappers and sync vector environments) the compiled engine above is used instead (the
fast path); ``engine="general"`` forces the general path, and the tests hold the two to the
same distribution of returns.

:func:`rollout_python` (a plain loop over the same tables) and :func:`rollout_torch`
(vectorised torch over a batch of episodes, any device) are independent implementations used
as references in the tests and as baselines in ``benchmarks/bench_rollout.py``.
"""

from __future__ import annotations

import math
import os
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

if TYPE_CHECKING:
    import gymnasium

from ignota.models import TabularPOMDP

from .fsc import FSC, FSCPopulation

__all__ = [
    "WorldTables",
    "world_tables",
    "RolloutResult",
    "rollout",
    "rollout_python",
    "rollout_torch",
    "rollout_env",
    "tabular_model",
    "seed_streams",
    "policy_arrays",
]

# numba's OpenMP layer leaves its threads spinning after a parallel region, which starves torch's
# own OpenMP threads (measured: a torch batch ran 20x slower right after a kernel call); the
# workqueue layer does not spin. An explicit NUMBA_THREADING_LAYER setting is respected.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0


# --------------------------------------------------------------------------- world tables
@dataclass(frozen=True)
class WorldTables:
    """A POMDP flattened for sampling (CPU numpy arrays).

    For row ``(a, s)`` (index ``a * S + s``) the outcomes ``k`` in ``start[row]:start[row + 1]``
    have next state ``next_state[k]``, observation ``obs[k]``, cumulative probability ``cum[k]``
    (the row's last entry is exactly 1) and reward ``reward[k] = R(a, s, s', o)``. Rows of more
    than 8 outcomes also carry Walker alias tables (``alias_prob``, ``alias_index``), so that a
    draw costs O(1) in dense models.
    """

    start: np.ndarray        # int64 (A * S + 1,)
    next_state: np.ndarray   # int32 (K,)
    obs: np.ndarray          # int32 (K,)
    cum: np.ndarray          # float64 (K,)
    reward: np.ndarray       # float64 (K,)
    alias_prob: np.ndarray   # float64 (K,), Walker alias tables of rows longer than 8
    alias_index: np.ndarray  # int32 (K,), offsets within the row
    terminal: np.ndarray     # uint8 (S,)
    b0_cum: np.ndarray       # float64 (S,)
    discount: float
    num_states: int
    num_actions: int
    num_observations: int


def _cumulative(p: np.ndarray) -> np.ndarray:
    c = np.cumsum(p, axis=-1)
    total = c[..., -1:]
    c = c / np.where(total > 0, total, 1.0)
    c[..., -1] = 1.0
    return c


def _alias_table(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vose's alias method: column j is kept with probability prob[j], else alias[j]."""
    n = len(p)
    scaled = p * (n / p.sum())
    prob = np.ones(n)
    alias = np.arange(n, dtype=np.int32)
    small = [j for j in range(n) if scaled[j] < 1.0]
    large = [j for j in range(n) if scaled[j] >= 1.0]
    while small and large:
        s, g = small.pop(), large.pop()
        prob[s], alias[s] = scaled[s], g
        scaled[g] -= 1.0 - scaled[s]
        (small if scaled[g] < 1.0 else large).append(g)
    return prob, alias


def world_tables(pomdp: TabularPOMDP) -> WorldTables:
    """Flatten ``pomdp`` into :class:`WorldTables` (exact: every outcome of positive probability)."""
    cpu = pomdp.to("cpu", torch.float64)
    T = cpu.transition.numpy()
    O = cpu.observation.numpy()
    R = cpu.full_reward
    n_a, n_s, n_o = cpu.num_actions, cpu.num_states, cpu.num_observations
    joint = T[:, :, :, None] * O[:, None, :, :]           # (A, S, S', O)
    a_idx, s_idx, t_idx, o_idx = np.nonzero(joint > 0)    # lexicographic order
    probs = joint[a_idx, s_idx, t_idx, o_idx]
    rows = a_idx * n_s + s_idx
    counts = np.bincount(rows, minlength=n_a * n_s)
    if (counts == 0).any():
        bad = int(np.nonzero(counts == 0)[0][0])
        raise ValueError(f"T[a={bad // n_s}, s={bad % n_s}] has no outcome of positive probability")
    start = np.zeros(n_a * n_s + 1, dtype=np.int64)
    start[1:] = np.cumsum(counts)
    cum = np.cumsum(probs)
    row_base = np.concatenate([[0.0], cum])[start[:-1]]
    row_total = cum[start[1:] - 1] - row_base
    cum = (cum - np.repeat(row_base, counts)) / np.repeat(row_total, counts)
    cum[start[1:] - 1] = 1.0
    alias_prob = np.ones(len(probs))
    alias_index = np.zeros(len(probs), dtype=np.int32)
    for row in np.nonzero(counts > 8)[0]:
        lo, hi = start[row], start[row + 1]
        alias_prob[lo:hi], alias_index[lo:hi] = _alias_table(probs[lo:hi])
    reward = R[torch.as_tensor(a_idx), torch.as_tensor(s_idx), torch.as_tensor(t_idx), torch.as_tensor(o_idx)].numpy()
    return WorldTables(
        start=start,
        next_state=t_idx.astype(np.int32),
        obs=o_idx.astype(np.int32),
        cum=np.ascontiguousarray(cum, dtype=np.float64),
        reward=np.ascontiguousarray(reward, dtype=np.float64),
        alias_prob=alias_prob,
        alias_index=alias_index,
        terminal=cpu.terminal.numpy().astype(np.uint8),
        b0_cum=_cumulative(cpu.initial_belief.numpy().astype(np.float64)),
        discount=float(cpu.discount),
        num_states=n_s,
        num_actions=n_a,
        num_observations=n_o,
    )


def _as_tables(world) -> WorldTables:
    if isinstance(world, WorldTables):
        return world
    if isinstance(world, TabularPOMDP):
        return world_tables(world)
    pomdp = tabular_model(world)
    if pomdp is not None:
        return _cached_tables(pomdp)
    raise TypeError(f"expected a TabularPOMDP, WorldTables or an environment exposing its tabular model, "
                    f"got {type(world).__name__}")


_TABLES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _cached_tables(pomdp: TabularPOMDP) -> WorldTables:
    tables = _TABLES.get(pomdp)
    if tables is None:
        tables = _TABLES[pomdp] = world_tables(pomdp)
    return tables


def tabular_model(env: TabularPOMDP | gymnasium.Env | gymnasium.vector.VectorEnv) -> TabularPOMDP | None:
    """The tabular model behind a gymnasium environment, or None.

    Found on the unwrapped environment's ``pomdp`` attribute (ignota's ``POMDPEnv``); for a
    sync vector environment, when every sub-environment exposes the same model (equal tensors)."""
    if isinstance(env, TabularPOMDP):
        return env
    unwrapped = getattr(env, "unwrapped", env)
    pomdp = getattr(unwrapped, "pomdp", None)
    if isinstance(pomdp, TabularPOMDP):
        return pomdp
    subs = getattr(unwrapped, "envs", None)
    if getattr(env, "num_envs", None) is not None and subs:
        models = [tabular_model(e) for e in subs]
        first = models[0]
        if first is not None and all(m is first or (m is not None and _same_model(m, first)) for m in models[1:]):
            return first
    return None


def _same_model(a: TabularPOMDP, b: TabularPOMDP) -> bool:
    return (a.discount == b.discount and all(torch.equal(x, y) for x, y in (
        (a.transition, b.transition), (a.observation, b.observation), (a.full_reward, b.full_reward),
        (a.initial_belief, b.initial_belief), (a.terminal, b.terminal))))


def _env_step_limit(env) -> int | None:
    """The environment's own step limit (POMDPEnv.max_steps or a TimeLimit), if known."""
    limits = []
    for e in (getattr(getattr(env, "unwrapped", env), "envs", None) or [env]):
        cap = getattr(getattr(e, "unwrapped", e), "max_steps", None)
        if isinstance(cap, int):
            limits.append(cap)
        spec = getattr(e, "spec", None)
        if spec is not None and spec.max_episode_steps is not None:
            limits.append(int(spec.max_episode_steps))
    return min(limits) if limits else None


def _is_env(world) -> bool:
    return hasattr(world, "step") and hasattr(world, "reset") and hasattr(world, "action_space")


def _as_world(world, engine: str = "auto"):
    """WorldTables (fast path) or the environment itself (general path)."""
    if engine not in ("auto", "fast", "general"):
        raise ValueError(f"engine must be 'auto', 'fast' or 'general', got {engine!r}")
    if isinstance(world, (WorldTables, TabularPOMDP)):
        if engine == "general":
            raise ValueError("engine='general' needs a gymnasium environment (make_env(pomdp) gives one)")
        return _as_tables(world)
    if not _is_env(world):
        raise TypeError(f"expected a TabularPOMDP, WorldTables or a gymnasium environment, got {type(world).__name__}")
    if engine != "general" and tabular_model(world) is not None:
        return _as_tables(world)
    if engine == "fast":
        raise ValueError(f"engine='fast' needs a tabular model; {type(world).__name__} exposes none")
    _check_discrete(world)
    return world


def _check_discrete(env) -> tuple[int, int]:
    from gymnasium import spaces

    obs_space = getattr(env, "single_observation_space", env.observation_space)
    act_space = getattr(env, "single_action_space", env.action_space)
    for name, space in (("observation", obs_space), ("action", act_space)):
        if not isinstance(space, spaces.Discrete):
            raise ValueError(f"finite state controllers need Discrete observation and action spaces; "
                             f"the {name} space is {space}")
        if int(space.start) != 0:
            raise ValueError(f"the {name} space must start at 0, got Discrete({space.n}, start={space.start})")
    return int(act_space.n), int(obs_space.n)


def world_sizes(world: TabularPOMDP | WorldTables | gymnasium.Env | gymnasium.vector.VectorEnv) -> tuple[int, int]:
    """``(A, O)`` of a TabularPOMDP, WorldTables or gymnasium environment."""
    if isinstance(world, WorldTables):
        return world.num_actions, world.num_observations
    if isinstance(world, TabularPOMDP):
        return world.num_actions, world.num_observations
    return _check_discrete(world)


# --------------------------------------------------------------------------- random streams
def _mix64(z: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = (z ^ (z >> _S30)) * _MIX1
        z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


def seed_streams(generator: torch.Generator, count: int) -> np.ndarray:
    """``count`` splitmix64 stream states (uint64) drawn from ``generator``: one 63-bit seed from
    the generator, hashed with the stream index (streams start at unrelated points)."""
    base = np.uint64(int(torch.randint(0, 2**63 - 1, (), generator=generator)))
    with np.errstate(over="ignore"):
        idx = np.arange(1, count + 1, dtype=np.uint64) * _GOLDEN
        return _mix64(_mix64(idx ^ base) + _GOLDEN)


@njit(cache=True, inline="always")
def _next_u64(rng, i):
    z = rng[i] + _GOLDEN
    rng[i] = z
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@njit(cache=True, inline="always")
def _uniform(rng, i):
    return np.float64(_next_u64(rng, i) >> _S11) * _INV53


@njit(cache=True, inline="always")
def _pick(cum, lo, hi, u):
    """First k in [lo, hi) with cum[k] > u (cum[hi - 1] == 1)."""
    if hi - lo <= 8:
        k = lo
        while k < hi - 1 and cum[k] <= u:
            k += 1
        return k
    left, right = lo, hi - 1
    while left < right:
        mid = (left + right) >> 1
        if cum[mid] <= u:
            left = mid + 1
        else:
            right = mid
    return left


@njit(cache=True, inline="always")
def _outcome(cum, alias_p, alias_k, lo, hi, u):
    """An outcome of row [lo, hi): inverse CDF for short rows, Walker's alias method for long ones
    (the integer part of u * n picks a column, its fraction decides column or alias)."""
    n = hi - lo
    if n <= 8:
        k = lo
        for j in range(lo, hi - 1):
            k += cum[j] <= u
        return k
    x = u * n
    j = int(x)
    if j >= n:
        j = n - 1
    if x - j < alias_p[lo + j]:
        return lo + j
    return lo + alias_k[lo + j]


@njit(cache=True, inline="always")
def _advance(z):
    """One splitmix64 step on a stream state held in a local: (new state, uniform in [0, 1)),
    the same numbers as :func:`_uniform` on ``rng[i] = z``."""
    z = z + _GOLDEN
    x = (z ^ (z >> _S30)) * _MIX1
    x = (x ^ (x >> _S27)) * _MIX2
    x = x ^ (x >> _S31)
    return z, np.float64(x >> _S11) * _INV53


@njit(cache=True)
def _start_state(b0_cum, n_s, u):
    """:func:`_pick` on the whole of ``b0_cum`` (a plain call: no reference counting per episode)."""
    return _pick(b0_cum, 0, n_s, u)


@njit(cache=True, inline="always")
def _pick_row(row, n, u):
    k = 0
    for j in range(n - 1):
        k += row[j] <= u
    return k


# --------------------------------------------------------------------------- policy tables
@njit(cache=True)
def _policy_tables(aw, tw, size, tau, prob_a, cum_a, prob_c, cum_c):
    """Softmax (masked to ``size`` states) and cumulative tables of one controller, in place.

    aw (N_max, A), tw (N_max, O, N_max) -> prob_a, cum_a (N_max, A), prob_c, cum_c (N_max, O, N_max)."""
    n_a = aw.shape[1]
    n_o = tw.shape[1]
    for m in range(size):
        top = aw[m, 0]
        for a in range(1, n_a):
            if aw[m, a] > top:
                top = aw[m, a]
        total = 0.0
        for a in range(n_a):
            e = math.exp((aw[m, a] - top) / tau)
            prob_a[m, a] = e
            total += e
        acc = 0.0
        for a in range(n_a):
            prob_a[m, a] /= total
            acc += prob_a[m, a]
            cum_a[m, a] = acc
        cum_a[m, n_a - 1] = 1.0
        for o in range(n_o):
            top = tw[m, o, 0]
            for n in range(1, size):
                if tw[m, o, n] > top:
                    top = tw[m, o, n]
            total = 0.0
            for n in range(size):
                e = math.exp((tw[m, o, n] - top) / tau)
                prob_c[m, o, n] = e
                total += e
            acc = 0.0
            for n in range(size):
                prob_c[m, o, n] /= total
                acc += prob_c[m, o, n]
                cum_c[m, o, n] = acc
            cum_c[m, o, size - 1] = 1.0
            for n in range(size, tw.shape[2]):
                prob_c[m, o, n] = 0.0
                cum_c[m, o, n] = 1.0


def policy_arrays(population: FSCPopulation) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The population's weights as contiguous CPU numpy arrays ``(aw, tw, sizes, m0)``."""
    aw = np.ascontiguousarray(population.action_weights.detach().to("cpu", torch.float64).numpy())
    tw = np.ascontiguousarray(population.transition_weights.detach().to("cpu", torch.float64).numpy())
    sizes = population.sizes.to("cpu").numpy().astype(np.int64)
    m0 = population.initial_states.to("cpu").numpy().astype(np.int64)
    return aw, tw, sizes, m0


# --------------------------------------------------------------------------- episodes
@njit(cache=True)
def _episode(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma,
             cum_a, cum_c, m0, max_steps, rng, ri):
    """One episode of one controller (tables cum_a (N, A), cum_c (N, O, N)); (return, steps, terminated)."""
    z, u = _advance(rng[ri])
    s = _start_state(b0_cum, n_s, u)
    if terminal[s]:
        rng[ri] = z
        return 0.0, 0, True
    n_a = cum_a.shape[1]
    n_max = cum_c.shape[2]
    m = m0
    g = 0.0
    disc = 1.0
    for t in range(max_steps):
        # the draws of _pick_row and _outcome, written out: no array views or inlined calls with
        # array arguments (their reference counting cost more than the step)
        z, u = _advance(z)
        a = 0
        for j in range(n_a - 1):
            a += cum_a[m, j] <= u
        row = a * n_s + s
        z, u = _advance(z)
        lo = start[row]
        hi = start[row + 1]
        if hi - lo <= 8:
            k = lo
            for j in range(lo, hi - 1):
                k += cum[j] <= u
        else:
            x = u * (hi - lo)
            j = int(x)
            if j >= hi - lo:
                j = hi - lo - 1
            k = lo + j if x - j < alias_p[lo + j] else lo + alias_k[lo + j]
        g += disc * rew[k]
        disc *= gamma
        s = nxt[k]
        if terminal[s]:
            rng[ri] = z
            return g, t + 1, True
        o = obs[k]
        z, u = _advance(z)
        mn = 0
        for j in range(n_max - 1):
            mn += cum_c[m, o, j] <= u
        m = mn
    rng[ri] = z
    return g, max_steps, False


@njit(cache=True)
def _episode_grad(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma,
                  prob_a, cum_a, prob_c, cum_c, size, m0, tau, max_steps, rng, ri,
                  g_a, g_c, buf_m, buf_a, buf_o, buf_r):
    """One episode plus its GAPS term added into g_a (N, A) and g_c (N, O, N).

    Every log-probability term of a choice is weighted by the discounted rewards that follow it
    (thesis eq. 4.12): the action at step t by sum_{t' >= t} gamma^t' r_t', the memory move after
    step t by sum_{t' > t} gamma^t' r_t'. d log softmax_j / d w_i = (1[i = j] - mu_i) / tau."""
    z, u = _advance(rng[ri])
    s = _start_state(b0_cum, n_s, u)
    if terminal[s]:
        rng[ri] = z
        return 0.0, 0, True
    n_a = cum_a.shape[1]
    n_max = cum_c.shape[2]
    m = m0
    steps = 0
    done = False
    disc = 1.0
    for t in range(max_steps):
        z, u = _advance(z)  # the draws written out, as in _episode
        a = 0
        for j in range(n_a - 1):
            a += cum_a[m, j] <= u
        row = a * n_s + s
        z, u = _advance(z)
        lo = start[row]
        hi = start[row + 1]
        if hi - lo <= 8:
            k = lo
            for j in range(lo, hi - 1):
                k += cum[j] <= u
        else:
            x = u * (hi - lo)
            j = int(x)
            if j >= hi - lo:
                j = hi - lo - 1
            k = lo + j if x - j < alias_p[lo + j] else lo + alias_k[lo + j]
        buf_m[t] = m
        buf_a[t] = a
        buf_r[t] = disc * rew[k]
        disc *= gamma
        steps = t + 1
        s = nxt[k]
        if terminal[s]:
            done = True
            break
        o = obs[k]
        buf_o[t] = o
        z, u = _advance(z)
        mn = 0
        for j in range(n_max - 1):
            mn += cum_c[m, o, j] <= u
        m = mn
    rng[ri] = z
    # backward pass: reward to go
    to_go = 0.0
    for t in range(steps - 1, -1, -1):
        # the memory move after step t is weighted by the rewards after step t (none after the
        # last step, so only t < steps - 1 contributes; those moves always happened)
        if t < steps - 1:
            mt = buf_m[t]
            o = buf_o[t]
            mn = buf_m[t + 1]
            w = to_go / tau
            for n in range(size):
                g_c[mt, o, n] -= w * prob_c[mt, o, n]
            g_c[mt, o, mn] += w
        to_go += buf_r[t]
        mt = buf_m[t]
        w = to_go / tau
        for a in range(n_a):
            g_a[mt, a] -= w * prob_a[mt, a]
        g_a[mt, buf_a[t]] += w
    return to_go, steps, done


@njit(cache=True, parallel=True)
def _rollout_pairs(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma,
                   cum_a, cum_c, m0, policy, max_steps, rng, returns, lengths, done):
    for i in prange(policy.shape[0]):
        p = policy[i]
        g, steps, term = _episode(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma,
                                  cum_a[p], cum_c[p], m0[p], max_steps, rng, i)
        returns[i] = g
        lengths[i] = steps
        done[i] = term


@njit(cache=True, parallel=True)
def _rollout_grad(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma,
                  prob_a, cum_a, prob_c, cum_c, sizes, m0, tau, episodes, max_steps, rng,
                  returns, lengths, done, g_a, g_c):
    n_pol = sizes.shape[0]
    for p in prange(n_pol):
        buf_m = np.empty(max_steps + 1, np.int64)
        buf_a = np.empty(max_steps + 1, np.int64)
        buf_o = np.empty(max_steps + 1, np.int64)
        buf_r = np.empty(max_steps + 1, np.float64)
        for e in range(episodes):
            i = p * episodes + e
            g, steps, term = _episode_grad(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma,
                                           prob_a[p], cum_a[p], prob_c[p], cum_c[p], sizes[p], m0[p], tau,
                                           max_steps, rng, p, g_a[p], g_c[p], buf_m, buf_a, buf_o, buf_r)
            returns[i] = g
            lengths[i] = steps
            done[i] = term


@njit(cache=True)
def _all_policy_tables(aw, tw, sizes, tau, prob_a, cum_a, prob_c, cum_c):
    for p in range(sizes.shape[0]):
        _policy_tables(aw[p], tw[p], sizes[p], tau, prob_a[p], cum_a[p], prob_c[p], cum_c[p])


# --------------------------------------------------------------------------- public API
@dataclass
class RolloutResult:
    """Outcome of :func:`rollout` for ``B`` (controller, episode) pairs.

    returns, lengths, terminated : Tensors of shape ``(B,)`` (float64, int64, bool)
    policy : LongTensor ``(B,)``, the member each episode ran
    action_gradient, transition_gradient : with ``gradient=True``, the GAPS estimates of
        ``d E[return] / d weights`` averaged over each member's episodes, shapes
        ``(P, N_max, A)`` and ``(P, N_max, O, N_max)``; else ``None``
    """

    returns: Tensor
    lengths: Tensor
    terminated: Tensor
    policy: Tensor
    action_gradient: Tensor | None = None
    transition_gradient: Tensor | None = None

    @property
    def env_steps(self) -> int:
        return int(self.lengths.sum())

    def mean_returns(self, population: int) -> Tensor:
        """Average return per member (eq. 5.1 divided by the episode count), shape ``(P,)``."""
        sums = torch.zeros(population, dtype=self.returns.dtype).index_add_(0, self.policy, self.returns)
        counts = torch.bincount(self.policy, minlength=population).to(self.returns.dtype)
        return sums / counts.clamp(min=1)



def _checked_population(policy: FSC | FSCPopulation, sizes: tuple[int, int], where: str, episodes: int,
                        max_steps: int) -> FSCPopulation:
    """``policy`` as a population whose (A, O) equal ``sizes`` (of ``where``), with the rollout's
    counts checked; each mismatch is a ``ValueError`` naming the values."""
    pop = _as_population(policy)
    if (pop.num_actions, pop.num_observations) != tuple(sizes):
        raise ValueError(f"controllers have (A, O) = ({pop.num_actions}, {pop.num_observations}), {where} "
                         f"({sizes[0]}, {sizes[1]})")
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    if max_steps < 0:
        raise ValueError(f"max_steps must be non-negative, got {max_steps}")
    return pop

def _as_population(policy) -> FSCPopulation:
    if isinstance(policy, FSCPopulation):
        return policy
    if isinstance(policy, FSC):
        return FSCPopulation.from_fscs([policy])
    raise TypeError(f"expected an FSC or FSCPopulation, got {type(policy).__name__}")


def rollout(world: TabularPOMDP | WorldTables | gymnasium.Env | gymnasium.vector.VectorEnv, policy: FSC | FSCPopulation, episodes: int, generator: torch.Generator, max_steps: int = 1000,
            gradient: bool = False, engine: str = "auto", discount: float | None = None) -> RolloutResult:
    """Simulate ``episodes`` episodes of every member of ``policy`` (an FSC or FSCPopulation).

    Parameters
    ----------
    world : TabularPOMDP, WorldTables (pass tables to reuse them across calls) or a gymnasium
        environment (single or vector) with ``Discrete`` spaces
    policy : FSC or FSCPopulation with ``P`` members
    episodes : episodes per member; pairs are ordered member-major, ``B = P * episodes``
    generator : torch.Generator (same seed, same numbers, whatever the thread count)
    max_steps : step limit per episode (thesis: 1000); an environment's own smaller limit
        (``POMDPEnv.max_steps``, a ``TimeLimit``) applies too
    gradient : also accumulate the GAPS gradient estimate (thesis eq. 4.12, 4.14-4.15)
    engine : ``"auto"`` (the compiled engine when the world has a tabular model, else the general
        path), ``"fast"`` or ``"general"`` (:func:`rollout_env`, environments only)
    discount : the general path's ``gamma`` (default: the exposed model's, else 1); the fast
        path uses the model's
    """
    tables = _as_world(world, engine)
    if not isinstance(tables, WorldTables):
        return rollout_env(tables, policy, episodes, generator, max_steps, gradient, discount)
    if _is_env(world):
        cap = _env_step_limit(world)
        max_steps = max_steps if cap is None else min(max_steps, cap)
    pop = _checked_population(policy, (tables.num_actions, tables.num_observations), "the world", episodes, max_steps)
    aw, tw, sizes, m0 = policy_arrays(pop)
    prob_a, cum_a = np.zeros_like(aw), np.ones_like(aw)
    prob_c, cum_c = np.zeros_like(tw), np.ones_like(tw)
    _all_policy_tables(aw, tw, sizes, pop.tau, prob_a, cum_a, prob_c, cum_c)
    n_pol = len(sizes)
    b = n_pol * episodes
    returns = np.zeros(b)
    lengths = np.zeros(b, dtype=np.int64)
    done = np.zeros(b, dtype=np.bool_)
    w = (tables.start, tables.next_state, tables.obs, tables.cum, tables.reward, tables.alias_prob, tables.alias_index, tables.terminal,
         tables.b0_cum, tables.num_states, tables.discount)
    policy_index = np.repeat(np.arange(n_pol, dtype=np.int64), episodes)
    g_a = g_c = None
    if gradient:
        rng = seed_streams(generator, n_pol)
        g_a, g_c = np.zeros_like(aw), np.zeros_like(tw)
        _rollout_grad(*w, prob_a, cum_a, prob_c, cum_c, sizes, m0, pop.tau, episodes, max_steps, rng,
                      returns, lengths, done, g_a, g_c)
        g_a = torch.from_numpy(g_a / episodes)
        g_c = torch.from_numpy(g_c / episodes)
    else:
        rng = seed_streams(generator, b)
        _rollout_pairs(*w, cum_a, cum_c, m0, policy_index, max_steps, rng, returns, lengths, done)
    return RolloutResult(torch.from_numpy(returns), torch.from_numpy(lengths), torch.from_numpy(done),
                         torch.from_numpy(policy_index), g_a, g_c)


# --------------------------------------------------------------------------- general path
class _SingleAsVector:
    """One gymnasium environment seen as a vector of one, without autoreset."""

    num_envs = 1

    def __init__(self, env):
        self.env = env

    def reset(self, seed=None, options=None):
        obs, _info = self.env.reset(seed=seed)
        return np.array([obs]), {}

    def step(self, actions):
        obs, r, term, trunc, _info = self.env.step(int(actions[0]))
        return np.array([obs]), np.array([r], dtype=np.float64), np.array([term]), np.array([trunc]), {}


def rollout_env(env: gymnasium.Env | gymnasium.vector.VectorEnv, policy: FSC | FSCPopulation, episodes: int, generator: torch.Generator, max_steps: int = 1000,
                gradient: bool = False, discount: float | None = None) -> RolloutResult:
    """The general path of :func:`rollout`: controllers acting in a gymnasium environment.

    ``env`` is a gymnasium ``Env`` or ``VectorEnv`` (any autoreset mode) with ``Discrete``
    observation and action spaces. Pairs (member, episode) are dealt to the sub-environments
    in member-major order. Dynamics are those of the fast path: the controller starts in
    ``m_0`` (the reset observation is not used), draws ``a ~ mu_a(m)``, and after a step that
    does not end the episode moves ``m ~ mu_c(m, o)``; the return is ``sum_t gamma^t r_t``.
    An episode ends when the environment terminates or truncates it, or after ``max_steps``
    actions (a vector sub-environment cut by ``max_steps`` is then stepped with arbitrary
    actions until it ends the episode itself, those steps not counted). Randomness: the
    controller's draws come from a numpy generator seeded from ``generator``, the environment
    is reset once with a seed from it.
    """
    from gymnasium.vector import AutoresetMode

    n_a, n_o = _check_discrete(env)
    pop = _checked_population(policy, (n_a, n_o), "the environment", episodes, max_steps)
    if discount is None:
        model = tabular_model(env)
        discount = float(model.discount) if model is not None else 1.0
    gamma = float(discount)
    with torch.no_grad():
        prob_a = pop.action_probs().detach().to("cpu", torch.float64).numpy()
        prob_c = pop.transition_probs().detach().to("cpu", torch.float64).numpy()
    cum_a, cum_c = _cumulative(prob_a), _cumulative(prob_c)
    m0 = pop.initial_states.to("cpu").numpy()
    sizes = pop.sizes.to("cpu").numpy()
    n_pol = pop.population
    b = n_pol * episodes
    vector = getattr(env, "num_envs", None) is not None and hasattr(env, "single_action_space")
    venv = env if vector else _SingleAsVector(env)
    mode = AutoresetMode.DISABLED
    if vector:
        mode = AutoresetMode(env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP))
    k = int(venv.num_envs)
    rng = np.random.default_rng(int(torch.randint(0, 2**63 - 1, (), generator=generator)))
    env_seed = int(torch.randint(0, 2**31 - 1, (), generator=generator))
    returns = np.zeros(b)
    lengths = np.zeros(b, dtype=np.int64)
    done = np.zeros(b, dtype=np.bool_)
    policy_index = np.repeat(np.arange(n_pol, dtype=np.int64), episodes)
    g_a = np.zeros(prob_a.shape) if gradient else None
    g_c = np.zeros(prob_c.shape) if gradient else None
    traces: list[list | None] = [None] * k

    pair = np.full(k, -1, dtype=np.int64)      # the pair each slot runs (-1: idle or draining)
    node = np.zeros(k, dtype=np.int64)
    disc = np.ones(k)
    steps = np.zeros(k, dtype=np.int64)
    draining = np.zeros(k, dtype=np.bool_)     # cut by max_steps, waiting for the env to end it
    skip = np.zeros(k, dtype=np.bool_)         # NEXT_STEP mode: this slot's next step is a reset
    next_pair = 0

    def finish(slot: int, terminated: bool) -> None:
        i = pair[slot]
        done[i] = terminated
        lengths[i] = steps[slot]
        if gradient:
            _gaps_trace(traces[slot], policy_index[i], prob_a, prob_c, sizes, pop.tau, g_a, g_c)
        pair[slot] = -1

    def start(slot: int) -> None:
        nonlocal next_pair
        if next_pair < b:
            pair[slot] = next_pair
            node[slot] = m0[policy_index[next_pair]]
            disc[slot], steps[slot] = 1.0, 0
            traces[slot] = [] if gradient else None
            next_pair += 1

    result = lambda ga, gc: RolloutResult(torch.from_numpy(returns), torch.from_numpy(lengths),  # noqa: E731
                                          torch.from_numpy(done), torch.from_numpy(policy_index), ga, gc)
    if max_steps == 0:
        zeros = (torch.zeros(prob_a.shape, dtype=torch.float64), torch.zeros(prob_c.shape, dtype=torch.float64))
        return result(*(zeros if gradient else (None, None)))
    venv.reset(seed=env_seed)
    reset_now: list[int] = []
    for slot in range(k):
        start(slot)
    drain_limit = 100 * max_steps + 1000
    drained = np.zeros(k, dtype=np.int64)
    while (pair >= 0).any() or next_pair < b:
        if reset_now:  # autoreset disabled (or a single env): reset the slots that ended
            if vector:
                mask = np.zeros(k, dtype=np.bool_)
                mask[reset_now] = True
                venv.reset(options={"reset_mask": mask})
            else:
                venv.reset()
            for slot in reset_now:
                start(slot)
            reset_now = []
            if not (pair >= 0).any():
                break
        active = pair >= 0
        rows = policy_index[np.where(active, pair, 0)]
        u = rng.random(k)
        actions = (cum_a[rows, node] <= u[:, None]).sum(1).clip(max=n_a - 1)
        actions[~active] = 0
        obs, rew, term, trunc, _info = venv.step(actions)
        obs = np.asarray(obs, dtype=np.int64)
        rew = np.asarray(rew, dtype=np.float64)
        ended = np.asarray(term, dtype=np.bool_) | np.asarray(trunc, dtype=np.bool_)
        u_c = rng.random(k)
        for slot in range(k):
            if skip[slot]:  # the vector env reset this slot instead of stepping it
                skip[slot] = False
                if pair[slot] < 0 and not draining[slot]:
                    start(slot)
                continue
            if draining[slot]:
                drained[slot] += 1
                if drained[slot] > drain_limit:
                    raise RuntimeError(f"sub-environment {slot} ran {drain_limit} steps past max_steps={max_steps} "
                                       "without ending its episode; give the vector env a time limit")
                if ended[slot]:
                    draining[slot] = False
                    if mode == AutoresetMode.NEXT_STEP:
                        skip[slot] = True
                    else:
                        start(slot)
                continue
            i = pair[slot]
            if i < 0:  # idle (no pairs left): keep a disabled-autoreset env steppable
                if ended[slot] and mode == AutoresetMode.DISABLED:
                    reset_now.append(slot)
                continue
            a = int(actions[slot])
            r = disc[slot] * rew[slot]
            returns[i] += r
            steps[slot] += 1
            if gradient:
                traces[slot].append((int(node[slot]), a, int(obs[slot]), r))
            disc[slot] *= gamma
            if ended[slot]:
                finish(slot, bool(term[slot]))
                if mode == AutoresetMode.NEXT_STEP:
                    skip[slot] = True
                elif mode == AutoresetMode.SAME_STEP:
                    start(slot)
                else:
                    reset_now.append(slot)
                continue
            o = int(obs[slot])
            if not 0 <= o < n_o:
                raise ValueError(f"environment returned observation {o} outside 0..{n_o - 1}")
            p = policy_index[i]
            node[slot] = min(int((cum_c[p, node[slot], o] <= u_c[slot]).sum()), sizes[p] - 1)
            if steps[slot] >= max_steps:
                finish(slot, False)
                if mode == AutoresetMode.DISABLED:
                    reset_now.append(slot)
                else:
                    draining[slot] = True
                    drained[slot] = 0
    if gradient:
        return result(torch.from_numpy(g_a / episodes), torch.from_numpy(g_c / episodes))
    return result(None, None)


def _gaps_trace(trace, p, prob_a, prob_c, sizes, tau, g_a, g_c) -> None:
    """Add one episode's GAPS term (the compiled ``_episode_grad``'s backward pass) into g_a[p], g_c[p].

    ``trace`` holds ``(m_t, a_t, o_{t+1}, gamma^t r_t)`` per step; the memory move after step t
    (to ``m_{t+1}``, the next entry's node) is weighted by the rewards after step t."""
    n = int(sizes[p])
    to_go = 0.0
    for t in range(len(trace) - 1, -1, -1):
        m, a, o, r = trace[t]
        if t < len(trace) - 1:
            mn = trace[t + 1][0]
            w = to_go / tau
            g_c[p, m, o, :n] -= w * prob_c[p, m, o, :n]
            g_c[p, m, o, mn] += w
        to_go += r
        w = to_go / tau
        g_a[p, m] -= w * prob_a[p, m]
        g_a[p, m, a] += w


# --------------------------------------------------------------------------- references
def rollout_python(world: TabularPOMDP | WorldTables, fsc: FSC, episodes: int, rng: np.random.Generator,
                   max_steps: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """A straightforward Python loop over precomputed cumulative tables (reference and baseline).

    Returns ``(returns, lengths)`` as numpy arrays of shape ``(episodes,)``."""
    tables = _as_tables(world)
    with torch.no_grad():
        mu_a, mu_c = fsc()
    cum_a = _cumulative(mu_a.double().numpy())
    cum_c = _cumulative(mu_c.double().numpy())
    start, nxt, obs, cum, rew = (tables.start.tolist(), tables.next_state.tolist(), tables.obs.tolist(),
                                 tables.cum.tolist(), tables.reward.tolist())
    term = tables.terminal.tolist()
    b0 = tables.b0_cum.tolist()
    ca = cum_a.tolist()
    cc = cum_c.tolist()
    n_s, gamma = tables.num_states, tables.discount
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=np.int64)

    def pick(row, lo, hi, u):
        k = lo
        while k < hi - 1 and row[k] <= u:
            k += 1
        return k

    block: list[float] = []

    def uniform() -> float:
        if not block:
            block.extend(rng.random(4096).tolist())
        return block.pop()

    for e in range(episodes):
        s = pick(b0, 0, n_s, uniform())
        m, g, disc, t = fsc.initial_state, 0.0, 1.0, 0
        while not term[s] and t < max_steps:
            row_a = ca[m]
            a = pick(row_a, 0, len(row_a), uniform())
            r = a * n_s + s
            k = pick(cum, start[r], start[r + 1], uniform())
            g += disc * rew[k]
            disc *= gamma
            s = nxt[k]
            t += 1
            if term[s]:
                break
            row_c = cc[m][obs[k]]
            m = pick(row_c, 0, len(row_c), uniform())
        returns[e], lengths[e] = g, t
    return returns, lengths


def rollout_torch(pomdp: TabularPOMDP, fsc: FSC, episodes: int, generator: torch.Generator,
                  max_steps: int = 1000, device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
    """Vectorised torch rollouts of one controller: a batch of ``episodes`` episodes advanced in
    lock step, finished ones dropped from the batch (reference implementation; runs on ``device``).

    Returns ``(returns, lengths)`` as tensors of shape ``(episodes,)``."""
    device = torch.device(device) if device is not None else pomdp.device
    world = pomdp.to(device)
    with torch.no_grad():
        mu_a, mu_c = (x.to(device) for x in fsc())
    cum_t = world.transition.cumsum(-1)
    cum_o = world.observation.cumsum(-1)
    cum_a = mu_a.cumsum(-1)
    cum_c = mu_c.cumsum(-1)
    R = world.full_reward
    terminal = world.terminal
    n = episodes

    def draw(cumrows, u):
        return torch.searchsorted(cumrows, u[:, None], right=True).squeeze(-1).clamp(max=cumrows.shape[-1] - 1)

    rand = lambda k: torch.rand(k, generator=generator, dtype=cum_t.dtype).to(device)  # noqa: E731
    s = draw(world.initial_belief.cumsum(-1).expand(n, -1).contiguous(), rand(n))
    m = torch.full((n,), fsc.initial_state, dtype=torch.long, device=device)
    returns = torch.zeros(n, dtype=cum_t.dtype, device=device)
    lengths = torch.zeros(n, dtype=torch.long, device=device)
    active = torch.nonzero(~terminal[s]).squeeze(-1)
    disc = 1.0
    for _ in range(max_steps):
        if active.numel() == 0:
            break
        k = active.numel()
        sa, ma = s[active], m[active]
        a = draw(cum_a[ma], rand(k))
        s2 = draw(cum_t[a, sa], rand(k))
        o = draw(cum_o[a, s2], rand(k))
        returns[active] += disc * R[a, sa, s2, o]
        lengths[active] += 1
        disc *= world.discount
        s[active] = s2
        m[active] = draw(cum_c[ma, o], rand(k))
        active = active[~terminal[s2]]
    return returns, lengths


def set_threads(count: int) -> None:
    """Threads used by the compiled kernels (``numba.set_num_threads``)."""
    numba.set_num_threads(max(1, min(int(count), numba.config.NUMBA_NUM_THREADS)))
