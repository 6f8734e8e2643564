"""Atomic file writes: every result file, figure, checkpoint and cache entry in ignota is written
to a temporary file beside its destination and moved into place with ``os.replace``, so an
interrupted run never leaves a half-written file where a finished one is expected."""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "write_text_atomic"]


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "", make_parents: bool = False) -> Iterator[Path]:
    """Yield a temporary path in ``path``'s folder; when the block ends without an exception it
    replaces ``path``, otherwise it is removed. A missing folder is an ``OSError`` unless
    ``make_parents`` creates it.

    ``suffix`` ends the temporary name, for writers that choose a format by extension
    (``".png"`` for matplotlib, ``".npz"`` for numpy)."""
    path = Path(path)
    if make_parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | os.PathLike, text: str, make_parents: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_path(path, make_parents=make_parents) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)
