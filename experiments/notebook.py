"""What every notebook in ``notebooks/`` shares: the scale it runs at, a markdown table and a figure
display that work whatever the matplotlib backend.

``scale = notebook_scale()`` reads ``IGNOTA_NOTEBOOK_SCALE`` (``tiny`` for the tests, ``quick`` by
default, ``paper`` for the thesis' sizes) and sets the notebooks' numerics (float64, one thread).
IPython is imported only when a table or figure is shown, so this module imports anywhere.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["SCALES", "notebook_scale", "markdown_table", "table", "show"]

SCALES = ("tiny", "quick", "paper")


def notebook_scale(default: str = "quick") -> str:
    """The scale named by ``IGNOTA_NOTEBOOK_SCALE`` (``default`` if unset); also sets float64 as
    torch's default dtype and one torch thread, as every notebook runs."""
    import torch

    scale = os.environ.get("IGNOTA_NOTEBOOK_SCALE", default)
    if scale not in SCALES:
        raise ValueError(f"IGNOTA_NOTEBOOK_SCALE must be one of {', '.join(SCALES)}, got {scale!r}")
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    return scale


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]], digits: int = 4) -> str:
    """A markdown table: floats to ``digits`` significant digits, ``|`` escaped in cells."""
    def fmt(x) -> str:
        return (f"{x:.{digits}g}" if isinstance(x, float) else str(x)).replace("|", "\\|")

    lines = ["| " + " | ".join(str(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)


def table(header: Sequence[str], rows: Iterable[Sequence[Any]], digits: int = 4) -> None:
    """Show a small markdown table in the notebook (no pandas needed)."""
    from IPython.display import Markdown, display

    display(Markdown(markdown_table(header, rows, digits)))


def show(fig: Figure, dpi: int = 90) -> None:
    """Display a figure as PNG whatever the matplotlib backend, then close it."""
    import matplotlib.pyplot as plt
    from IPython.display import Image, display

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    display(Image(buffer.getvalue()))
