"""The Small Maze, deterministic and stochastic (thesis 5.4, Table 5.2, Figure 5.4)."""

from __future__ import annotations

import torch

from ..pomdp import TabularPOMDP
from .barrier_maze import barrier_maze, load_layout

__all__ = ["small_maze", "small_maze_stochastic"]


def small_maze(discount: float = 1.0, dtype: torch.dtype | None = None) -> TabularPOMDP:
    """The deterministic Small Maze: ``layouts/small_maze.txt``, start at the lower right.

    - States: the 44 free squares of a 10x10 grid whose outer rows and columns are barriers
      (8x8 inside); named ``r{row}c{col}``.
    - Actions: ``north``, ``east``, ``south``, ``west``, deterministic; a move into a barrier
      leaves the agent in place.
    - Observations: 38, the distinct 8-neighbour barrier codes mapped to consecutive integers
      (see :mod:`.barrier_maze`); noise-free.
    - Rewards: +1 on reaching the goal, -1 for every other step.
    - Termination: the goal (upper left, ``r1c1``) is terminal. Start: the lower-right square
      ``r8c8`` (the layout's other ``S``, lower left, is the stochastic variant's second start).

    The layout was designed (``docs/maze_layout_search.py``) to give Table 5.2's counts and the
    thesis' optimum -12.0: a shortest path of 14 moves (13 x -1 + 1), the Manhattan distance
    between the corners of the 8x8 inside, which is why the 10x10 grid includes its border; and
    then (``--refine``) for the stochastic variant's random-controller figure (thesis 5.4: -681.3;
    here -677.1 +- 1.9 over 20000 random 1-5-state controllers).
    """
    layout = load_layout("small_maze")
    lower_right = max(layout.starts, key=lambda rc: rc[1])
    return barrier_maze(layout, starts=(lower_right,), success=1.0, discount=discount,
                        name="small-maze", dtype=dtype)


def small_maze_stochastic(discount: float = 1.0, success: float = 0.875,
                          dtype: torch.dtype | None = None) -> TabularPOMDP:
    """The stochastic Small Maze: the Small Maze's layout, start lower left or lower right.

    - States, actions, observations, rewards and termination as in :func:`small_maze`.
    - Transitions: an action succeeds with probability ``success`` (0.875) and otherwise leaves
      the agent where it is.
    - Start: ``r8c1`` or ``r8c8`` with probability 1/2 each.

    Fully-observed oracle (thesis 5.4: about -10.0 over 1000 runs): the shortest paths are 7
    moves (the left column is open) and 14 moves; each move takes 1/0.875 = 8/7 steps on
    average, so the optimal expected total is 2 - (8/7)(7 + 14)/2 = -10.0 exactly.
    """
    return barrier_maze(load_layout("small_maze"), success=success, discount=discount,
                        name="small-maze-stochastic", dtype=dtype)
