"""POMCP: online Monte-Carlo tree search over histories with particle beliefs (Silver and
Veness 2010), for problems too large for the offline planners.

The planner only samples the world, through a **generative model** (:class:`GenerativeModel`):
``step(state, action, rng) -> (next_state, observation, reward, terminal)`` and
``initial_state(rng, observation=None)``, states being any hashable Python objects. The
tabular type implements it (:class:`TabularGenerative`, exact draws from ``T``, ``O`` and the
full reward ``R(a, s, s', o)``), and so can any simulator a user writes.

Each real step runs ``simulations`` simulations from the root history ``h``: a state ``s`` is
drawn from the root's particles ``B(h)``, the tree is descended by UCB1,
``argmax_a Q(ha) + c sqrt(log N(h) / N(ha))`` (untried actions first), with ``(s', o, r)``
sampled from the generative model at every step; the first history not yet in the tree is
added and its value estimated by a rollout of uniformly random actions; returns are backed up
as running means. Simulations stop at depth ``max_depth`` or where ``gamma^depth < epsilon``.
Every simulation that passes through a history leaves its state there as a particle, so after
the real action ``a`` and observation ``o`` the root moves to ``hao`` and keeps its particles
(tree reuse); when it has fewer than ``min_particles``, new ones are made by rejection: a
particle of the old root stepped with ``a`` and kept when it emits ``o`` (particle
reinvigoration by rejection, as in the paper's domain-free variant). The action played is the
root's ``argmax_a Q(ha)``. The compiled path for tabular models (sparse or dense) keeps the same
tree as flat arrays and reuses it the same way, but carries the belief as ``num_particles``
particles resampled by rejection at every step (enough particles matter: resampling drift with
1000 made Tiger open a door at 85%), and ends simulations at absorbing zero-reward states.

On Tiger the search reaches the optimal value only at depth 1 (whose greedy choice is Tiger's
optimal policy); deeper searches fall short, and pomdp-py's POMCP does the same: see
``docs/deviations.md`` ("POMCP") for why.

:class:`POMCP` is an :class:`~ignota.models.Agent` (``reset``/``act``/``observe``), so it runs
in :func:`~ignota.models.sample_episode` and :func:`~ignota.models.gym_env.run_episode`. Its
draws come from a ``numpy.random.Generator`` seeded from the ``torch.Generator`` given to
``reset``: the same seed gives the same episode.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from typing import Hashable, Protocol, runtime_checkable

import numpy as np
import torch

from ignota.models import TabularPOMDP

__all__ = ["GenerativeModel", "HistoryRollout", "TabularGenerative", "POMCP", "POMCPStats", "CompiledTabularSearch"]


@runtime_checkable
class GenerativeModel(Protocol):
    """What POMCP needs of a world: a discount, the number of actions, and samplers."""

    discount: float
    num_actions: int

    def initial_state(self, rng: np.random.Generator, observation: int | None = None) -> Hashable:
        """A state drawn from the initial belief (given the first observation, when the
        world emits one at reset)."""
        ...

    def step(self, state: Hashable, action: int, rng: np.random.Generator) -> tuple[Hashable, int, float, bool]:
        """``(next_state, observation, reward, terminal)`` drawn given ``state`` and ``action``."""
        ...


@runtime_checkable
class HistoryRollout(Protocol):
    """A rollout policy that acts on the history rather than the simulated state, Silver and
    Veness' ``pi_rollout(h, .)`` (their "preferred actions" are one): the history is summarised
    in a float64 vector ``memory``, started from ``initial_memory`` at ``reset``.

    - ``update(memory, action, observation)`` folds one step into ``memory`` (in place); POMCP
      calls it for every real step, and for every step of a simulation, in the tree and in the
      rollout, on a copy of the root's memory.
    - ``choose(memory, u) -> action`` is the rollout's action, ``u`` a uniform draw in [0, 1)
      for a random choice among preferred actions.
    - optionally ``prior(memory, counts, values)``, an attribute that may be ``None``: sets the
      initial per-action visit counts ``(A,)`` and mean returns ``(A,)`` of every new history
      node (in place; the paper's knowledge in the tree), the node's visits being their sum.

    On the compiled tabular path both must be numba-jitted functions (``numba.njit``); the
    Python path calls them as they are. :meth:`ignota.models.worlds.rocksample.RockSample.preferred_actions`
    is an example."""

    initial_memory: np.ndarray

    def update(self, memory: np.ndarray, action: int, observation: int) -> None:
        ...

    def choose(self, memory: np.ndarray, u: float) -> int:
        ...


class TabularGenerative:
    """A :class:`GenerativeModel` view of a :class:`TabularPOMDP`: exact draws from ``T[a, s]``,
    ``O[a, s']`` and ``R(a, s, s', o)`` (states and observations are ints).

    Rows are sampled by inverse CDF (bisection) on the cumulative probabilities of their
    non-zero entries (memory in proportion to the non-zeros: sparse where the model is), with
    uniforms drawn from ``rng`` in blocks (one numpy call per 4096 draws, not per draw)."""

    def __init__(self, pomdp: TabularPOMDP):
        cpu = pomdp.to("cpu", dtype=torch.float64)
        self.pomdp = pomdp
        self.discount = float(pomdp.discount)
        self.num_actions = pomdp.num_actions
        self.num_observations = pomdp.num_observations
        self._cpu = cpu
        self._rows: tuple | None = None  # per-row Python lists, built on the first draw
        self._b0 = _sparse_row(cpu.initial_belief.numpy())
        joint = cpu.initial_belief.numpy()[:, None] * cpu.initial_observation.numpy()  # (S, O)
        self._b0_given = [_sparse_row(joint[:, o]) if joint[:, o].sum() > 0 else None for o in range(joint.shape[1])]
        r = cpu.reward.numpy()
        self._reward_as = r[:, :, 0, 0].tolist() if r.shape[2] == 1 and r.shape[3] == 1 else None
        self._reward = r
        self._terminal = cpu.terminal.numpy().tolist()
        self._rng: np.random.Generator | None = None
        self._buffer: list[float] = []

    def _tables(self) -> tuple[list, list]:
        """``T`` and ``O`` rows as ``[a][s] -> (cumulative, indices)`` lists (built once, lazily:
        the compiled path never needs them)."""
        if self._rows is None:
            n_a, n_s = self.num_actions, self.pomdp.num_states

            def rows(ptr, idx, cum, a):
                return [(cum[ptr[a * n_s + s]:ptr[a * n_s + s + 1]].tolist(),
                         idx[ptr[a * n_s + s]:ptr[a * n_s + s + 1]].tolist()) for s in range(n_s)]

            t, o = _transition_csr(self._cpu), _observation_csr(self._cpu)
            self._rows = ([rows(*t, a) for a in range(n_a)], [rows(*o, a) for a in range(n_a)])
        return self._rows

    def _uniform(self, rng: np.random.Generator) -> float:
        if rng is not self._rng or not self._buffer:
            self._rng = rng
            self._buffer = rng.random(4096).tolist()
        return self._buffer.pop()

    def initial_state(self, rng: np.random.Generator, observation: int | None = None) -> int:
        if observation is None:
            return _draw(self._b0, self._uniform(rng))
        row = self._b0_given[observation]
        if row is None:
            raise ValueError(f"first observation {observation} has probability 0 under b0")
        return _draw(row, self._uniform(rng))

    def step(self, state: int, action: int, rng: np.random.Generator) -> tuple[int, int, float, bool]:
        buffer = self._buffer
        if rng is not self._rng or len(buffer) < 2:
            self._rng = rng
            self._buffer = buffer = rng.random(4096).tolist()
        t_rows, o_rows = self._rows if self._rows is not None else self._tables()
        cum, idx = t_rows[action][state]
        nxt = idx[min(bisect_right(cum, buffer.pop() * cum[-1]), len(idx) - 1)]
        cum, idx = o_rows[action][nxt]
        obs = idx[min(bisect_right(cum, buffer.pop() * cum[-1]), len(idx) - 1)]
        if self._reward_as is not None:
            reward = self._reward_as[action][state]
        else:
            r = self._reward
            reward = float(r[action if r.shape[0] > 1 else 0, state if r.shape[1] > 1 else 0,
                             nxt if r.shape[2] > 1 else 0, obs if r.shape[3] > 1 else 0])
        return nxt, obs, reward, self._terminal[nxt]


def _sparse_row(row: np.ndarray) -> tuple[list[float], list[int]]:
    """A distribution as ``(cumulative probabilities, indices)`` over its non-zero entries."""
    idx = np.flatnonzero(row > 0)
    return np.cumsum(row[idx]).tolist(), idx.tolist()


def _cumulative_rows(ptr: np.ndarray, idx: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR rows ``(ptr, idx, vals)`` as ``(ptr, idx, cumulative)`` over their positive entries."""
    keep = vals > 0
    row = np.repeat(np.arange(ptr.shape[0] - 1), np.diff(ptr))[keep]
    idx, vals = idx[keep].astype(np.int64), vals[keep]
    new_ptr = np.zeros_like(ptr, dtype=np.int64)
    new_ptr[1:] = np.cumsum(np.bincount(row, minlength=ptr.shape[0] - 1))
    total = np.cumsum(vals)
    start = np.concatenate(([0.0], total))[new_ptr[:-1]]  # running total before each row
    cum = total - np.repeat(start, np.diff(new_ptr))
    return new_ptr, idx, cum


def _transition_csr(pomdp: TabularPOMDP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``T`` as CSR rows ``a S + s`` of cumulative probabilities (dense or sparse model)."""
    ptr, idx, vals = (x.numpy() for x in pomdp.transition_rows())
    return _cumulative_rows(ptr.astype(np.int64), idx, vals.astype(np.float64))


def _observation_csr(pomdp: TabularPOMDP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``O`` as CSR rows ``a S + s'`` of cumulative probabilities (one action at a time)."""
    parts = [_csr(pomdp.observation_matrix(a).to(torch.float64).numpy()) for a in range(pomdp.num_actions)]
    ptr = [np.zeros(1, np.int64)]
    offset = 0
    for p, _, _ in parts:
        ptr.append(p[1:] + offset)
        offset += int(p[-1])
    return (np.concatenate(ptr), np.concatenate([k for _, k, _ in parts]),
            np.concatenate([c for _, _, c in parts]))


def _draw(row: tuple[list[float], list[int]], u: float) -> int:
    cum, idx = row
    return idx[min(bisect_right(cum, u * cum[-1]), len(idx) - 1)]


class _Node:
    """A history node: visit count, per-action counts and mean returns, children by
    ``(action, observation)``, and the particles left by the simulations through it."""

    __slots__ = ("visits", "counts", "values", "children", "particles")

    def __init__(self, num_actions: int):
        self.visits = 0
        self.counts = [0] * num_actions
        self.values = [0.0] * num_actions
        self.children: dict[tuple[int, int], _Node] = {}
        self.particles: list = []


@dataclass
class POMCPStats:
    """What the last :meth:`POMCP.search` did: ``simulations``, ``seconds``, the root's
    ``visits`` and ``particles``, and ``reinvigorated`` particles added at the last update."""

    simulations: int = 0
    seconds: float = 0.0
    visits: int = 0
    particles: int = 0
    reinvigorated: int = 0

    @property
    def simulations_per_second(self) -> float:
        return self.simulations / self.seconds if self.seconds > 0 else float("inf")


class POMCP:
    """POMCP as an agent (see the module docstring).

    Parameters
    ----------
    model : GenerativeModel, or a TabularPOMDP (wrapped in :class:`TabularGenerative`)
    simulations : simulations per real step
    exploration : UCB1's ``c`` (in reward units; the paper sets it to the range of returns)
    max_depth : longest simulation (tree plus rollout), in steps
    epsilon : a simulation also stops where ``gamma^depth < epsilon``
    min_particles : below this many particles at the new root, add some by rejection
    num_particles : particles drawn from the initial belief at ``reset``
    max_rejections : draws tried per reinvigoration before giving up (then the particles
        that matched are kept; with none at all the belief restarts from the prior, which is
        logged in :attr:`stats`)
    compiled : run the search in the numba kernel (:class:`CompiledTabularSearch`); default:
        whenever the model is tabular. The compiled path keeps the tree as flat arrays and
        carries the belief as ``num_particles`` particles updated by rejection.
    rollout : ``"random"`` (uniform actions, the default and the paper's domain-free choice),
        ``"mdp"`` (the underlying MDP's optimal action at the simulated state, from policy
        iteration: no domain knowledge beyond the model), an int array ``(S,)``: a rollout
        policy of the user's acting on the simulated state (domain knowledge, e.g.
        :meth:`ignota.models.worlds.rocksample.RockSample.greedy_rollout_policy`), or a bool
        array ``(S, A)``: uniformly random rollouts over the actions it allows in each state
        (the paper's "legal actions", e.g. ``RockSample.legal_actions``), these three on the
        compiled tabular path only; or a :class:`HistoryRollout`, a policy acting on the
        history (the paper's "preferred actions", e.g.
        :meth:`ignota.models.worlds.rocksample.RockSample.preferred_actions`), on either path
    reuse_tree : after the real step keep the subtree of ``h a o`` as the new root's tree (the
        paper's choice, default) rather than a fresh root
    rollout_steps : longest rollout in steps (default: up to the horizon); ``0`` values a new
        history at 0, the paper's value at the depth cut-off
    """

    def __init__(self, model: GenerativeModel | TabularPOMDP, simulations: int = 1000, exploration: float | None = None,
                 max_depth: int = 100, epsilon: float = 0.01, min_particles: int = 100, num_particles: int = 1000,
                 max_rejections: int = 20_000, compiled: bool | None = None,
                 rollout: str | np.ndarray | HistoryRollout = "random", rollout_steps: int | None = None,
                 reuse_tree: bool = True):
        if isinstance(model, TabularPOMDP):
            model = TabularGenerative(model)
        if compiled is None:
            compiled = isinstance(model, TabularGenerative)
        if compiled and not isinstance(model, TabularGenerative):
            raise ValueError("compiled=True needs a tabular model (a TabularPOMDP)")
        self._history = rollout if isinstance(rollout, HistoryRollout) else None
        if not (isinstance(rollout, str) and rollout == "random") and self._history is None and not compiled:
            raise ValueError("rollout='mdp' or a rollout policy array is available on the compiled tabular path only")
        self._memory = None if self._history is None else np.array(self._history.initial_memory, np.float64)
        self._fast = CompiledTabularSearch(model.pomdp, rollout) if compiled else None
        self._particles = np.zeros(0, np.int64)
        self._rng_state = np.array([0x9E3779B97F4A7C15], np.uint64)
        if not isinstance(model, GenerativeModel):
            raise TypeError(f"POMCP needs a generative model (discount, num_actions, initial_state, step), "
                            f"got {type(model).__name__}")
        if int(simulations) < 1:
            raise ValueError(f"simulations must be at least 1, got {simulations}")
        if not 0 < model.discount <= 1:
            raise ValueError(f"POMCP needs a discount in (0, 1], got {model.discount}")
        if int(max_depth) < 1:
            raise ValueError(f"max_depth must be at least 1, got {max_depth}")
        self.model = model
        self.simulations = int(simulations)
        if exploration is None:
            pomdp = getattr(model, "pomdp", None)
            if pomdp is not None:  # the range of one-step rewards over an effective horizon
                r = pomdp.reward
                span = float(r.max() - r.min())
                exploration = span if span > 0 else 1.0
            else:
                exploration = 1.0
        self.exploration = float(exploration)
        self.max_depth = int(max_depth)
        self.epsilon = float(epsilon)
        self.min_particles = int(min_particles)
        self.num_particles = int(num_particles)
        self.max_rejections = int(max_rejections)
        self.rollout_steps = None if rollout_steps is None else int(rollout_steps)
        self.reuse_tree = bool(reuse_tree)
        self.rng = np.random.default_rng(0)
        self.root = _Node(model.num_actions)
        self.stats = POMCPStats()
        gamma = model.discount
        self._horizon = self.max_depth if gamma >= 1 else min(
            self.max_depth, max(1, math.ceil(math.log(self.epsilon) / math.log(gamma))))

    # ---------------------------------------------------------------- agent protocol
    def reset(self, observation: int | None, generator: torch.Generator | None = None) -> None:
        """Start an episode: a fresh tree, particles from the initial belief given the first
        observation, draws seeded from ``generator``."""
        if generator is not None:
            self.rng = np.random.default_rng(int(torch.randint(2**62, (), generator=generator)))
        self._rng_state[0] = np.uint64(int(self.rng.integers(1, 2**63)))
        if self._history is not None:
            self._memory = np.array(self._history.initial_memory, np.float64)
        self.root = self._new_node(self._memory)
        self.root.particles = [self.model.initial_state(self.rng, observation) for _ in range(self.num_particles)]
        if self._fast is not None:
            self._particles = np.array(self.root.particles, np.int64)
            self._fast.reset_tree()

    def act(self, generator: torch.Generator | None = None) -> int:
        """Search from the current root and return the best action."""
        self.search()
        return self.best_action()

    def observe(self, action: int, observation: int, reward: float) -> None:
        """Move the root to ``h a o`` (keeping its subtree and particles), reinvigorated by
        rejection when it holds fewer than ``min_particles``."""
        if self._history is not None:
            self._history.update(self._memory, int(action), int(observation))
        if self._fast is not None:
            new = self._fast.reinvigorate(self._particles, action, observation, self.num_particles,
                                          self.max_rejections, self._rng_state)
            if new.shape[0] == 0:  # nothing matched: start again from the prior
                new = np.array([self.model.initial_state(self.rng) for _ in range(self.num_particles)], np.int64)
            self.stats.reinvigorated = int(new.shape[0])
            self._particles = new
            if self.reuse_tree:
                self._fast.advance(action, observation)
            else:
                self._fast.reset_tree()
            self.root = _Node(self.model.num_actions)
            self.root.particles = new.tolist()
            return
        old = self.root
        child = old.children.get((action, observation)) if self.reuse_tree else None
        new = child if child is not None else self._new_node(self._memory)
        added = 0
        need = self.min_particles - len(new.particles)
        tries = 0
        if need > 0 and old.particles:
            pool = old.particles
            while added < need and tries < self.max_rejections:
                tries += 1
                s = pool[int(self.rng.integers(len(pool)))]
                s2, o, _, terminal = self.model.step(s, action, self.rng)
                if o == observation and not terminal:
                    new.particles.append(s2)
                    added += 1
        if not new.particles:  # nothing matched: start again from the prior (logged in stats)
            new.particles = [self.model.initial_state(self.rng) for _ in range(self.num_particles)]
        self.stats.reinvigorated = added
        self.root = new

    # ---------------------------------------------------------------- search
    def _new_node(self, memory: np.ndarray | None) -> _Node:
        """A history node, its statistics set by the history rollout's ``prior`` if it has one."""
        node = _Node(self.model.num_actions)
        prior = None if memory is None else getattr(self._history, "prior", None)
        if prior is not None:
            counts, values = np.zeros(self.model.num_actions, np.int64), np.zeros(self.model.num_actions)
            prior(memory, counts, values)
            node.counts, node.values, node.visits = counts.tolist(), values.tolist(), int(counts.sum())
        return node

    def best_action(self) -> int:
        root = self.root
        tried = [a for a in range(self.model.num_actions) if root.counts[a] > 0]
        if not tried:
            return int(self.rng.integers(self.model.num_actions))
        return max(tried, key=lambda a: root.values[a])

    def search(self, simulations: int | None = None) -> POMCPStats:
        """Run ``simulations`` (default :attr:`simulations`) simulations from the root."""
        import time

        n = self.simulations if simulations is None else int(simulations)
        root = self.root
        if self._fast is not None:
            if self._particles.shape[0] == 0:
                self._particles = np.array([self.model.initial_state(self.rng) for _ in range(self.num_particles)],
                                           np.int64)
            start = time.perf_counter()
            self._fast.search(self._particles, n, self._horizon, self.exploration, self._rng_state,
                              -1 if self.rollout_steps is None else self.rollout_steps, self._memory)
            seconds = time.perf_counter() - start
            root.visits, root.counts, root.values = self._fast.root()
            self.stats = POMCPStats(n, seconds, root.visits, int(self._particles.shape[0]), self.stats.reinvigorated)
            return self.stats
        if not root.particles:
            root.particles = [self.model.initial_state(self.rng) for _ in range(self.num_particles)]
        particles = list(root.particles)  # draws come from the belief as the step began
        start = time.perf_counter()
        rng = self.rng
        memory = None
        for _ in range(n):
            state = particles[int(rng.integers(len(particles)))]
            if self._history is not None:  # each simulation folds its steps into a copy
                memory = self._memory.copy()
            self._simulate(state, root, 0, memory)
        seconds = time.perf_counter() - start
        self.stats = POMCPStats(n, seconds, root.visits, len(root.particles), self.stats.reinvigorated)
        return self.stats

    def _simulate(self, state, node: _Node, depth: int, memory: np.ndarray | None = None) -> float:
        if depth >= self._horizon:
            return 0.0
        model, gamma = self.model, self.model.discount
        num_actions = model.num_actions
        counts, values = node.counts, node.values
        # UCB1, untried actions first (in a random order, so ties do not favour action 0)
        untried = [a for a in range(num_actions) if counts[a] == 0]
        if untried:
            action = untried[int(self.rng.integers(len(untried)))] if len(untried) > 1 else untried[0]
        else:
            log_n = math.log(node.visits)
            c = self.exploration
            action = max(range(num_actions), key=lambda a: values[a] + c * math.sqrt(log_n / counts[a]))
        nxt, obs, reward, terminal = model.step(state, action, self.rng)
        if memory is not None:
            self._history.update(memory, action, obs)
        if terminal:
            ret = reward
        else:
            key = (action, obs)
            child = node.children.get(key)
            if child is None:
                child = node.children[key] = self._new_node(memory)
                child.particles.append(nxt)
                ret = reward + gamma * self._rollout(nxt, depth + 1, memory)
            else:
                child.particles.append(nxt)
                ret = reward + gamma * self._simulate(nxt, child, depth + 1, memory)
        node.visits += 1
        counts[action] += 1
        values[action] += (ret - values[action]) / counts[action]
        return ret

    def _rollout(self, state, depth: int, memory: np.ndarray | None = None) -> float:
        """Discounted return of uniformly random actions (or the history rollout's, which
        ``memory`` feeds) from ``state`` up to the horizon."""
        model, gamma = self.model, self.model.discount
        total, weight = 0.0, 1.0
        rng = self.rng
        stop = self._horizon if self.rollout_steps is None else min(self._horizon, depth + self.rollout_steps)
        if memory is not None:
            history = self._history
            for _ in range(max(0, stop - depth)):
                action = int(history.choose(memory, float(rng.random())))
                state, obs, reward, terminal = model.step(state, action, rng)
                history.update(memory, action, obs)
                total += weight * reward
                if terminal:
                    break
                weight *= gamma
            return total
        actions = rng.integers(model.num_actions, size=max(0, stop - depth)).tolist()
        for action in actions:
            state, _, reward, terminal = model.step(state, action, rng)
            total += weight * reward
            if terminal:
                break
            weight *= gamma
        return total


# --------------------------------------------------------------------------- compiled fast path
# For a TabularPOMDP the whole search runs in one numba kernel: the tree as flat arrays (node
# visits, per-action counts and means, children[node, a, o]), the model as CSR rows of
# cumulative probabilities, and an explicit xorshift64* generator whose state is passed in (no
# global random state). It is the same algorithm as the Python path above; after a real step
# the subtree under the new root is copied to the front of the arrays (tree reuse), and the
# belief is carried by ``num_particles`` particles updated by rejection rather than by the
# particles the simulations left in the tree; tests hold the two paths to the same root values.
import numba  # noqa: E402
from numba import njit  # noqa: E402
from numba.core.registry import CPUDispatcher  # noqa: E402


@njit(cache=True)
def _uniform01(state):
    x = state[0]
    x ^= x >> np.uint64(12)
    x ^= x << np.uint64(25)
    x ^= x >> np.uint64(27)
    state[0] = x
    return float((x * np.uint64(0x2545F4914F6CDD1D)) >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _draw_row(ptr, idx, cum, row, u):
    lo, hi = ptr[row], ptr[row + 1]
    target = u * cum[hi - 1]
    k = lo + np.searchsorted(cum[lo:hi], target, side="right")
    if k >= hi:
        k = hi - 1
    return idx[k]


@njit(cache=True)
def _step(s, a, num_states, t_ptr, t_idx, t_cum, o_ptr, o_idx, o_cum, reward, rng):
    s2 = _draw_row(t_ptr, t_idx, t_cum, a * num_states + s, _uniform01(rng))
    o = _draw_row(o_ptr, o_idx, o_cum, a * num_states + s2, _uniform01(rng))
    ra = a if reward.shape[0] > 1 else 0
    rs = s if reward.shape[1] > 1 else 0
    rt = s2 if reward.shape[2] > 1 else 0
    ro = o if reward.shape[3] > 1 else 0
    return s2, o, reward[ra, rs, rt, ro]


@njit(cache=True)
def _ucb_action(node, visits, counts, values, num_actions, c, rng):
    """UCB1 at ``node``, an untried action first (a random one among them)."""
    untried = 0
    for a in range(num_actions):
        if counts[node, a] == 0:
            untried += 1
    if untried > 0:
        pick = min(int(_uniform01(rng) * untried), untried - 1)
        for a in range(num_actions):
            if counts[node, a] == 0:
                if pick == 0:
                    return a
                pick -= 1
    log_n = np.log(visits[node])
    best = -np.inf
    action = 0
    for a in range(num_actions):
        score = values[node, a] + c * np.sqrt(log_n / counts[node, a])
        if score > best:
            best = score
            action = a
    return action


@njit(cache=True)
def _clear_node(node, visits, counts, values, children):
    visits[node] = 0
    counts[node, :] = 0
    values[node, :] = 0.0
    children[node, :, :] = -1


@njit(cache=True)
def _backup(depth, leaf, path_node, path_action, path_reward, gamma, visits, counts, values):
    """Discounted returns from the leaf value back to the root, as running means."""
    ret = leaf
    for k in range(depth - 1, -1, -1):
        ret = path_reward[k] + gamma * ret
        nd, a = path_node[k], path_action[k]
        visits[nd] += 1
        counts[nd, a] += 1
        values[nd, a] += (ret - values[nd, a]) / counts[nd, a]


@njit(cache=True)
def _search_kernel(n_sims, particles, num_states, num_actions, t_ptr, t_idx, t_cum, o_ptr, o_idx, o_cum,
                   reward, terminal, gamma, horizon, c, rng, visits, counts, values, children, rollout_policy,
                   rollout_allowed, rollout_steps, n_nodes):
    if n_nodes == 0:  # a fresh tree (otherwise node 0 is the root kept from the last step)
        visits[0] = 0
        counts[0, :] = 0
        values[0, :] = 0.0
        children[0, :, :] = -1
        n_nodes = 1
    path_node = np.empty(horizon, np.int64)
    path_action = np.empty(horizon, np.int64)
    path_reward = np.empty(horizon, np.float64)
    n_particles = particles.shape[0]
    for _ in range(n_sims):
        s = particles[min(int(_uniform01(rng) * n_particles), n_particles - 1)]
        node = 0
        depth = 0
        leaf = 0.0
        while depth < horizon:
            action = _ucb_action(node, visits, counts, values, num_actions, c, rng)
            s2, o, r = _step(s, action, num_states, t_ptr, t_idx, t_cum, o_ptr, o_idx, o_cum, reward, rng)
            path_node[depth] = node
            path_action[depth] = action
            path_reward[depth] = r
            depth += 1
            if terminal[s2]:
                break
            child = children[node, action, o]
            if child < 0:
                child = n_nodes
                n_nodes += 1
                _clear_node(child, visits, counts, values, children)
                children[node, action, o] = child
                # rollout of random actions from s2 up to the horizon
                weight = 1.0
                state = s2
                stop = horizon if rollout_steps < 0 else min(horizon, depth + rollout_steps)
                for _k in range(depth, stop):
                    if rollout_policy.shape[0] > 0:
                        a = rollout_policy[state]
                    elif rollout_allowed.shape[0] > 0:  # uniform over the actions allowed here
                        n_ok = 0
                        for b in range(num_actions):
                            if rollout_allowed[state, b]:
                                n_ok += 1
                        pick = min(int(_uniform01(rng) * n_ok), n_ok - 1)
                        a = 0
                        for b in range(num_actions):
                            if rollout_allowed[state, b]:
                                if pick == 0:
                                    a = b
                                    break
                                pick -= 1
                    else:
                        a = min(int(_uniform01(rng) * num_actions), num_actions - 1)
                    state, _o, rr = _step(state, a, num_states, t_ptr, t_idx, t_cum, o_ptr, o_idx, o_cum, reward, rng)
                    leaf += weight * rr
                    if terminal[state]:
                        break
                    weight *= gamma
                break
            node = child
            s = s2
        _backup(depth, leaf, path_node, path_action, path_reward, gamma, visits, counts, values)
    return n_nodes


def _search_kernel_history(n_sims, particles, num_states, num_actions, t_ptr, t_idx, t_cum, o_ptr, o_idx, o_cum,
                           reward, terminal, gamma, horizon, c, rng, visits, counts, values, children, memory0,
                           update, choose, prior, rollout_steps, n_nodes):
    """:func:`_search_kernel` with a :class:`HistoryRollout`: each simulation carries a copy of
    the root's ``memory0``, folds every step (tree and rollout) into it with ``update``, and
    takes its rollout actions from ``choose``; ``prior(memory, counts, values)`` sets a new
    node's statistics (a no-op unless the policy has one). Jitted per rollout policy (``update``
    and ``choose`` are compiled functions, so this is not cached)."""
    if n_nodes == 0:
        _clear_node(0, visits, counts, values, children)
        prior(memory0, counts[0], values[0])
        visits[0] = counts[0].sum()
        n_nodes = 1
    path_node = np.empty(horizon, np.int64)
    path_action = np.empty(horizon, np.int64)
    path_reward = np.empty(horizon, np.float64)
    memory = memory0.copy()
    n_particles = particles.shape[0]
    for _ in range(n_sims):
        memory[:] = memory0
        s = particles[min(int(_uniform01(rng) * n_particles), n_particles - 1)]
        node = 0
        depth = 0
        leaf = 0.0
        while depth < horizon:
            action = _ucb_action(node, visits, counts, values, num_actions, c, rng)
            s2, o, r = _step(s, action, num_states, t_ptr, t_idx, t_cum, o_ptr, o_idx, o_cum, reward, rng)
            update(memory, action, o)
            path_node[depth] = node
            path_action[depth] = action
            path_reward[depth] = r
            depth += 1
            if terminal[s2]:
                break
            child = children[node, action, o]
            if child < 0:
                child = n_nodes
                n_nodes += 1
                _clear_node(child, visits, counts, values, children)
                prior(memory, counts[child], values[child])
                visits[child] = counts[child].sum()
                children[node, action, o] = child
                weight = 1.0
                state = s2
                stop = horizon if rollout_steps < 0 else min(horizon, depth + rollout_steps)
                for _k in range(depth, stop):
                    a = choose(memory, _uniform01(rng))
                    state, o2, rr = _step(state, a, num_states, t_ptr, t_idx, t_cum, o_ptr, o_idx, o_cum, reward, rng)
                    update(memory, a, o2)
                    leaf += weight * rr
                    if terminal[state]:
                        break
                    weight *= gamma
                break
            node = child
            s = s2
        _backup(depth, leaf, path_node, path_action, path_reward, gamma, visits, counts, values)
    return n_nodes


_search_kernel_history = njit(_search_kernel_history)


@njit(cache=True)
def _no_prior(memory, counts, values):
    pass


@njit(cache=True)
def _reinvigorate_kernel(old, action, observation, num_states, t_ptr, t_idx, t_cum, o_ptr, o_idx, o_cum,
                         reward, terminal, out, max_tries, rng):
    n = 0
    tries = 0
    while n < out.shape[0] and tries < max_tries:
        tries += 1
        s = old[min(int(_uniform01(rng) * old.shape[0]), old.shape[0] - 1)]
        s2, o, _r = _step(s, action, num_states, t_ptr, t_idx, t_cum, o_ptr, o_idx, o_cum, reward, rng)
        if o == observation and not terminal[s2]:
            out[n] = s2
            n += 1
    return n


@njit(cache=True)
def _subtree_kernel(root, visits, counts, values, children, new_visits, new_counts, new_values, new_children):
    """Copy the subtree under ``root`` into the ``new_*`` arrays, ``root`` becoming node 0
    (breadth first); returns its number of nodes."""
    queue = np.empty(visits.shape[0], np.int64)
    queue[0] = root
    head, tail = 0, 1
    num_actions, num_obs = children.shape[1], children.shape[2]
    while head < tail:
        old = queue[head]
        new_visits[head] = visits[old]
        new_counts[head, :] = counts[old, :]
        new_values[head, :] = values[old, :]
        for a in range(num_actions):
            for o in range(num_obs):
                child = children[old, a, o]
                if child >= 0:
                    queue[tail] = child
                    new_children[head, a, o] = tail
                    tail += 1
                else:
                    new_children[head, a, o] = -1
        head += 1
    return tail


def _absorbing_zero_reward(t: tuple[np.ndarray, np.ndarray, np.ndarray], reward: np.ndarray, n_a: int,
                           n_s: int) -> np.ndarray:
    """States that every action keeps with probability 1 at reward 0 (whatever the
    observation), from ``T`` as CSR rows of cumulative probabilities and ``R (A|1, S|1, S|1, O|1)``."""
    ptr, idx, cum = t
    single = (np.diff(ptr) == 1).reshape(n_a, n_s)
    stays = single & (idx[np.minimum(ptr[:-1], idx.shape[0] - 1)].reshape(n_a, n_s) == np.arange(n_s))
    out = stays.all(0)
    for s in np.flatnonzero(out):
        r = reward[:, s if reward.shape[1] > 1 else 0, s if reward.shape[2] > 1 else 0, :]
        out[s] = bool(np.all(r == 0))
    return out


def _csr(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``(R, K)`` of distributions as CSR ``(ptr, indices, cumulative)`` over non-zeros."""
    r, k = np.nonzero(rows > 0)
    ptr = np.zeros(rows.shape[0] + 1, np.int64)
    ptr[1:] = np.cumsum(np.bincount(r, minlength=rows.shape[0]))
    return _cumulative_rows(ptr, k, rows[r, k])


class CompiledTabularSearch:
    """The numba kernel's inputs for one :class:`TabularPOMDP` (built once per model)."""

    def __init__(self, pomdp: TabularPOMDP, rollout: str | np.ndarray = "random"):
        cpu = pomdp.to("cpu", dtype=torch.float64)
        n_a, n_s, n_o = pomdp.num_actions, pomdp.num_states, pomdp.num_observations
        self.shape = (n_a, n_s, n_o)
        self.rollout_policy = np.zeros(0, np.int64)
        self.rollout_allowed = np.zeros((0, n_a), np.bool_)
        self.history = rollout if isinstance(rollout, HistoryRollout) else None
        if self.history is not None:  # a history-based rollout policy: jitted update and choose
            for name in ("update", "choose", "prior"):
                if name == "prior" and getattr(rollout, name, None) is None:
                    continue
                if not isinstance(getattr(rollout, name), CPUDispatcher):
                    raise TypeError(f"on the compiled path the rollout's {name} must be a numba.njit function, "
                                    f"got {type(getattr(rollout, name)).__name__} (or pass compiled=False)")
        elif not isinstance(rollout, str) and np.asarray(rollout).dtype == np.bool_:  # allowed actions
            allowed = np.asarray(rollout)
            if allowed.shape != (n_s, n_a):
                raise ValueError(f"a rollout action mask must have shape ({n_s}, {n_a}), got {allowed.shape}")
            if not allowed.any(1).all():
                raise ValueError(f"the rollout action mask allows no action in state {int(np.flatnonzero(~allowed.any(1))[0])}")
            self.rollout_allowed = np.ascontiguousarray(allowed)
        elif not isinstance(rollout, str):  # a state-based rollout policy given by the user
            policy = np.asarray(rollout)
            if policy.shape != (n_s,) or not np.issubdtype(policy.dtype, np.integer):
                raise ValueError(f"a rollout policy must be an int array of shape ({n_s},), "
                                 f"got {policy.dtype} {policy.shape}")
            if policy.min() < 0 or policy.max() >= n_a:
                raise ValueError(f"rollout policy actions must lie in 0..{n_a - 1}")
            self.rollout_policy = np.ascontiguousarray(policy, dtype=np.int64)
        elif rollout == "mdp":  # the underlying MDP's optimal policy, acting on the simulated state
            from .value_iteration import policy_iteration

            self.rollout_policy = policy_iteration(cpu).policy.numpy().astype(np.int64)
        elif rollout != "random":
            raise ValueError(f"rollout must be 'random' or 'mdp', got {rollout!r}")
        self.t = _transition_csr(cpu)
        self.o = _observation_csr(cpu)
        self.reward = np.ascontiguousarray(cpu.reward.numpy())
        self.terminal = cpu.terminal.numpy().astype(np.bool_)
        # simulations stop at terminal states and at absorbing states of zero reward (every
        # action stays, with reward 0: the return from there is exactly 0), e.g. RockSample's
        # exit in the POMDPX file, which marks no terminal state
        self.stop = self.terminal | _absorbing_zero_reward(self.t, self.reward, n_a, n_s)
        self.gamma = float(pomdp.discount)
        self._capacity = 0
        self._n_nodes = 0

    def _allocate(self, capacity: int):
        n_a, _, n_o = self.shape
        return (np.zeros(capacity, np.int64), np.zeros((capacity, n_a), np.int64),
                np.zeros((capacity, n_a), np.float64), np.full((capacity, n_a, n_o), -1, np.int64))

    def reset_tree(self) -> None:
        """Forget the tree: the next search starts from a fresh root."""
        self._n_nodes = 0

    def advance(self, action: int, observation: int) -> int:
        """Make the child ``(action, observation)`` of the root the new root, keeping its
        subtree (tree reuse; a fresh root when that child was never simulated); returns the
        number of nodes kept."""
        if self._n_nodes == 0 or self._children[0, action, observation] < 0:
            self._n_nodes = 0
            return 0
        fresh = self._allocate(self._capacity)
        self._n_nodes = int(_subtree_kernel(int(self._children[0, action, observation]), self._visits, self._counts,
                                            self._values, self._children, *fresh))
        self._visits, self._counts, self._values, self._children = fresh
        return self._n_nodes

    def search(self, particles: np.ndarray, n_sims: int, horizon: int, c: float, rng_state: np.ndarray,
               rollout_steps: int = -1, memory: np.ndarray | None = None) -> int:
        need = self._n_nodes + n_sims + 1  # each simulation adds at most one node
        if self._capacity < need:
            cap = max(need, 2 * self._capacity)
            fresh = self._allocate(cap)
            if self._n_nodes:
                for new, old in zip(fresh, (self._visits, self._counts, self._values, self._children)):
                    new[:self._n_nodes] = old[:self._n_nodes]
            self._visits, self._counts, self._values, self._children = fresh
            self._capacity = cap
        n_a, n_s, _ = self.shape
        if self.history is not None:
            memory = np.array(self.history.initial_memory if memory is None else memory, np.float64)
            self._n_nodes = int(_search_kernel_history(
                n_sims, particles, n_s, n_a, *self.t, *self.o, self.reward, self.stop, self.gamma, horizon, c,
                rng_state, self._visits, self._counts, self._values, self._children, memory, self.history.update,
                self.history.choose, getattr(self.history, "prior", None) or _no_prior, rollout_steps, self._n_nodes))
            return self._n_nodes
        self._n_nodes = int(_search_kernel(n_sims, particles, n_s, n_a, *self.t, *self.o, self.reward, self.stop,
                                           self.gamma, horizon, c, rng_state, self._visits, self._counts,
                                           self._values, self._children, self.rollout_policy,
                                           self.rollout_allowed, rollout_steps,
                                           self._n_nodes))
        return self._n_nodes

    def reinvigorate(self, old: np.ndarray, action: int, observation: int, count: int, max_tries: int,
                     rng_state: np.ndarray) -> np.ndarray:
        out = np.empty(count, np.int64)
        n_a, n_s, _ = self.shape
        n = _reinvigorate_kernel(old, action, observation, n_s, *self.t, *self.o, self.reward, self.terminal,
                                 out, max_tries, rng_state)
        return out[:n]

    def root(self) -> tuple[int, list[int], list[float]]:
        return int(self._visits[0]), self._counts[0].tolist(), self._values[0].tolist()


del numba
