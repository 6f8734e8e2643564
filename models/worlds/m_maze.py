"""McCallum's M-Maze (McCallum 1995; thesis 5.4, Figure 5.3, and 6.4.3)."""

from __future__ import annotations

import torch

from ..pomdp import DEFAULT_DTYPE, TabularPOMDP

__all__ = ["m_maze", "M_MAZE_CELLS"]

#: (row, column) of the 11 squares in state order: the top row of five, then the upper and the
#: lower squares of the three legs hanging from columns 0, 2 and 4.
#:
#:     0  1  2  3  4
#:     5     6     7
#:     8     9     10        starts 8 and 10, goal 9
M_MAZE_CELLS = ((0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (1, 0), (1, 2), (1, 4), (2, 0), (2, 2), (2, 4))
_STARTS, _GOAL = (8, 10), 9
_ACTIONS = (("north", (-1, 0)), ("east", (0, 1)), ("south", (1, 0)), ("west", (0, -1)))


def m_maze(discount: float = 1.0, dtype: torch.dtype | None = None) -> TabularPOMDP:
    """The M-Maze.

    - States: 11 squares (:data:`M_MAZE_CELLS`), named ``"0"`` to ``"10"``.
    - Actions: ``north``, ``east``, ``south``, ``west``; deterministic, a move into a wall stays.
    - Observations: the walls north, east, south and west as a 4-bit code; the 6 codes that
      occur are mapped to consecutive integers in increasing order of the code and named by
      their NESW bits: ``0101`` (leg, upper), ``0111`` (leg, bottom: the starts and the goal),
      ``1000`` (top middle), ``1001`` (top-left corner), ``1010`` (top corridor), ``1100``
      (top-right corner). Noise-free (6.4.3 uses deterministic transitions and observations);
      the first observation is the start square's. The corners are the only clue to the start.
    - Rewards: +1 for the step that reaches the goal, -1 for every other step.
    - Termination: the goal (bottom of the middle leg, ``"9"``) is terminal. Start: ``"8"`` or
      ``"10"`` (bottoms of the outer legs), 1/2 each. Undiscounted by default; the best total
      is 5 x -1 + 1 = -4 (up 2, across 2, down 2). Thesis 6.4.3's optimal return -3.95
      (Table 6.2) is this path discounted at 0.99: use ``m_maze(discount=0.99)`` there.
    """
    dtype = dtype or DEFAULT_DTYPE
    index = {cell: i for i, cell in enumerate(M_MAZE_CELLS)}
    n = len(M_MAZE_CELLS)
    T = torch.zeros(len(_ACTIONS), n, n, dtype=dtype)
    for a, (_, (dr, dc)) in enumerate(_ACTIONS):
        for s, (r, c) in enumerate(M_MAZE_CELLS):
            T[a, s, index.get((r + dr, c + dc), s)] = 1.0
    T[:, _GOAL, :] = 0.0
    T[:, _GOAL, _GOAL] = 1.0
    codes = []
    for r, c in M_MAZE_CELLS:
        bits = [(r + dr, c + dc) not in index for _, (dr, dc) in _ACTIONS]  # N, E, S, W
        codes.append(sum(int(b) << (3 - i) for i, b in enumerate(bits)))
    distinct = sorted(set(codes))
    Z = torch.zeros(n, len(distinct), dtype=dtype)
    for s, code in enumerate(codes):
        Z[s, distinct.index(code)] = 1.0
    R = torch.full((len(_ACTIONS), n, n), -1.0, dtype=dtype)
    R[:, :, _GOAL] = 1.0
    R[:, _GOAL, :] = 0.0
    b0 = torch.zeros(n, dtype=dtype)
    b0[list(_STARTS)] = 0.5
    terminal = torch.zeros(n, dtype=torch.bool)
    terminal[_GOAL] = True
    return TabularPOMDP.from_arrays(
        T, Z, R, b0, discount, terminal=terminal, state_names=[str(s) for s in range(n)],
        action_names=[a for a, _ in _ACTIONS], observation_names=[format(c, "04b") for c in distinct],
        name="m-maze",
    )
