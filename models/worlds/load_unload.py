"""Load/Unload (thesis 5.4, Figure 5.2; rewards as in Aberdeen 2003)."""

from __future__ import annotations

import torch

from ..pomdp import DEFAULT_DTYPE, TabularPOMDP

__all__ = ["load_unload", "LENGTH"]

LENGTH = 5


def load_unload(discount: float = 1.0, dtype: torch.dtype | None = None) -> TabularPOMDP:
    """Load/Unload: a corridor of five squares; load at the right end, unload at the left end.

    - States: position 0 (left end) to 4 (right end) times loaded or not, 10 in all, named
      ``"0-unloaded"`` ... ``"4-unloaded"``, ``"0-loaded"`` ... ``"4-loaded"``. This is the
      state space of the continuing task of Peshkin et al. (1999) and Aberdeen (2003); here the
      task ends at the first delivery, so ``"0-loaded"`` (back at the left end with the load)
      is the terminal goal, and ``"4-unloaded"`` is never occupied from the start (arriving at
      the right end loads at once) but is kept so that the product is complete.
    - Actions: ``left``, ``right``; deterministic, a move into an end wall stays.
    - Observations: 3, from the walls north, south, east and west (thesis 5.4): ``left-end``
      (position 0), ``corridor`` (1 to 3), ``right-end`` (4); the load is not observed.
    - Rewards: +1 for the step that arrives at the right end unloaded (loading), +1 for the step
      that arrives at the left end loaded (unloading), -1 for every other step.
    - Termination: unloading (entering ``"0-loaded"``). Start: ``"0-unloaded"``. Undiscounted
      by default; the best total is 3 x -1 + 1 + 3 x -1 + 1 = -4.
    """
    dtype = dtype or DEFAULT_DTYPE
    n = 2 * LENGTH
    state = lambda pos, loaded: pos + LENGTH * int(loaded)  # noqa: E731
    T = torch.zeros(2, n, n, dtype=dtype)
    R = torch.zeros(2, n, n, dtype=dtype)
    goal = state(0, True)
    for a, step in enumerate((-1, +1)):
        for loaded in (False, True):
            for pos in range(LENGTH):
                s = state(pos, loaded)
                if s == goal:
                    T[a, s, s] = 1.0
                    continue
                nxt = min(max(pos + step, 0), LENGTH - 1)
                loads = not loaded and nxt == LENGTH - 1
                unloads = loaded and nxt == 0
                T[a, s, state(nxt, loaded or loads)] = 1.0
                R[a, s, state(nxt, loaded or loads)] = 1.0 if (loads or unloads) else -1.0
    Z = torch.zeros(n, 3, dtype=dtype)
    for loaded in (False, True):
        for pos in range(LENGTH):
            Z[state(pos, loaded), 0 if pos == 0 else (2 if pos == LENGTH - 1 else 1)] = 1.0
    b0 = torch.zeros(n, dtype=dtype)
    b0[state(0, False)] = 1.0
    terminal = torch.zeros(n, dtype=torch.bool)
    terminal[goal] = True
    names = [f"{p}-unloaded" for p in range(LENGTH)] + [f"{p}-loaded" for p in range(LENGTH)]
    return TabularPOMDP.from_arrays(
        T, Z, R, b0, discount, terminal=terminal, state_names=names,
        action_names=("left", "right"), observation_names=("left-end", "corridor", "right-end"),
        name="load-unload",
    )
