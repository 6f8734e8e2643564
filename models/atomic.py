"""Atomic file writes: every result file, figure, checkpoint and cache entry in ignota is written
to a temporary file beside its destination and moved into place with ``os.replace``, so an
interrupted run never leaves a half-written file where a finished one is expected.

The temporary file has a fresh random name and is created with ``O_EXCL`` (``tempfile.mkstemp``),
so a link planted where a temporary file might go is never followed. A destination that is a
symbolic link is written through to the file it points at (the link stays a link); a destination
that exists and is not a regular file (a device such as ``/dev/stdout``, a FIFO, a socket, a
folder) is refused with a ``ValueError`` rather than replaced.

JSON written by ignota is strict (no ``NaN`` or ``Infinity``, which are not JSON): :func:`dumps_strict`
writes a non-finite number as ``null`` and warns once on stderr, naming where each one was.
"""

from __future__ import annotations

import json
import math
import os
import stat
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

__all__ = ["STDOUT", "atomic_path", "dumps_strict", "finite_or_null", "resolve_target", "write_text_atomic",
           "write_output"]

#: The ``--out`` value that means standard output, where a command writes a single file.
STDOUT = "-"


def resolve_target(path: str | os.PathLike) -> Path:
    """The file a write to ``path`` should replace: ``path`` with symbolic links followed.

    Raises ``ValueError`` when the target exists and is not a regular file (a device, FIFO,
    socket or folder), naming what it is. A dangling link resolves to the path it names."""
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    try:
        mode = os.stat(target).st_mode
    except FileNotFoundError:
        return target
    except OSError:
        return target  # unreadable: let the write itself report it
    if not stat.S_ISREG(mode):
        kind = ("a directory" if stat.S_ISDIR(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                else "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a regular file")
        shown = str(path) if target == path else f"{path} (-> {target})"
        hint = f"; use '{STDOUT}' for standard output" if kind in ("a device", "a FIFO") else ""
        raise ValueError(f"cannot write {shown}: it is {kind}, not a regular file{hint}")
    return target


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "", make_parents: bool = False) -> Iterator[Path]:
    """Yield a temporary path in ``path``'s folder; when the block ends without an exception it
    replaces ``path``, otherwise it is removed. A missing folder is an ``OSError`` unless
    ``make_parents`` creates it; a ``path`` that is not a regular file is a ``ValueError`` (see
    :func:`resolve_target`); a symbolic link is written through.

    ``suffix`` ends the temporary name, for writers that choose a format by extension
    (``".png"`` for matplotlib, ``".npz"`` for numpy)."""
    path = resolve_target(path)
    if make_parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)  # a replaced file keeps its permissions
    except OSError:
        mode = 0o644
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | os.PathLike, text: str, make_parents: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path (as given)."""
    with atomic_path(path, make_parents=make_parents) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_output(path: str | os.PathLike, text: str, make_parents: bool = False) -> Path | None:
    """Write ``text`` to ``path`` atomically, or to standard output when ``path`` is ``"-"``
    (then returns None)."""
    if str(path) == STDOUT:
        sys.stdout.write(text)
        sys.stdout.flush()
        return None
    return write_text_atomic(path, text, make_parents=make_parents)


def finite_or_null(obj: Any, bad: list[str] | None = None, where: str = "",
                   default: Callable[[Any], Any] | None = None) -> Any:
    """A copy of ``obj`` (dicts, lists and tuples, at any depth) with every non-finite float
    (``nan``, ``inf``, ``-inf``) replaced by ``None``; each one's path (``"upper=nan"``,
    ``"result.trace[2]=inf"``) is appended to ``bad``. ``default`` (as for :func:`json.dumps`)
    first converts what JSON cannot hold (numpy scalars and arrays, tensors), so their values are
    checked too."""
    bad = [] if bad is None else bad
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        bad.append(f"{where or '(top)'}={obj}")
        return None
    if obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, dict):
        return {k: finite_or_null(v, bad, f"{where}.{k}" if where else str(k), default) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v, bad, f"{where}[{i}]", default) for i, v in enumerate(obj)]
    if default is not None:
        return finite_or_null(default(obj), bad, where, default)
    return obj  # json.dumps reports it


def dumps_strict(obj: Any, what: str = "the JSON output", default: Callable[[Any], Any] | None = None,
                 **kwargs: Any) -> str:
    """``json.dumps(obj, allow_nan=False, default=default, **kwargs)``, with non-finite numbers
    written as ``null``: then one warning on stderr names ``what`` (the file) and where the
    values were (the first five)."""
    try:
        return json.dumps(obj, allow_nan=False, default=default, **kwargs)
    except ValueError:
        pass
    bad: list[str] = []
    text = json.dumps(finite_or_null(obj, bad, "", default), allow_nan=False, default=default, **kwargs)
    if bad:
        shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        print(f"ignota: warning: non-finite values written as null in {what}: {shown}", file=sys.stderr)
    return text
