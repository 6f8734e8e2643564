"""Russell and Norvig's 4x3 grid as the thesis describes it (6.4.2, Figure 6.2)."""

from __future__ import annotations

import torch

from ..pomdp import DEFAULT_DTYPE, TabularPOMDP

__all__ = ["grid_4x3", "GRID_4X3_CELLS"]

#: (row, column) of the 11 locations, row 0 at the top, in the state order of ``4x3.95.POMDP``:
#:
#:     0  1  2  3(+1)
#:     4  #  5  6(-1)
#:     7  8  9  10
GRID_4X3_CELLS = ((0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 2), (1, 3),
                  (2, 0), (2, 1), (2, 2), (2, 3))
_GOOD, _BAD = 3, 6
#: Actions in the order of ``4x3.95.POMDP`` (n s e w) with offsets and their two perpendiculars.
_ACTIONS = (("north", (-1, 0)), ("south", (1, 0)), ("east", (0, 1)), ("west", (0, -1)))


def grid_4x3(discount: float = 0.75, success: float = 0.8, dtype: torch.dtype | None = None) -> TabularPOMDP:
    """The 4x3 grid of thesis Figure 6.2.

    - States: the 11 locations of a 4x3 grid with one obstacle, numbered as in
      :data:`GRID_4X3_CELLS` (``"0"`` to ``"10"``); ``"3"`` is the +1 terminal, ``"6"`` the -1.
    - Actions: ``north``, ``south``, ``east``, ``west``. The intended move happens with
      probability ``success`` (0.8) and each perpendicular move with (1 - success) / 2 (0.1);
      a move into the outer wall or the obstacle leaves the agent in place.
    - Observations: whether there is a wall (or the obstacle) to the agent's left and right:
      ``neither``, ``left``, ``right``, ``both``. The agent has no heading, so "left" and "right"
      are the fixed directions west and east of the map, as in Cassandra's ``4x3.95.POMDP``.
      Noise-free, action-independent; the first observation is that of the start square.
    - Rewards: +1 or -1 for the step that reaches the +1 or -1 terminal ("the reward received
      upon reaching them"), -0.04 for every other step.
    - Termination: both terminals end the episode. Start: uniform over the nine non-terminal
      squares. Discount 0.75 by default (thesis 6.4.2).

    Differences from ``4x3.95.POMDP``: there the terminals are not terminal (acting in one
    gives its +1/-1 and returns the agent to the start distribution), rewards belong to the state
    acted from, the terminals have their own observations ``good`` and ``bad`` (6 in all, here
    4), and the discount is 0.95. The transitions are the same except one entry: the file
    sends the 0.1 south slip of ``east`` from square 9 (bottom row, where south is a wall) to
    square 8, west of it; here the agent stays in 9, as everywhere else a slip meets a wall.
    """
    if not 0.0 <= success <= 1.0:
        raise ValueError(f"success must lie in [0, 1], got {success}")
    dtype = dtype or DEFAULT_DTYPE
    index = {cell: i for i, cell in enumerate(GRID_4X3_CELLS)}
    n = len(GRID_4X3_CELLS)

    def move(s: int, offset: tuple[int, int]) -> int:
        r, c = GRID_4X3_CELLS[s]
        return index.get((r + offset[0], c + offset[1]), s)

    slip = (1.0 - success) / 2.0
    T = torch.zeros(len(_ACTIONS), n, n, dtype=dtype)
    for a, (_, (dr, dc)) in enumerate(_ACTIONS):
        for s in range(n):
            T[a, s, move(s, (dr, dc))] += success
            T[a, s, move(s, (dc, dr))] += slip      # the two perpendicular directions
            T[a, s, move(s, (-dc, -dr))] += slip
    for g in (_GOOD, _BAD):
        T[:, g, :] = 0.0
        T[:, g, g] = 1.0
    Z = torch.zeros(n, 4, dtype=dtype)
    for s, (r, c) in enumerate(GRID_4X3_CELLS):
        left = (r, c - 1) not in index
        right = (r, c + 1) not in index
        Z[s, int(left) + 2 * int(right)] = 1.0
    R = torch.full((len(_ACTIONS), n, n), -0.04, dtype=dtype)
    R[:, :, _GOOD] = 1.0
    R[:, :, _BAD] = -1.0
    R[:, [_GOOD, _BAD], :] = 0.0
    terminal = torch.zeros(n, dtype=torch.bool)
    terminal[[_GOOD, _BAD]] = True
    b0 = (~terminal).to(dtype) / 9.0
    return TabularPOMDP.from_arrays(
        T, Z, R, b0, discount, terminal=terminal,
        state_names=[str(s) for s in range(n)],
        action_names=[a for a, _ in _ACTIONS],
        observation_names=("neither", "left", "right", "both"),
        name="grid-4x3",
    )
