"""A size guard: estimate the bytes of what is about to be allocated, and refuse with one line
before allocating when the estimate is over a limit.

The limit is :data:`DEFAULT_MAX_MEMORY` (8 GiB) unless raised by :func:`set_max_memory` (the
command line's ``--max-memory``) or the environment variable ``IGNOTA_MAX_MEMORY`` (which worker
processes inherit). Sizes are written as bytes or with a unit: ``512M``, ``16G``, ``16GiB``, ``1T``.
"""

from __future__ import annotations

import os
import re
from contextlib import contextmanager

__all__ = ["DEFAULT_MAX_MEMORY", "MemoryLimitError", "check_memory", "format_bytes", "max_memory",
           "memory_limit", "parse_size", "set_max_memory"]

#: The default limit on one estimated allocation, in bytes.
DEFAULT_MAX_MEMORY = 8 * 2**30
ENV = "IGNOTA_MAX_MEMORY"

_UNITS = {"": 1, "B": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
_SIZE = re.compile(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([KMGT]?)(?:I?B)?\s*", re.IGNORECASE)
_limit: int | None = None


class MemoryLimitError(ValueError):
    """An allocation was refused because its estimate is over the limit (a user error: the input
    is too large, or ``--max-memory`` too small)."""


def parse_size(text: str) -> int:
    """Bytes from ``"8G"``, ``"8GiB"``, ``"512m"``, ``"1.5T"`` or a plain number of bytes."""
    match = _SIZE.fullmatch(str(text))
    if not match:
        raise ValueError(f"expected a size such as 8G, 512M or 1073741824, got {text!r}")
    value = float(match.group(1)) * _UNITS[match.group(2).upper()]
    if value < 1:
        raise ValueError(f"a memory limit must be at least one byte, got {text!r}")
    return int(value)


def set_max_memory(limit: int | str | None) -> None:
    """Set the limit (bytes or a size string) for this process and the processes it starts;
    None restores the default."""
    global _limit
    if limit is None:
        _limit = None
        os.environ.pop(ENV, None)
        return
    _limit = parse_size(limit) if isinstance(limit, str) else int(limit)
    os.environ[ENV] = str(_limit)


@contextmanager
def memory_limit(limit: int | str):
    """:func:`set_max_memory` for the block only; the previous limit (and environment) after it."""
    global _limit
    saved = (_limit, os.environ.get(ENV))
    set_max_memory(limit)
    try:
        yield
    finally:
        _limit = saved[0]
        if saved[1] is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = saved[1]


def max_memory() -> int:
    """The limit in bytes now in force."""
    if _limit is not None:
        return _limit
    env = os.environ.get(ENV)
    if env:
        try:
            return parse_size(env)
        except ValueError:
            pass
    return DEFAULT_MAX_MEMORY


def format_bytes(n: float) -> str:
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} bytes"


def check_memory(estimate: float, what: str, limit: int | None = None) -> None:
    """Raise :class:`MemoryLimitError` when ``estimate`` bytes exceed the limit; ``what`` names
    the sizes that give the estimate ("states=5000, actions=1000: T and O in float64")."""
    limit = max_memory() if limit is None else limit
    if estimate > limit:
        raise MemoryLimitError(f"{what} needs about {format_bytes(estimate)}, over the memory limit of "
                               f"{format_bytes(limit)} (raise it with --max-memory, e.g. --max-memory "
                               f"{max(1, int(-(-estimate // 2**30)))}G, if the machine has the memory)")
