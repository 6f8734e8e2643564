"""RockSample[n, k] (Smith and Simmons 2004) as a user's simulator: a generative model written
by hand, not a table, in the variant SARSOP ships as ``RockSample_7_8.pomdpx``.

This is the example of the generative-model protocol of :mod:`ignota.policies.pomcp`
(``discount``, ``num_actions``, ``initial_state(rng, observation=None)`` and
``step(state, action, rng) -> (next_state, observation, reward, terminal)``): POMCP plans in it
without ever building the 12,800 x 12,800 transition table.

- States: the robot's cell ``(x, y)`` of an ``n x n`` grid, or the exit, and whether each of the
  ``k`` rocks is good. A state is the int ``robot * 2**k + sum_i good_i * 2**(k - 1 - i)`` with
  ``robot = x * n + y`` and the exit ``n * n``: the POMDPX file's flattening (first variable
  slowest, cells in the file's order ``s00 s01 ... s06 s10 ...``, ``bad`` = 0), so a state here
  is the same index as in ``read_pomdpx(...)``.
- Actions: ``north`` (y + 1), ``east`` (x + 1), ``south`` (y - 1), ``west`` (x - 1), ``check-i``
  for each rock, ``sample`` (the file's ``amn ame ams amw ac0 .. ac7 as``).
- Observations: ``good`` (0), ``bad`` (1). A check of rock ``i`` reports its true value with
  probability ``(1 + 2**(-d / d0)) / 2``, ``d`` the Euclidean distance from the robot to the
  rock and ``d0`` the half-efficiency distance (20 in the file); every other action observes
  ``good``.
- Rewards: leaving the grid to the east +10; sampling a good rock +10 (the rock becomes bad),
  a bad rock -10. In this variant leaving the grid by any other side, and sampling where there
  is no rock, cost -100 and end the episode (the original paper forbids those actions instead).
- Termination: at the exit (absorbing, reward 0). The robot starts at ``start``, each rock good
  with probability 1/2 independently.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np
from numba import njit

__all__ = ["RockSample", "ROCKSAMPLE_7_8", "PreferredActions"]

class PreferredActions(NamedTuple):
    """A history-based rollout policy (the ``HistoryRollout`` protocol of
    :mod:`ignota.policies.pomcp`): ``initial_memory``, ``update(memory, action, observation)``
    and ``choose(memory, u) -> action``."""

    initial_memory: np.ndarray
    update: Callable[[np.ndarray, int, int], None]
    choose: Callable[[np.ndarray, float], int]
    prior: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None


#: the rocks of ``RockSample_7_8.pomdpx`` ((x, y), in the file's order)
ROCKSAMPLE_7_8 = ((2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6))

_MOVES = ((0, 1), (1, 0), (0, -1), (-1, 0))  # north, east, south, west


class RockSample:
    """RockSample as a generative model (see the module docstring).

    Parameters
    ----------
    size : the grid is ``size x size``
    rocks : the rocks' cells ``(x, y)``
    start : the robot's first cell
    half_efficiency_distance : ``d0`` of the check sensor
    discount : the discount factor
    """

    def __init__(self, size: int = 7, rocks: tuple[tuple[int, int], ...] = ROCKSAMPLE_7_8,
                 start: tuple[int, int] = (0, 3), half_efficiency_distance: float = 20.0, discount: float = 0.95):
        if size < 1:
            raise ValueError(f"size must be at least 1, got {size}")
        for x, y in (*rocks, start):
            if not (0 <= x < size and 0 <= y < size):
                raise ValueError(f"cell ({x}, {y}) lies outside the {size} x {size} grid")
        if len(set(rocks)) != len(rocks):
            raise ValueError(f"two rocks share a cell: {rocks}")
        self.size = size
        self.rocks = tuple(rocks)
        self.start = start
        self.half_efficiency_distance = float(half_efficiency_distance)
        self.discount = float(discount)
        k = len(rocks)
        self.num_actions = 5 + k
        self.num_observations = 2
        self.num_states = (size * size + 1) * 2**k
        self.exit = size * size
        self.action_names = ("north", "east", "south", "west", *(f"check-{i}" for i in range(k)), "sample")
        self._rock_at = {cell: i for i, cell in enumerate(rocks)}
        # P(observation = good | check i, robot cell, rock i good) and (... rock i bad)
        self._accuracy = [[self.check_accuracy(i, (c // size, c % size)) for c in range(size * size)]
                          for i in range(k)]

    # ---------------------------------------------------------------- encoding
    def encode(self, cell: tuple[int, int] | None, good: tuple[bool, ...]) -> int:
        """The state index of the robot at ``cell`` (``None``: the exit) with rocks ``good``."""
        robot = self.exit if cell is None else cell[0] * self.size + cell[1]
        bits = 0
        for g in good:
            bits = 2 * bits + int(bool(g))
        return robot * 2 ** len(self.rocks) + bits

    def decode(self, state: int) -> tuple[tuple[int, int] | None, tuple[bool, ...]]:
        """``(cell or None at the exit, good per rock)`` of a state index."""
        k = len(self.rocks)
        robot, bits = divmod(int(state), 2**k)
        cell = None if robot == self.exit else (robot // self.size, robot % self.size)
        return cell, tuple(bool(bits >> (k - 1 - i) & 1) for i in range(k))

    def check_accuracy(self, rock: int, cell: tuple[int, int]) -> float:
        """Probability that checking ``rock`` from ``cell`` reports its true value."""
        rx, ry = self.rocks[rock]
        d = math.hypot(cell[0] - rx, cell[1] - ry)
        return 0.5 * (1.0 + 2.0 ** (-d / self.half_efficiency_distance))

    # ---------------------------------------------------------------- generative model
    def initial_state(self, rng: np.random.Generator, observation: int | None = None) -> int:
        """The robot at ``start``, each rock good with probability 1/2."""
        k = len(self.rocks)
        return (self.start[0] * self.size + self.start[1]) * 2**k + int(rng.integers(2**k))

    def step(self, state: int, action: int, rng: np.random.Generator) -> tuple[int, int, float, bool]:
        """``(next_state, observation, reward, terminal)`` after ``action`` in ``state``."""
        k = len(self.rocks)
        robot, bits = divmod(int(state), 2**k)
        if robot == self.exit:
            return state, 0, 0.0, True
        n = self.size
        x, y = divmod(robot, n)
        if action < 4:  # a move; off the grid is the exit: +10 to the east, -100 elsewhere
            dx, dy = _MOVES[action]
            nx, ny = x + dx, y + dy
            if 0 <= nx < n and 0 <= ny < n:
                return (nx * n + ny) * 2**k + bits, 0, 0.0, False
            return self.exit * 2**k + bits, 0, 10.0 if action == 1 else -100.0, True
        if action == 4 + k:  # sample
            rock = self._rock_at.get((x, y))
            if rock is None:
                return self.exit * 2**k + bits, 0, -100.0, True
            mask = 1 << (k - 1 - rock)
            reward = 10.0 if bits & mask else -10.0
            return robot * 2**k + (bits & ~mask), 0, reward, False
        if not 4 <= action < 4 + k:
            raise ValueError(f"action must lie in 0..{4 + k}, got {action}")
        rock = action - 4
        good = bits >> (k - 1 - rock) & 1
        correct = rng.random() < self._accuracy[rock][robot]
        return state, (0 if good else 1) if correct else (1 if good else 0), 0.0, False

    def legal_actions(self) -> np.ndarray:
        """Actions of the original RockSample per state, a bool mask ``(num_states,
        num_actions)``: moves that stay on the grid or leave it to the east, every check, and
        sampling only on a rock (what this variant punishes with -100 is left out). At the
        exit every action is allowed (nothing happens there)."""
        n, k = self.size, len(self.rocks)
        mask = np.ones((self.num_states, self.num_actions), np.bool_)
        for robot in range(n * n):
            x, y = divmod(robot, n)
            rows = slice(robot * 2**k, (robot + 1) * 2**k)
            for action, (dx, dy) in enumerate(_MOVES):
                if not (0 <= x + dx < n and 0 <= y + dy < n) and action != 1:
                    mask[rows, action] = False
            if (x, y) not in self._rock_at:
                mask[rows, 4 + k] = False
        return mask

    def greedy_rollout_policy(self) -> np.ndarray:
        """A rollout policy from domain knowledge, one action per state ``(num_states,)``: on a
        good rock sample it; otherwise move toward the nearest good rock (Manhattan distance,
        x first, ties to the lower rock index); with none left move east to the exit. It reads
        the simulated state's rock values, so as a value estimate it is optimistic (as the
        MDP's policy is); it never leaves the grid except by the exit."""
        k = len(self.rocks)
        policy = np.zeros(self.num_states, np.int64)
        for state in range(self.num_states):
            cell, good = self.decode(state)
            if cell is None:
                continue
            if cell in self._rock_at and good[self._rock_at[cell]]:
                policy[state] = 4 + k
                continue
            targets = [(abs(rx - cell[0]) + abs(ry - cell[1]), i) for i, (rx, ry) in enumerate(self.rocks) if good[i]]
            if not targets:
                policy[state] = 1
                continue
            rx, ry = self.rocks[min(targets)[1]]
            if rx != cell[0]:
                policy[state] = 1 if rx > cell[0] else 3
            else:
                policy[state] = 0 if ry > cell[1] else 2
        return policy

    def preferred_actions(self, max_checks: int = 5, tree: bool = True, prior_count: int = 0,
                          prior_value: float = 0.0) -> PreferredActions:
        """Silver and Veness' (2010) domain-knowledge rollout for RockSample, a history-based
        policy for :class:`ignota.policies.pomcp.POMCP` (``rollout=``, its ``HistoryRollout``
        protocol). The history is summarised per rock: the count of ``good`` minus ``bad``
        check results, the number of checks, and whether it was sampled, beside the robot's
        cell (known from the moves). At each step of a rollout:

        1. on an unsampled rock with more ``good`` than ``bad`` results: sample;
        2. else, with no unsampled rock left that is not believed bad (count < 0): move east,
           to the exit;
        3. else pick uniformly among the moves towards such a rock (staying on the grid) and the
           checks of rocks whose value is uncertain (unsampled, fewer than ``max_checks``
           checks, ``|count| < 2``); a check from the rock's own cell is exact and settles it;
           with none of these, move east.

        The two functions are numba-jitted (the geometry is frozen in), so the compiled
        tabular path runs them inside its kernel; the Python path calls them as they are.
        Memory: ``[x, y, out, count_0.., checks_0.., sampled_0.., interesting, checkable]``
        (``out`` = 1 once the robot has left the grid or sampled where no rock is; the last two
        are bit masks over the rocks kept in step with the entries).

        With ``tree=True`` (the default) it also brings knowledge into the tree (``prior``,
        which POMCP calls for every new history): the actions this variant punishes with -100
        and the exit (leaving the grid but to the east, sampling where no rock is) start at
        their exact value -100 with 100 visits, so the search need not try them (the original
        game has no such actions), and with ``prior_count > 0`` the preferred actions start
        with ``prior_count`` visits at ``prior_value`` (the paper's knowledge in the tree).
        Measured on RockSample[7,8] (4000 simulations, c = 20, 30 episodes): the rollout alone
        8.46 +- 0.98, with the -100 actions known 17.28 +- 1.24 (19.72 +- 1.13 at 16,000
        simulations, 50 episodes), adding 10 visits at 10 for the preferred actions 16.14 +- 1.39
        (benchmarks/README.md)."""
        return _preferred_actions(self.size, self.rocks, self.start, int(max_checks), bool(tree),
                                  int(prior_count), float(prior_value))

    def observation_probability(self, action: int, next_state: int) -> float:
        """``P(observation = good | action, next_state)`` (what :meth:`step` draws from)."""
        k = len(self.rocks)
        robot, bits = divmod(int(next_state), 2**k)
        if robot == self.exit or not 4 <= action < 4 + k:
            return 1.0
        rock = action - 4
        accuracy = self._accuracy[rock][robot]
        return accuracy if bits >> (k - 1 - rock) & 1 else 1.0 - accuracy


def _preferred_actions(size: int, rocks: tuple[tuple[int, int], ...], start: tuple[int, int],
                       max_checks: int, tree: bool, prior_count: int, prior_value: float) -> PreferredActions:
    """The jitted functions of :meth:`RockSample.preferred_actions` for one geometry.

    Besides the per-rock entries the memory keeps two bit masks up to date (rock ``i`` is bit
    ``i``): the rocks not sampled and not believed bad, and the rocks still worth a check; a
    table ``moves[mask, x, y]`` (4 bits: north, east, south, west) precomputed for every mask
    then gives the preferred moves, so a rollout step costs no loop over the rocks."""
    k = len(rocks)
    if k > 16:
        raise ValueError(f"preferred_actions handles at most 16 rocks, got {k}")
    rock_x = np.array([x for x, _ in rocks], np.int64)
    rock_y = np.array([y for _, y in rocks], np.int64)
    rock_at = np.full((size, size), -1, np.int64)
    for i, (x, y) in enumerate(rocks):
        rock_at[x, y] = i
    n = size
    count0, checks0, sampled0 = 3, 3 + k, 3 + 2 * k  # offsets in memory
    interesting_at, checkable_at = 3 + 3 * k, 4 + 3 * k
    north, east, south, west, sample = 0, 1, 2, 3, 4 + k
    masks = np.arange(2**k)[:, None]
    bit = (masks >> np.arange(k)) & 1  # (2^k, k)
    xs, ys = np.arange(n)[:, None, None], np.arange(n)[None, :, None]  # (n, 1, 1), (1, n, 1)
    moves = np.zeros((2**k, n, n), np.int8)
    for m in range(2**k):
        live = bit[m].astype(bool)
        go_n = (rock_y[live] > ys).any(-1) & (ys[..., 0] + 1 < n)
        go_e = (rock_x[live] > xs).any(-1) & np.ones((1, n), bool)
        go_s = (rock_y[live] < ys).any(-1) & (ys[..., 0] - 1 >= 0)
        go_w = (rock_x[live] < xs).any(-1) & (xs[..., 0] - 1 >= 0)
        moves[m] = go_n * 1 + go_e * 2 + go_s * 4 + go_w * 8
    popcount = bit.sum(1).astype(np.int64)

    @njit
    def refresh(memory, i):
        """Rock ``i``'s bits in the two masks, from its entries."""
        interesting = int(memory[interesting_at]) & ~(1 << i)
        checkable = int(memory[checkable_at]) & ~(1 << i)
        if memory[sampled0 + i] == 0:
            if memory[count0 + i] >= 0:
                interesting |= 1 << i
            if memory[checks0 + i] < max_checks and abs(memory[count0 + i]) < 2:
                checkable |= 1 << i
        memory[interesting_at] = interesting
        memory[checkable_at] = checkable

    @njit
    def update(memory, action, observation):
        if memory[2] > 0:
            return
        x, y = int(memory[0]), int(memory[1])
        if action < 4:
            dx = 1 if action == east else (-1 if action == west else 0)
            dy = 1 if action == north else (-1 if action == south else 0)
            if 0 <= x + dx < n and 0 <= y + dy < n:
                memory[0] = x + dx
                memory[1] = y + dy
            else:
                memory[2] = 1.0
        elif action == sample:
            rock = rock_at[x, y]
            if rock < 0:
                memory[2] = 1.0
            else:
                memory[sampled0 + rock] = 1.0
                refresh(memory, rock)
        else:
            rock = action - 4
            memory[checks0 + rock] += 1.0
            if rock_x[rock] == x and rock_y[rock] == y:  # from the rock's cell the check is exact
                memory[count0 + rock] = 1e6 if observation == 0 else -1e6
            else:
                memory[count0 + rock] += 1.0 if observation == 0 else -1.0
            refresh(memory, rock)

    @njit
    def preferred(memory, j, u):
        """With ``u >= 0`` the preferred action at ``memory`` of rank ``floor(u * count)``;
        else with ``j >= 0`` the ``j``-th, with ``j < 0`` their number (counted, not listed:
        nothing is allocated per rollout step)."""
        if memory[2] > 0:
            return 1 if j < 0 and u < 0 else east
        x, y = int(memory[0]), int(memory[1])
        rock = rock_at[x, y]
        if rock >= 0 and memory[sampled0 + rock] == 0 and memory[count0 + rock] > 0:
            return 1 if j < 0 and u < 0 else sample
        interesting = int(memory[interesting_at])
        if interesting == 0:
            return 1 if j < 0 and u < 0 else east
        go = moves[interesting, x, y]
        checkable = int(memory[checkable_at])
        n_moves = (go & 1) + ((go >> 1) & 1) + ((go >> 2) & 1) + ((go >> 3) & 1)
        total = n_moves + popcount[checkable]
        if total == 0:
            return 1 if j < 0 and u < 0 else east
        if u >= 0:
            j = min(int(u * total), total - 1)
        elif j < 0:
            return total
        if j < n_moves:  # the j-th of north, east, south, west that are preferred
            for action in range(4):
                if go >> action & 1:
                    if j == 0:
                        return action
                    j -= 1
        j -= n_moves
        for i in range(k):
            if checkable >> i & 1:
                if j == 0:
                    return 4 + i
                j -= 1
        return east

    @njit
    def choose(memory, u):
        return preferred(memory, 0, u)

    @njit
    def prior(memory, counts, values):
        if memory[2] > 0:
            return
        x, y = int(memory[0]), int(memory[1])
        for action in range(4):  # leaving the grid but to the east: -100 and the exit, exactly
            dx = 1 if action == east else (-1 if action == west else 0)
            dy = 1 if action == north else (-1 if action == south else 0)
            if action != east and not (0 <= x + dx < n and 0 <= y + dy < n):
                counts[action] = 100
                values[action] = -100.0
        if rock_at[x, y] < 0:  # sampling where no rock is: the same
            counts[sample] = 100
            values[sample] = -100.0
        if prior_count > 0:
            for j in range(preferred(memory, -1, -1.0)):
                action = preferred(memory, j, -1.0)
                counts[action] = prior_count
                values[action] = prior_value

    memory = np.zeros(5 + 3 * k, np.float64)
    memory[0], memory[1] = start
    memory[interesting_at] = 2**k - 1
    memory[checkable_at] = 2**k - 1 if max_checks > 0 else 0
    return PreferredActions(memory, update, choose, prior if tree else None)
