"""The Tunnels Maze (thesis 5.4, Table 5.2, Figure 5.5)."""

from __future__ import annotations

import torch

from ..pomdp import TabularPOMDP
from .barrier_maze import barrier_maze, load_layout

__all__ = ["tunnels"]


def tunnels(discount: float = 1.0, success: float = 0.875, dtype: torch.dtype | None = None) -> TabularPOMDP:
    """The Tunnels Maze: ``layouts/tunnels.txt``, the rules of the stochastic Small Maze.

    - States: the 165 free squares of a 20x20 grid with a barrier border (18x18 inside), laid
      out as one-square-wide tunnels (no 2x2 block of free squares); named ``r{row}c{col}``.
    - Actions: ``north``, ``east``, ``south``, ``west``; success probability ``success``
      (0.875), otherwise the agent stays.
    - Observations: 44 distinct 8-neighbour barrier codes (see :mod:`.barrier_maze`), noise-free.
    - Rewards: +1 on reaching the goal, -1 for every other step.
    - Termination: the goal (upper left, ``r1c1``) is terminal. Start: the lower-left ``r18c1``
      or the lower-right ``r18c18`` square with probability 1/2 each.

    The thesis' figure is not in the text; the layout was designed with
    ``docs/maze_layout_search.py`` for Table 5.2's counts and the oracle "about -33.0": the
    shortest paths from the two starts sum to 61 moves, so the optimal expected total is
    2 - (8/7)(61/2) = -32.857. With two equally likely starts no integer path lengths give
    -33.0 exactly (that needs a sum of 61.25); the thesis' figure is a 1000-run average, whose
    standard error here is about 0.15 (a seeded 1000-run average gives -32.85). The search then (``--refine``) kept every count and moved
    the random-controller average to the thesis' lower bound (5.4: -917.8; here -918.1 +- 1.0 over
    20000 random 1-5-state controllers).
    """
    return barrier_maze(load_layout("tunnels"), success=success, discount=discount,
                        name="tunnels", dtype=dtype)
