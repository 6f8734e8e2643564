"""Grid mazes built from 1x1 barriers, with 8-neighbour barrier observations (thesis 5.4).

The common machinery of the Small Maze (:mod:`.small_maze`) and the Tunnels Maze
(:mod:`.tunnels`). A layout is a text file in ``layouts/``: one character per grid square,
``#`` a barrier, ``.`` free, ``G`` the goal, ``S`` a start (both free). The outer rows and
columns are barriers in the layouts shipped here, so no free square looks outside the grid; a
layout without that border is read as if everything outside the grid were barrier.

Model
-----
- States: the free squares in row-major order, named ``r{row}c{col}`` (grid coordinates, the
  border included).
- Actions: ``north``, ``east``, ``south``, ``west``. An action succeeds with probability
  ``success`` (moving to the neighbouring square, or staying where a barrier is in the way) and
  otherwise leaves the agent where it is.
- Observations: the eight surrounding squares read clockwise from north (N, NE, E, SE, S, SW,
  W, NW) as bits, 1 for a barrier; the distinct codes that occur are mapped to consecutive
  integers in increasing order of the code (thesis 5.4), and named by their bit strings in that
  order (``"10001111"``: barriers N, S, SW, W, NW). Observations are noise-free and do not
  depend on the action; the first observation of an episode is the start square's.
- Rewards: +1 for the step that enters the goal, -1 for every other step.
- Termination: the goal is terminal. Undiscounted (discount 1) by default, as the chapter 5
  returns are undiscounted totals.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import torch

from ..pomdp import DEFAULT_DTYPE, TabularPOMDP

__all__ = ["BarrierLayout", "load_layout", "parse_layout", "barrier_maze", "format_code", "NEIGHBOURS8", "MOVES"]

#: Offsets (row, column) of the eight neighbours, clockwise from north; bit i of a code is
#: neighbour i.
NEIGHBOURS8 = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))
#: Offsets of the actions north, east, south, west.
MOVES = (("north", (-1, 0)), ("east", (0, 1)), ("south", (1, 0)), ("west", (0, -1)))


@dataclass(frozen=True)
class BarrierLayout:
    """A parsed layout: ``free[r][c]`` booleans, the goal and the start squares ``(row, col)``."""

    free: tuple[tuple[bool, ...], ...]
    goal: tuple[int, int]
    starts: tuple[tuple[int, int], ...]

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.free), len(self.free[0])

    def is_free(self, r: int, c: int) -> bool:
        h, w = self.shape
        return 0 <= r < h and 0 <= c < w and self.free[r][c]

    def cells(self) -> list[tuple[int, int]]:
        """Free squares in row-major order (the state order)."""
        h, w = self.shape
        return [(r, c) for r in range(h) for c in range(w) if self.free[r][c]]

    def code(self, r: int, c: int) -> int:
        """The 8-bit barrier code of square ``(r, c)`` (outside the grid counts as barrier)."""
        return sum(int(not self.is_free(r + dr, c + dc)) << i for i, (dr, dc) in enumerate(NEIGHBOURS8))


def parse_layout(text: str, where: str = "layout") -> BarrierLayout:
    """Parse layout text (``#``, ``.``, ``G``, ``S``; blank lines ignored). Raises ``ValueError``
    naming ``where``, the line and the column of a bad character."""
    rows = [line.rstrip("\n") for line in text.splitlines() if line.strip()]
    if not rows:
        raise ValueError(f"{where}: empty layout")
    width = len(rows[0])
    free, goal, starts = [], None, []
    for r, line in enumerate(rows):
        if len(line) != width:
            raise ValueError(f"{where}, line {r + 1}: {len(line)} characters, expected {width} like line 1")
        row = []
        for c, ch in enumerate(line):
            if ch not in "#.GS":
                raise ValueError(f"{where}, line {r + 1}, column {c + 1}: {ch!r}, expected one of '#', '.', 'G', 'S'")
            row.append(ch != "#")
            if ch == "G":
                if goal is not None:
                    raise ValueError(f"{where}, line {r + 1}, column {c + 1}: a second goal 'G'")
                goal = (r, c)
            elif ch == "S":
                starts.append((r, c))
        free.append(tuple(row))
    if goal is None:
        raise ValueError(f"{where}: no goal 'G'")
    if not starts:
        raise ValueError(f"{where}: no start 'S'")
    return BarrierLayout(tuple(free), goal, tuple(starts))


def load_layout(name: str) -> BarrierLayout:
    """Read ``layouts/<name>.txt`` shipped with ignota."""
    path = resources.files(__package__).joinpath("layouts", f"{name}.txt")
    return parse_layout(path.read_text(), where=f"layouts/{name}.txt")


def barrier_maze(
    layout: BarrierLayout,
    starts: tuple[tuple[int, int], ...] | None = None,
    success: float = 1.0,
    discount: float = 1.0,
    name: str = "barrier-maze",
    dtype: torch.dtype | None = None,
) -> TabularPOMDP:
    """The POMDP of a barrier maze (model in the module docstring).

    Parameters
    ----------
    layout : BarrierLayout
    starts : squares ``(row, col)`` of the initial belief, uniform (default: all ``S`` squares)
    success : probability that a move happens, else the agent stays
    discount : float
    """
    if not 0.0 < success <= 1.0:
        raise ValueError(f"success must lie in (0, 1], got {success}")
    dtype = dtype or DEFAULT_DTYPE
    cells = layout.cells()
    index = {cell: i for i, cell in enumerate(cells)}
    starts = layout.starts if starts is None else tuple(starts)
    for cell in starts:
        if cell not in index:
            raise ValueError(f"start {cell} is not a free square of the layout")
    n_s, n_a = len(cells), len(MOVES)
    codes = [layout.code(*cell) for cell in cells]
    distinct = sorted(set(codes))
    obs_index = {code: i for i, code in enumerate(distinct)}
    goal = index[layout.goal]

    T = torch.zeros(n_a, n_s, n_s, dtype=dtype)
    for a, (_, (dr, dc)) in enumerate(MOVES):
        for s, (r, c) in enumerate(cells):
            target = index.get((r + dr, c + dc), s)
            T[a, s, target] += success
            T[a, s, s] += 1.0 - success
    T[:, goal, :] = 0.0
    T[:, goal, goal] = 1.0
    Z = torch.zeros(n_s, len(distinct), dtype=dtype)
    for s, code in enumerate(codes):
        Z[s, obs_index[code]] = 1.0
    R = torch.full((n_a, n_s, n_s), -1.0, dtype=dtype)
    R[:, :, goal] = 1.0
    R[:, goal, :] = 0.0
    b0 = torch.zeros(n_s, dtype=dtype)
    for cell in starts:
        b0[index[cell]] += 1.0 / len(starts)
    terminal = torch.zeros(n_s, dtype=torch.bool)
    terminal[goal] = True
    return TabularPOMDP.from_arrays(
        T, Z, R, b0, discount,
        terminal=terminal,
        state_names=[f"r{r}c{c}" for r, c in cells],
        action_names=[m for m, _ in MOVES],
        observation_names=[format_code(code) for code in distinct],
        name=name,
    )


def format_code(code: int) -> str:
    """The bit string of a code in neighbour order N, NE, E, SE, S, SW, W, NW."""
    return "".join(str((code >> i) & 1) for i in range(8))
