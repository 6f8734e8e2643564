"""The mouse maze of chapter 2 as an MDP (thesis 2.3.3) and as a POMDP (thesis 2.5.2).

The thesis numbers the squares of a 7x7 maze 1 to 49 row by row (Figure 2.2) but its wall
layout is not in the text. ``layouts/mouse_maze.txt`` is a layout chosen to fit every fact the
text states (``+``, ``-`` and ``|`` draw walls, ``S`` is the start 46, ``C`` the cheese at 4):

- the mouse starts in 46 and the cheese (square 4) is reachable (18 moves away);
- square 1 has walls to the north and west only, so it observes NESW = ``1001`` = 9;
- squares 2, 6, 9, 10, 12, 17, 20, 23, 30, 31, 38, 45, 47 and 48, and no others, share one
  observation. It must be ``1010`` = 10 (walls north and south): 2 lies on the top edge and 47
  on the bottom edge, so both bits N and S are set; 2's west neighbour is 1, which has no east
  wall, so W is clear; and 47 and 48 are neighbours sharing the observation, so neither can
  have a wall between them: E is clear.
"""

from __future__ import annotations

from importlib import resources

import torch

from ..pomdp import DEFAULT_DTYPE, TabularPOMDP

__all__ = ["mouse_maze", "mouse_maze_mdp", "mouse_maze_walls", "SIZE", "START", "CHEESE"]

SIZE = 7
START = 46
CHEESE = 4
#: Actions in the thesis' order, with their (row, column) offsets.
ACTIONS = (("up", (-1, 0)), ("down", (1, 0)), ("left", (0, -1)), ("right", (0, 1)))


def mouse_maze_walls() -> dict[int, tuple[bool, bool, bool, bool]]:
    """Walls (north, east, south, west) of each square 1..49, read from the layout file."""
    text = resources.files(__package__).joinpath("layouts", "mouse_maze.txt").read_text()
    lines = [line for line in text.splitlines() if line.strip()]
    if len(lines) != 2 * SIZE + 1 or any(len(line) != 2 * SIZE + 1 for line in lines):
        raise ValueError(f"layouts/mouse_maze.txt must be {2 * SIZE + 1} lines of {2 * SIZE + 1} characters")
    walls = {}
    for r in range(SIZE):
        for c in range(SIZE):
            y, x = 2 * r + 1, 2 * c + 1
            walls[r * SIZE + c + 1] = (lines[y - 1][x] != " ", lines[y][x + 1] != " ",
                                       lines[y + 1][x] != " ", lines[y][x - 1] != " ")
    return walls


def _observation_code(wall: tuple[bool, bool, bool, bool]) -> int:
    n, e, s, w = wall
    return 8 * n + 4 * e + 2 * s + w


def _mdp_parts(success: float, dtype):
    if not 0.0 < success <= 1.0:
        raise ValueError(f"success must lie in (0, 1], got {success}")
    walls = mouse_maze_walls()
    n = SIZE * SIZE
    T = torch.zeros(len(ACTIONS), n, n, dtype=dtype)
    blocked = {"up": 0, "right": 1, "down": 2, "left": 3}
    for a, (name, (dr, dc)) in enumerate(ACTIONS):
        for square in range(1, n + 1):
            s = square - 1
            if walls[square][blocked[name]]:
                T[a, s, s] = 1.0
            else:
                T[a, s, s + dr * SIZE + dc] = success
                T[a, s, s] += 1.0 - success
    cheese = CHEESE - 1
    T[:, cheese, :] = 0.0
    T[:, cheese, cheese] = 1.0
    R = torch.full((len(ACTIONS), n, n), -1.0, dtype=dtype)
    R[:, :, cheese] = 100.0
    R[:, cheese, :] = 0.0
    b0 = torch.zeros(n, dtype=dtype)
    b0[START - 1] = 1.0
    terminal = torch.zeros(n, dtype=torch.bool)
    terminal[cheese] = True
    return walls, T, R, b0, terminal


def mouse_maze(flip: float = 0.0, discount: float = 0.95, success: float = 0.9,
               dtype: torch.dtype | None = None) -> TabularPOMDP:
    """The mouse maze as a POMDP with wall observations (thesis 2.5.2).

    - States: squares ``"1"`` to ``"49"`` (index = number - 1), numbered row by row.
    - Actions: ``up``, ``down``, ``left``, ``right``. A move succeeds with probability
      ``success`` (0.9); if it fails, or a wall is in the way, the mouse stays.
    - Observations: 16, the walls north, east, south and west as the bits of a number
      (``"1001"`` = 9: walls N and W), index = that number. Each bit is flipped independently
      with probability ``flip`` (default 0: the true walls). The first observation is drawn the
      same way in the start square.
    - Rewards: 100 for the step that reaches the cheese (square 4), -1 for every other step.
    - Termination: reaching the cheese ends the episode (it is terminal); the thesis leaves
      this open, and a goal-attainment task is its natural reading. Start: square 46.
    - Discount 0.95 by default (the thesis states none for this example).
    """
    if not 0.0 <= flip <= 1.0:
        raise ValueError(f"flip must lie in [0, 1], got {flip}")
    dtype = dtype or DEFAULT_DTYPE
    walls, T, R, b0, terminal = _mdp_parts(success, dtype)
    Z = torch.zeros(SIZE * SIZE, 16, dtype=dtype)
    for square, wall in walls.items():
        true = _observation_code(wall)
        for o in range(16):
            differ = bin(true ^ o).count("1")
            Z[square - 1, o] = flip**differ * (1.0 - flip) ** (4 - differ)
    return TabularPOMDP.from_arrays(
        T, Z, R, b0, discount, terminal=terminal,
        state_names=[str(k) for k in range(1, SIZE * SIZE + 1)],
        action_names=[a for a, _ in ACTIONS],
        observation_names=[format(o, "04b") for o in range(16)],
        name="mouse-maze",
    )


def mouse_maze_mdp(discount: float = 0.95, success: float = 0.9,
                   dtype: torch.dtype | None = None) -> TabularPOMDP:
    """The mouse maze as a fully observable MDP (thesis 2.3.3): as :func:`mouse_maze` but the
    observation is the state itself (49 observations, ``"1"`` to ``"49"``)."""
    dtype = dtype or DEFAULT_DTYPE
    _, T, R, b0, terminal = _mdp_parts(success, dtype)
    names = [str(k) for k in range(1, SIZE * SIZE + 1)]
    return TabularPOMDP.from_arrays(
        T, torch.eye(SIZE * SIZE, dtype=dtype), R, b0, discount, terminal=terminal,
        state_names=names, action_names=[a for a, _ in ACTIONS], observation_names=names,
        name="mouse-maze-mdp",
    )
