"""Figures without pyplot: ``matplotlib.figure.Figure`` objects drawn and saved directly, so that
writing a report's PNGs never changes the backend of a notebook or script that imported us."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from matplotlib.figure import Figure

if TYPE_CHECKING:
    from matplotlib.axes import Axes

from ignota.models.atomic import atomic_path

__all__ = ["new_figure", "save_figure", "draw_walls"]


def new_figure(figsize: tuple[float, float] = (6.4, 4.0), nrows: int = 1, ncols: int = 1,
               **kwargs: Any) -> tuple[Figure, Any]:
    """A ``(figure, axes)`` pair like ``pyplot.subplots``, with no global figure manager."""
    fig = Figure(figsize=figsize)
    axes = fig.subplots(nrows, ncols, **kwargs)
    return fig, axes


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Save ``fig`` as PNG at ``path`` atomically (a temporary file, then ``os.replace``)."""
    with atomic_path(path, suffix=".png", make_parents=True) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
    return Path(path)


def draw_walls(ax: Axes, walls: dict[int, tuple[bool, bool, bool, bool]], size: int, color: str = "k",
               lw: float = 2.5) -> int:
    """Draw a grid maze's walls over an ``imshow`` of its ``size x size`` squares (square ``k``,
    numbered from 1 row by row, is centred at column ``(k - 1) % size``, row ``(k - 1) // size``);
    ``walls[k]`` says whether walls bound it to the north, east, south and west."""
    from matplotlib.collections import LineCollection

    segments = []
    for square, (north, east, south, west) in walls.items():
        r, c = divmod(square - 1, size)
        top, bottom, left, right = r - 0.5, r + 0.5, c - 0.5, c + 0.5
        if north:
            segments.append([(left, top), (right, top)])
        if south:
            segments.append([(left, bottom), (right, bottom)])
        if west:
            segments.append([(left, top), (left, bottom)])
        if east:
            segments.append([(right, top), (right, bottom)])
    ax.add_collection(LineCollection(segments, colors=color, linewidths=lw, capstyle="round", zorder=4))
    ax.set_xlim(-0.5, size - 0.5)
    ax.set_ylim(size - 0.5, -0.5)
    return len(segments)
