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
root's ``argmax_a Q(ha)``.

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

__all__ = ["GenerativeModel", "TabularGenerative", "POMCP", "POMCPStats"]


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
        self._t = [[_sparse_row(row) for row in rows] for rows in cpu.transition.numpy()]  # [a][s]
        self._o = [[_sparse_row(row) for row in rows] for rows in cpu.observation.numpy()]  # [a][s']
        self._b0 = _sparse_row(cpu.initial_belief.numpy())
        joint = cpu.initial_belief.numpy()[:, None] * cpu.initial_observation.numpy()  # (S, O)
        self._b0_given = [_sparse_row(joint[:, o]) if joint[:, o].sum() > 0 else None for o in range(joint.shape[1])]
        r = cpu.reward.numpy()
        self._reward_as = r[:, :, 0, 0].tolist() if r.shape[2] == 1 and r.shape[3] == 1 else None
        self._reward = r
        self._terminal = cpu.terminal.numpy().tolist()
        self._rng: np.random.Generator | None = None
        self._buffer: list[float] = []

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
        cum, idx = self._t[action][state]
        nxt = idx[min(bisect_right(cum, buffer.pop() * cum[-1]), len(idx) - 1)]
        cum, idx = self._o[action][nxt]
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
    """

    def __init__(self, model: GenerativeModel | TabularPOMDP, simulations: int = 1000, exploration: float | None = None,
                 max_depth: int = 100, epsilon: float = 0.01, min_particles: int = 100, num_particles: int = 1000,
                 max_rejections: int = 20_000):
        if isinstance(model, TabularPOMDP):
            model = TabularGenerative(model)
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
        self.root = _Node(self.model.num_actions)
        self.root.particles = [self.model.initial_state(self.rng, observation) for _ in range(self.num_particles)]

    def act(self, generator: torch.Generator | None = None) -> int:
        """Search from the current root and return the best action."""
        self.search()
        return self.best_action()

    def observe(self, action: int, observation: int, reward: float) -> None:
        """Move the root to ``h a o`` (keeping its subtree and particles), reinvigorated by
        rejection when it holds fewer than ``min_particles``."""
        old = self.root
        child = old.children.get((action, observation))
        new = child if child is not None else _Node(self.model.num_actions)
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
        if not root.particles:
            root.particles = [self.model.initial_state(self.rng) for _ in range(self.num_particles)]
        particles = list(root.particles)  # draws come from the belief as the step began
        start = time.perf_counter()
        rng = self.rng
        for _ in range(n):
            state = particles[int(rng.integers(len(particles)))]
            self._simulate(state, root, 0)
        seconds = time.perf_counter() - start
        self.stats = POMCPStats(n, seconds, root.visits, len(root.particles), self.stats.reinvigorated)
        return self.stats

    def _simulate(self, state, node: _Node, depth: int) -> float:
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
        if terminal:
            ret = reward
        else:
            key = (action, obs)
            child = node.children.get(key)
            if child is None:
                child = node.children[key] = _Node(num_actions)
                child.particles.append(nxt)
                ret = reward + gamma * self._rollout(nxt, depth + 1)
            else:
                child.particles.append(nxt)
                ret = reward + gamma * self._simulate(nxt, child, depth + 1)
        node.visits += 1
        counts[action] += 1
        values[action] += (ret - values[action]) / counts[action]
        return ret

    def _rollout(self, state, depth: int) -> float:
        """Discounted return of uniformly random actions from ``state`` up to the horizon."""
        model, gamma = self.model, self.model.discount
        total, weight = 0.0, 1.0
        rng = self.rng
        actions = rng.integers(model.num_actions, size=max(0, self._horizon - depth)).tolist()
        for action in actions:
            state, _, reward, terminal = model.step(state, action, rng)
            total += weight * reward
            if terminal:
                break
            weight *= gamma
        return total
