"""Figures without pyplot: ``matplotlib.figure.Figure`` objects drawn and saved directly, so that
writing a report's PNGs never changes the backend of a notebook or script that imported us."""

from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure

from ignota.models.atomic import atomic_path

__all__ = ["new_figure", "save_figure"]


def new_figure(figsize: tuple[float, float] = (6.4, 4.0), nrows: int = 1, ncols: int = 1, **kwargs):
    """A ``(figure, axes)`` pair like ``pyplot.subplots``, with no global figure manager."""
    fig = Figure(figsize=figsize)
    axes = fig.subplots(nrows, ncols, **kwargs)
    return fig, axes


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Save ``fig`` as PNG at ``path`` atomically (a temporary file, then ``os.replace``)."""
    with atomic_path(path, suffix=".png", make_parents=True) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
    return Path(path)
