"""A size guard: estimate the bytes of what is about to be allocated, and refuse with one line
before allocating when the estimate is over a limit.

The limit is :data:`DEFAULT_MAX_MEMORY` (8 GiB) unless raised by :func:`set_max_memory` (the
command line's ``--max-memory``) or the environment variable ``IGNOTA_MAX_MEMORY`` (which worker
processes inherit). Sizes are written as bytes or with a unit: ``512M``, ``16G``, ``16GiB``, ``1T``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

    from .pomdp import TabularPOMDP

__all__ = ["DEFAULT_MAX_MEMORY", "MemoryLimitError", "belief_mdp_bytes", "belief_mdp_nonzeros", "check_memory",
           "check_planner_memory", "format_bytes", "max_memory", "memory_limit", "parse_size", "set_max_memory"]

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
def memory_limit(limit: int | str) -> Iterator[None]:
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


# --------------------------------------------------------------------------- planners
def belief_mdp_bytes(num_states: int, num_actions: int, num_observations: int, itemsize: int = 8,
                     nonzeros: int | None = None, transition_nonzeros: int | None = None) -> int:
    """Bytes of the belief-state MDP the planners build (``policies/belief_mdp.py``).

    Dense (``nonzeros`` None): the ``(A, O, S, S)`` tensor ``T[a, s, s'] O[a, s', o]`` is kept in
    three layouts (``dynamics``, ``successor_matrix``, ``backup_matrix``) and the einsum that
    forms it leaves one more copy while they are built, so the peak is ``4 A O S^2`` entries, plus
    ``A S^2`` for the live transition. Sparse (``nonzeros`` or ``transition_nonzeros`` given):
    ``T * O`` is never formed; the live transition's ``transition_nonzeros`` entries (``A S^2``
    when not given) are held as a torch COO tensor (a value and three int64 indices each) and
    two scipy CSR matrices (a value and an int32 index each, and a row pointer per row), with
    about 40 bytes an entry of temporaries while they are built; the observation factor
    ``(A, O, S)`` (and a dense copy of the observation while it is built) and the reward are
    dense. ``nonzeros`` (of ``T * O``) only marks the sparse form."""
    s, a, o = int(num_states), int(num_actions), int(num_observations)
    if nonzeros is None and transition_nonzeros is None:
        return itemsize * (4 * a * o * s * s + a * s * s)
    t = a * s * s if transition_nonzeros is None else int(transition_nonzeros)
    return (t * (itemsize + 24) + 2 * t * (itemsize + 4) + 8 * (a * s + 1) + 40 * t
            + itemsize * (2 * a * o * s + 2 * a * s + s))


def _column_counts(t):
    """Per (batch, column) non-zero counts of a 3-D tensor (dense or sparse): shape (A, S')."""
    import torch

    if t.layout == torch.strided:
        return (t != 0).sum(1)
    coo = (t if t.layout == torch.sparse_coo else t.to_sparse_coo()).coalesce()
    idx = coo.indices()[:, coo.values() != 0]
    a, _, n = t.shape
    return torch.bincount(idx[0] * n + idx[2], minlength=a * n).reshape(a, n)


def _row_counts(t):
    """Per (batch, row) non-zero counts of a 3-D tensor (dense or sparse): shape (A, S')."""
    import torch

    if t.layout == torch.strided:
        return (t != 0).sum(2)
    coo = (t if t.layout == torch.sparse_coo else t.to_sparse_coo()).coalesce()
    idx = coo.indices()[:, coo.values() != 0]
    a, n, _ = t.shape
    return torch.bincount(idx[0] * n + idx[1], minlength=a * n).reshape(a, n)


def belief_mdp_nonzeros(transition: torch.Tensor, observation: torch.Tensor) -> int:
    """Non-zeros of ``T[a, s, s'] O[a, s', o]`` (shape ``(A, O, S, S)``) without forming it:
    ``sum_{a, s'} #{s : T[a, s, s'] != 0} * #{o : O[a, s', o] != 0}``. ``transition`` ``(A, S, S)``
    and ``observation`` ``(A, S, O)`` may be dense or sparse (COO or CSR) tensors."""
    return int((_column_counts(transition) * _row_counts(observation)).sum())


def check_planner_memory(pomdp: TabularPOMDP, sparse: bool | None = None, limit: int | None = None) -> int:
    """Refuse (:class:`MemoryLimitError`, one line naming the sizes and the estimate) a POMDP
    whose belief-state MDP (:func:`belief_mdp_bytes`) is over the limit; returns the estimate.

    ``pomdp`` needs only ``num_states``, ``num_actions``, ``num_observations``, ``dtype``,
    ``transition`` and ``observation``; nothing of size ``A O S^2`` is allocated. ``sparse``
    says whether the planner will store the model sparse; by default, when ``transition`` or
    ``observation`` is a sparse tensor (then the non-zeros are counted)."""
    import torch

    s, a, o = int(pomdp.num_states), int(pomdp.num_actions), int(pomdp.num_observations)
    itemsize = torch.empty((), dtype=pomdp.dtype).element_size()
    if sparse is None:
        sparse = any(getattr(t, "layout", torch.strided) != torch.strided
                     for t in (pomdp.transition, pomdp.observation))
    dtype = str(pomdp.dtype).replace("torch.", "")
    sizes = f"{s} states, {a} actions, {o} observations"
    if sparse:
        nnz_t = int((_column_counts(pomdp.transition)).sum())
        estimate = belief_mdp_bytes(s, a, o, itemsize, nonzeros=nnz_t, transition_nonzeros=nnz_t)
        what = (f"planning on {sizes} (the belief-state MDP, sparse: {nnz_t} non-zeros of T and a dense "
                f"(A, O, S) = ({a}, {o}, {s}) observation factor in {dtype})")
    else:
        estimate = belief_mdp_bytes(s, a, o, itemsize)
        what = (f"planning on {sizes} (the belief-state MDP: dense (A, O, S, S) = ({a}, {o}, {s}, {s}) "
                f"tensors in {dtype}, 4 copies while built)")
    check_memory(estimate, what, limit)
    return estimate
