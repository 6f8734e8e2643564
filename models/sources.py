"""Resolve a SOURCE (a built-in world's name or a path to a ``.POMDP`` or ``.pomdpx`` file) to a model."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .pomdp import TabularPOMDP


def load_source(source: str, **world_options: Any) -> TabularPOMDP:
    """A built-in world by name (``ignota.models.worlds.WORLDS``) or a Cassandra file by path.

    Raises ``ValueError`` naming the source when it is neither."""
    from .worlds import WORLDS, make_world

    if source in WORLDS:
        return make_world(source, **world_options)
    path = Path(source)
    if path.exists():
        if path.is_dir():
            raise ValueError(f"{source} is a directory, expected a .POMDP file")
        if path.suffix.lower() == ".pomdpx" or _looks_like_xml(path):
            from .pomdpx import read_pomdpx

            return read_pomdpx(path)
        from .pomdp_file import read_pomdp

        return read_pomdp(path)
    raise ValueError(
        f"{source!r} is neither a built-in world ({', '.join(WORLDS)}) nor an existing file"
    )


def _looks_like_xml(path: Path) -> bool:
    """True when the file starts (after blanks) with ``<``: a POMDPX file whatever its name."""
    try:
        with open(path, "rb") as f:
            head = f.read(256)
    except OSError:
        return False
    return head.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(b"<")
