"""Cassandra's ``.POMDP`` text format: reader and writer.

The format (``../shared/reference/pomdp-file-format.html``, the ``pomdp-solve`` specification):
a preamble of ``discount:``, ``values: reward|cost``, ``states:``, ``actions:`` and
``observations:`` (each a count or a list of names, in any order), an optional ``start:``
(a probability vector, a state, ``uniform``, ``start include:`` or ``start exclude:`` a list of
states), then any number of ``T:``, ``O:`` and ``R:`` entries, each a single value, a row or a
whole matrix, with ``*`` wildcards, the mnemonics ``identity`` and ``uniform``, and later entries
overriding earlier ones. Everything not given is zero; ``#`` starts a comment.

Index order (see :mod:`ignota.models.pomdp`): ``T: a : s : s'``, ``O: a : s' : o`` (the
observation depends on the action and the state *reached*), ``R: a : s : s' : o``. The reward
keeps that full generality; it is stored with shape ``(A, S, 1, 1)`` (or ``(A, S, S, 1)``,
``(A, S, 1, O)``) when it does not depend on the next state or the observation.

What the format cannot say: terminal states and the first observation of an episode. Files get
no terminal states and a uniform ``initial_observation`` (so that the first observation carries
no information and V(b0) is the file's).

Leniencies, each found in a published file: ``discount:`` may be missing (``ejs4-7``; it
defaults to 1, the undiscounted finite-horizon reading those examples were written for);
``values: rewards`` / ``costs`` are accepted; a ``:`` may stand between a single entry's indices
and its value (``T: a : s : s' : 0.5``, POMDPFiles.jl's ``tiger.symbolic``); numbers may be
written ``.5``, ``1.``, ``1e-3`` or ``-0``.
"""

from __future__ import annotations

import itertools
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .atomic import write_text_atomic
from .limits import MemoryLimitError
from .pomdp import SPARSE_MIN_ENTRIES, POMDPError, TabularPOMDP, choose_sparse, sparse_tensor

__all__ = ["POMDPParseError", "parse_pomdp", "read_pomdp", "format_pomdp", "write_pomdp"]

_COMMENT = re.compile(r"#[^\n]*")
_TOKEN = re.compile(r"[^\s:]+|:")
_NUM = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_NUMBER = re.compile(_NUM)
_NUMBERS = re.compile(rf"(?:{_NUM} )*{_NUM}")
_INTEGER = re.compile(r"\d+")
_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_\-]*")  # pomdp-solve's lexer: what a writer may use

_PREAMBLE = ("discount", "values", "states", "actions", "observations")
_ENTRIES = ("T", "O", "R")
#: How far a probability row of a file may sum from one: files print six decimals, so a row
#: of n entries may be off by n * 5e-7 (``machine`` and ``aloha-10max`` are off by up to 4e-6).
FILE_TOLERANCE = 1e-5

#: Words a name written by :func:`format_pomdp` must avoid (pomdp-solve's reserved words).
RESERVED = frozenset(_PREAMBLE + _ENTRIES + (
    "start", "include", "exclude", "uniform", "identity", "reset", "reward", "cost"))


class POMDPParseError(ValueError):
    """A ``.POMDP`` file is malformed or describes an invalid model.

    Attributes ``filename``, ``line`` and ``column`` (1-based; ``None`` where no position
    applies) say where; ``message`` says what was expected. ``str(error)`` is one line,
    ``file.POMDP:12:5: expected ...``.
    """

    def __init__(self, message: str, filename: str = "<string>", line: int | None = None,
                 column: int | None = None):
        super().__init__(message, filename, line, column)
        self.message = message
        self.filename = filename
        self.line = line
        self.column = column

    def __str__(self) -> str:
        where = self.filename if self.line is None else f"{self.filename}:{self.line}:{self.column}"
        return f"{where}: {self.message}"


class _SparseTable:
    """A ``(A, S, N)`` probability table filled entry by entry as the parser does with a numpy
    array (``t[a] = matrix``, ``t[a, s] = row``, ``t[a, s, j] = p``, any index ``*``; later
    assignments override), holding only non-zero entries: one dict per written row. Used for
    large tables (:func:`ignota.models.pomdp.choose_sparse`'s size), so a file of a large sparse
    model never allocates the dense table; a bulk assignment's size is checked against the
    memory limit before it is made (``T: * uniform`` on many states is refused, not expanded)."""

    #: bytes an entry is counted at (a Python dict entry of an int and a float)
    ENTRY_BYTES = 100

    def __init__(self, shape: tuple[int, int, int], what: str):
        self.shape, self.what = shape, what
        self.rows: dict[tuple[int, int], dict[int, float]] = {}
        self.entries = 0

    def _indices(self, key, axis: int) -> range | list[int]:
        if isinstance(key, slice):
            return range(self.shape[axis])
        return [int(key)]

    def set_identity(self, action) -> None:
        """``t[action] = I`` without forming the ``(S, S)`` identity."""
        for a in self._indices(action, 0):
            for i in range(self.shape[1]):
                old = self.rows.get((a, i))
                self.entries += 1 - (len(old) if old else 0)
                self.rows[(a, i)] = {i: 1.0}

    def _grow(self, new: int) -> None:
        from .limits import check_memory

        if new <= 1 and self.entries % 65536:
            return
        check_memory(self.ENTRY_BYTES * (self.entries + new),
                     f"the {self.what} table {self.shape} held sparse ({self.entries + new} entries)")

    def __setitem__(self, key, value) -> None:
        key = key if isinstance(key, tuple) else (key,)
        key = key + (slice(None),) * (3 - len(key))
        actions, states = self._indices(key[0], 0), self._indices(key[1], 1)
        n = self.shape[2]
        value = np.asarray(value, dtype=float)
        if isinstance(key[2], slice):  # whole rows: value broadcast to (|actions|, |states|, N)
            if value.ndim == 2:  # a matrix per action (already read from the text)
                block = value
                per_row = lambda i: block[i]  # noqa: E731
                new = int(np.count_nonzero(block[list(states)]))
            else:  # one row for all (uniform): counted before anything is expanded
                row = np.broadcast_to(value, (n,))
                per_row = lambda i: row  # noqa: E731
                new = len(states) * int(np.count_nonzero(row))
            self._grow(len(actions) * new)
            for a in actions:
                for i in states:
                    old = self.rows.get((a, i))
                    self.entries -= len(old) if old else 0
                    r = per_row(i)
                    nz = np.flatnonzero(r)
                    self.rows[(a, i)] = dict(zip(nz.tolist(), r[nz].tolist()))
                    self.entries += len(nz)
            return
        j, p = int(key[2]), float(value)
        self._grow(len(actions) * len(states))
        for a in actions:
            for i in states:
                row = self.rows.setdefault((a, i), {})
                had = j in row
                if p != 0.0 or p != p:
                    row[j] = p
                    self.entries += 0 if had else 1
                elif had:
                    del row[j]
                    self.entries -= 1

    def coo(self) -> tuple[np.ndarray, np.ndarray]:
        """``(index (3, nnz), values)`` in row-major order."""
        keys = sorted(self.rows)
        idx, vals = [], []
        for a, i in keys:
            row = self.rows[(a, i)]
            for j in sorted(row):
                idx.append((a, i, j))
                vals.append(row[j])
        index = np.array(idx, dtype=np.int64).T.reshape(3, -1)
        return index, np.array(vals, dtype=float)

    def first_bad_row(self, tolerance: float) -> tuple[int, ...] | None:
        """:func:`_first_bad_row` over the rows held (rows never written sum to zero)."""
        for test in (lambda v: not np.isfinite(v), lambda v: v < 0):
            for (a, i) in sorted(self.rows):
                if any(test(v) for v in self.rows[(a, i)].values()):
                    return (a, i)
        for a in range(self.shape[0]):
            for i in range(self.shape[1]):
                if abs(sum(self.rows.get((a, i), {}).values()) - 1) > tolerance:
                    return (a, i)
        return None


class _Parser:
    """Recursive descent over a token list (``text.split()`` with ``:`` as its own token).

    Token positions are recovered only when an error is reported, so the fast path keeps just
    the strings.
    """

    def __init__(self, text: str, filename: str):
        self.filename = filename
        if "#" in text:
            text = _COMMENT.sub(lambda m: " " * len(m.group()), text)
        self.text = text
        self.tokens: list[str] = _TOKEN.findall(text)
        self.pos = 0
        self.n = len(self.tokens)
        self.lookup: dict[str, dict[str, int | slice]] = {}

    # ------------------------------------------------------------------ errors
    def location(self, index: int) -> tuple[int, int]:
        """1-based (line, column) of token ``index`` (the end of the text past the last)."""
        if index >= self.n:
            offset = len(self.text.rstrip())
        else:
            match = next(itertools.islice(_TOKEN.finditer(self.text), index, None))
            offset = match.start()
        line = self.text.count("\n", 0, offset) + 1
        column = offset - (self.text.rfind("\n", 0, offset) + 1) + 1
        return line, column

    def error(self, message: str, index: int | None = None) -> POMDPParseError:
        index = self.pos if index is None else index
        line, column = self.location(index)
        return POMDPParseError(message, self.filename, line, column)

    def found(self, index: int | None = None) -> str:
        index = self.pos if index is None else index
        return "the end of the file" if index >= self.n else repr(self.tokens[index])

    # ------------------------------------------------------------------ tokens
    def peek(self, offset: int = 0) -> str | None:
        i = self.pos + offset
        return self.tokens[i] if i < self.n else None

    def expect_colon(self, after: str) -> None:
        if self.peek() != ":":
            raise self.error(f"expected ':' after {after}, found {self.found()}")
        self.pos += 1

    def at_keyword(self, index: int | None = None) -> bool:
        """True when a preamble field, ``start`` or an entry begins at token ``index``."""
        i = self.pos if index is None else index
        if i >= self.n:
            return True
        tok = self.tokens[i]
        nxt = self.tokens[i + 1] if i + 1 < self.n else None
        if tok in _PREAMBLE or tok in _ENTRIES:
            return nxt == ":"
        return tok == "start" and nxt in (":", "include", "exclude")

    def number(self, what: str) -> float:
        tok = self.peek()
        if tok is None or not _NUMBER.fullmatch(tok):
            raise self.error(self._not_number(what, 1, 0))
        value = float(tok)
        if not math.isfinite(value):
            raise self.error(self._infinite(tok, what))
        self.pos += 1
        return value

    def numbers(self, count: int, what: str) -> np.ndarray:
        """Exactly ``count`` numbers, then something that is not a number."""
        start = self.pos
        chunk = self.tokens[start:start + count]
        if len(chunk) == count and _NUMBERS.fullmatch(" ".join(chunk)):
            self.pos += count
            nxt = self.peek()
            if nxt is not None and nxt[0] in "0123456789+-.":
                raise self.error(f"too many numbers for {what}: expected {count}")
            values = np.array(chunk, dtype=np.float64)
            bad = np.flatnonzero(~np.isfinite(values))
            if bad.size:  # e.g. 1e999: the position of the first one
                self.pos = start + int(bad[0])
                raise self.error(self._infinite(chunk[int(bad[0])], what))
            return values
        for k, tok in enumerate(chunk):
            if not _NUMBER.fullmatch(tok):
                self.pos = start + k
                raise self.error(self._not_number(what, count, k))
        self.pos = start + len(chunk)
        raise self.error(self._not_number(what, count, len(chunk)))

    @staticmethod
    def _infinite(tok: str, what: str) -> str:
        return f"{tok!r} is too large for a float64 (in {what}); every number must be finite"

    def _not_number(self, what: str, count: int, got: int) -> str:
        tok = self.peek()
        if tok is not None and tok[0] in "0123456789+-." and tok != ":":
            return f"{tok!r} is not a number (in {what})"
        expected = "a number" if count == 1 else f"{count} numbers"
        return f"expected {expected} for {what}, found {got} then {self.found()}"

    # ------------------------------------------------------------------ preamble
    def parse(self) -> dict:
        fields: dict[str, object] = {}
        field_pos: dict[str, int] = {}
        self.start_spec = None
        entries_started = False
        while self.pos < self.n:
            tok = self.tokens[self.pos]
            here = self.pos
            if tok in _PREAMBLE and self.peek(1) == ":":
                if entries_started:
                    raise self.error(f"{tok}: must come before the first T:, O: or R: entry")
                if tok in fields:
                    line, _ = self.location(field_pos[tok])
                    raise self.error(f"{tok}: given twice (first on line {line})")
                self.pos += 2
                fields[tok] = self.preamble_field(tok)
                field_pos[tok] = here
                if tok in ("states", "actions", "observations"):
                    self.define(tok, *fields[tok])
            elif tok == "start" and self.peek(1) in (":", "include", "exclude"):
                if entries_started:
                    raise self.error("start: must come before the first T:, O: or R: entry")
                if "states" not in fields:
                    raise self.error("start: needs states: to be defined first")
                if self.start_spec is not None:
                    raise self.error("start: given twice")
                self.start_spec = self.start(fields["states"])
            elif tok in _ENTRIES and self.peek(1) == ":":
                if not entries_started:
                    self.begin_entries(fields)
                    entries_started = True
                self.pos += 2
                try:
                    {"T": self.transition_entry, "O": self.observation_entry, "R": self.reward_entry}[tok](here)
                except MemoryLimitError as error:  # a large table's growth, refused: name the entry
                    raise self.error(str(error), here) from None
            else:
                raise self.error(self.bad_keyword())
        if not entries_started:
            self.begin_entries(fields)
        return fields

    def bad_keyword(self) -> str:
        return ("expected a preamble field (discount:, values:, states:, actions:, observations:), "
                f"start:, or a T:, O: or R: entry, found {self.found()}{self.suggestion()}")

    def suggestion(self) -> str:
        """A hint for an unknown word where a keyword was expected: the nearest form, or that
        the file looks like XML (a POMDPX file)."""
        import difflib

        tok = self.peek()
        if tok is None:
            return ""
        if tok.startswith("<"):
            return "; this looks like XML: a SARSOP POMDPX file is read when its name ends in .pomdpx"
        forms = {"discount": "discount:", "values": "values:", "states": "states:", "actions": "actions:",
                 "observations": "observations:", "start": "start:", "include": "start include:",
                 "exclude": "start exclude:", "T": "T:", "O": "O:", "R": "R:"}
        close = difflib.get_close_matches(tok.rstrip(":").lower(), [k.lower() for k in forms], n=1, cutoff=0.6)
        if close:
            return f"; did you mean {next(v for k, v in forms.items() if k.lower() == close[0])}?"
        return ""

    def preamble_field(self, name: str):
        if name == "discount":
            value = self.number("discount:")
            if not 0.0 <= value <= 1.0:
                raise self.error(f"discount must lie in [0, 1], found {value:g}", self.pos - 1)
            return value
        if name == "values":
            tok = self.peek()
            if tok in ("reward", "rewards", "cost", "costs"):
                self.pos += 1
                return tok.rstrip("s")
            raise self.error(f"expected 'reward' or 'cost' after values:, found {self.found()}")
        # states / actions / observations: a count or a list of names
        tok = self.peek()
        if tok is not None and _INTEGER.fullmatch(tok):
            count = int(tok)
            if count <= 0:
                raise self.error(f"{name}: needs a positive count, found {tok}")
            self.check_size(name, count)
            self.pos += 1
            return tuple(str(i) for i in range(count)), False
        names: list[str] = []
        index: dict[str, int] = {}
        while not self.at_keyword():
            tok = self.tokens[self.pos]
            if tok == ":" or tok == "*" or tok[0] in "0123456789+-.":
                what = "a count or a list of names" if not names else "a name"
                raise self.error(f"expected {what} after {name}: (names cannot begin with a digit), "
                                 f"found {tok!r}")
            if self.peek(1) == ":" and names:
                raise self.error(self.bad_keyword())
            if tok in index:
                raise self.error(f"{name}: name {tok!r} is listed twice")
            if tok in RESERVED:
                raise self.error(f"{name}: {tok!r} is a reserved word of the format and cannot be a name "
                                 f"(the reserved words are {', '.join(sorted(RESERVED))})")
            index[tok] = len(names)
            names.append(tok)
            self.pos += 1
        if not names:
            raise self.error(f"expected a count or a list of names after {name}:, found {self.found()}")
        return tuple(names), True

    def start(self, states) -> tuple:
        names, _ = states
        here = self.pos
        self.pos += 1
        mode = self.tokens[self.pos]
        if mode in ("include", "exclude"):
            self.pos += 1
            self.expect_colon(f"start {mode}")
            chosen: list[int] = []
            while not self.at_keyword():
                chosen.append(self.index(self.state_index, "state", f"start {mode}:", wildcard=False))
            if not chosen:
                raise self.error(f"expected a list of states after start {mode}:, found {self.found()}")
            return mode, chosen, here
        self.pos += 1  # the colon
        tok = self.peek()
        if tok == "uniform":
            self.pos += 1
            return "uniform", None, here
        if tok is not None and not self.at_keyword() and tok[0] not in "0123456789+-.":
            first = self.index(self.state_index, "state", "start:", wildcard=False)
            # "start: s1 s2 ..." (a list of state names) means uniform over them, as
            # "start include: s1 s2" does (docs/deviations.md)
            chosen = [first]
            while self.pos < self.n and not self.at_keyword() and self.tokens[self.pos] in self.state_index:
                chosen.append(self.index(self.state_index, "state", "start:", wildcard=False))
            if len(chosen) > 1:
                return "include", chosen, here
            return "state", first, here
        run = self.pos
        while run < self.n and self.tokens[run][0] in "0123456789+-." and self.tokens[run] != ":":
            run += 1
        # "start: 5" names state 5; with one state, "start: 0" does too ("start: 1" is its vector)
        if run - self.pos == 1 and _INTEGER.fullmatch(tok) and (len(names) > 1 or tok == "0"):
            return "state", self.index(self.state_index, "state", "start:", wildcard=False), here
        return "vector", self.numbers(len(names), "start: (one probability per state)"), here

    def check_size(self, field: str, count: int) -> None:
        """Refuse, before allocating, sizes whose tables would be over the memory limit
        (:mod:`ignota.models.limits`): the dense float64 T (A*S*S) and O (A*S*O) unless they
        are held sparse (over ``SPARSE_MIN_ENTRIES``: :class:`_SparseTable`), R (A*S), the
        initial observation (S*O) and belief, and about 100 bytes per state, action and
        observation name. Sizes not yet declared count as one."""
        from .limits import check_memory

        sizes = {"states": getattr(self, "S", 1), "actions": getattr(self, "A", 1),
                 "observations": getattr(self, "O", 1)}
        sizes[field] = count
        S, A, O = sizes["states"], sizes["actions"], sizes["observations"]
        # tables over SPARSE_MIN_ENTRIES are held sparse while parsing (_SparseTable checks
        # its own growth); the (A, S) entry sources are dense
        t_entries = A * S * S if A * S * S <= SPARSE_MIN_ENTRIES else 0
        o_entries = A * S * O if A * S * O <= SPARSE_MIN_ENTRIES else 0
        estimate = 8 * (t_entries + o_entries + 3 * A * S + S * O + S) + 100 * (S + A + O)
        known = {"states": hasattr(self, "S") or field == "states", "actions": hasattr(self, "A") or field == "actions",
                 "observations": hasattr(self, "O") or field == "observations"}
        sizes_text = ", ".join(f"{sizes[k]} {k}" for k in sizes if known[k])
        unknown = [k for k in sizes if not known[k]]
        note = f"; {' and '.join(unknown)} not yet declared, counted as 1" if unknown else ""
        try:
            check_memory(estimate, f"a model with {sizes_text} (dense float64 tables{note})")
        except ValueError as error:
            raise self.error(str(error), self.pos) from None

    def begin_entries(self, fields: dict) -> None:
        for name in ("states", "actions", "observations"):
            if name not in fields:
                raise self.error(f"missing preamble field {name}: (it must come before "
                                 f"start: and the T:, O: and R: entries)")
        fields.setdefault("discount", 1.0)
        fields.setdefault("values", "reward")
        S, A, O = self.S, self.A, self.O
        self.check_size("states", S)  # named lists were not checked as they were read
        # large tables are held sparse while parsing (never the dense table)
        self.T = _SparseTable((A, S, S), "T") if A * S * S > SPARSE_MIN_ENTRIES else np.zeros((A, S, S))
        self.Z = _SparseTable((A, S, O), "O") if A * S * O > SPARSE_MIN_ENTRIES else np.zeros((A, S, O))
        self.R = np.zeros((A, S, 1, 1))
        self.t_source = np.full((A, S), -1, dtype=np.int64)
        self.o_source = np.full((A, S), -1, dtype=np.int64)

    def define(self, field: str, names: tuple[str, ...], named: bool) -> None:
        """Record the names (or numbers) of ``states``, ``actions`` or ``observations``."""
        short = {"states": "state", "actions": "action", "observations": "obs"}[field]
        setattr(self, f"{short}_names", names)
        setattr(self, f"{short}_named", named)
        setattr(self, f"{short}_index", {n: i for i, n in enumerate(names)} if named else {})
        setattr(self, {"states": "S", "actions": "A", "observations": "O"}[field], len(names))
        lookup: dict[str, int | slice] = {str(i): i for i in range(len(names))}
        if named:
            lookup.update((n, i) for i, n in enumerate(names))
        lookup["*"] = slice(None)
        self.lookup[{"states": "state", "actions": "action", "observations": "observation"}[field]] = lookup

    # ------------------------------------------------------------------ entries
    def index(self, names: dict, kind: str, where: str, wildcard: bool = True):
        """One index: ``*`` (a slice), a number or a name."""
        tok = self.tokens[self.pos] if self.pos < self.n else None
        fast = self.lookup[kind].get(tok)  # names, "0".."n-1" and "*"
        if fast is not None and (wildcard or tok != "*"):
            self.pos += 1
            return fast
        size = {"state": self.S, "action": self.A, "observation": self.O}[kind]
        if tok == "*" and wildcard:
            self.pos += 1
            return slice(None)
        if tok is None or tok == ":" or self.at_keyword():
            raise self.error(f"expected {'*, ' if wildcard else ''}a {kind} name or number in {where}, "
                             f"found {self.found()}")
        if _INTEGER.fullmatch(tok):
            i = int(tok)
            if i >= size:
                raise self.error(f"{kind} {i} is out of range in {where}: there are {size} {kind}s (0..{size - 1})")
            self.pos += 1
            return i
        if tok in names:
            self.pos += 1
            return names[tok]
        known = list(names)
        listing = ", ".join(known[:12]) + (", ..." if len(known) > 12 else "")
        hint = f"; the {kind}s are {listing}" if known else f"; the {kind}s are numbered 0..{size - 1}"
        raise self.error(f"unknown {kind} {tok!r} in {where}{hint}")

    def optional_colon(self) -> None:
        if self.peek() == ":":
            self.pos += 1

    def transition_entry(self, here: int) -> None:
        S = self.S
        a = self.index(self.action_index, "action", "T:")
        if self.peek() != ":":
            what = f"the T: {self.tokens[here + 2]} matrix ({S}x{S})"
            tok = self.peek()
            if tok == "identity":
                self.pos += 1
                if isinstance(self.T, _SparseTable):
                    self.T.set_identity(a)
                else:
                    self.T[a] = np.eye(S)
            elif tok == "uniform":
                self.pos += 1
                self.T[a] = 1.0 / S
            else:
                self.T[a] = self.numbers(S * S, what).reshape(S, S)
            self.t_source[a] = here
            return
        self.pos += 1
        s = self.index(self.state_index, "state", "T:")
        if self.peek() != ":":
            what = f"a T: row ({S} next-state probabilities)"
            if self.peek() == "uniform":
                self.pos += 1
                self.T[a, s] = 1.0 / S
            else:
                self.T[a, s] = self.numbers(S, what)
            self.t_source[a, s] = here
            return
        self.pos += 1
        s2 = self.index(self.state_index, "state", "T:")
        self.optional_colon()
        self.T[a, s, s2] = self.number("a T: entry")
        self.t_source[a, s] = here

    def observation_entry(self, here: int) -> None:
        S, O = self.S, self.O
        a = self.index(self.action_index, "action", "O:")
        if self.peek() != ":":
            what = f"the O: {self.tokens[here + 2]} matrix ({S}x{O})"
            tok = self.peek()
            if tok == "uniform":
                self.pos += 1
                self.Z[a] = 1.0 / O
            elif tok == "identity":
                if S != O:
                    raise self.error(f"O: identity needs as many observations as states, got S={S}, O={O}")
                self.pos += 1
                if isinstance(self.Z, _SparseTable):
                    self.Z.set_identity(a)
                else:
                    self.Z[a] = np.eye(S)
            else:
                self.Z[a] = self.numbers(S * O, what).reshape(S, O)
            self.o_source[a] = here
            return
        self.pos += 1
        s2 = self.index(self.state_index, "state", "O:")
        if self.peek() != ":":
            if self.peek() == "uniform":
                self.pos += 1
                self.Z[a, s2] = 1.0 / O
            else:
                self.Z[a, s2] = self.numbers(O, f"an O: row ({O} observation probabilities)")
            self.o_source[a, s2] = here
            return
        self.pos += 1
        o = self.index(self.obs_index, "observation", "O:")
        self.optional_colon()
        self.Z[a, s2, o] = self.number("an O: entry")
        self.o_source[a, s2] = here

    def _expand_reward(self, next_state: bool, observation: bool) -> None:
        if (next_state and self.R.shape[2] == 1) or (observation and self.R.shape[3] == 1):
            from .limits import check_memory

            shape = (self.A, self.S, self.S if next_state else self.R.shape[2], self.O if observation else self.R.shape[3])
            try:
                check_memory(8 * math.prod(shape), f"an R: entry depending on the next state or observation "
                                                       f"(reward table {'x'.join(map(str, shape))} in float64)")
            except ValueError as error:
                raise self.error(str(error), self.pos - 1) from None
        if next_state and self.R.shape[2] == 1:
            self.R = np.repeat(self.R, self.S, axis=2)
        if observation and self.R.shape[3] == 1:
            self.R = np.repeat(self.R, self.O, axis=3)

    def reward_entry(self, here: int) -> None:
        S, O = self.S, self.O
        a = self.index(self.action_index, "action", "R:")
        self.expect_colon("the action of an R: entry (R: <action> : <start-state> ...)")
        s = self.index(self.state_index, "state", "R:")
        if self.peek() != ":":
            values = self.numbers(S * O, f"an R: matrix ({S} next states x {O} observations)")
            self._expand_reward(True, True)
            self.R[a, s] = values.reshape(S, O)
            return
        self.pos += 1
        s2 = self.index(self.state_index, "state", "R:")
        if self.peek() != ":":
            values = self.numbers(O, f"an R: row ({O} observations)")
            self._expand_reward(not isinstance(s2, slice), True)
            self.R[a, s, s2] = values
            return
        self.pos += 1
        o = self.index(self.obs_index, "observation", "R:")
        self.optional_colon()
        value = self.number("an R: entry")
        self._expand_reward(not isinstance(s2, slice), not isinstance(o, slice))
        self.R[a, s, s2, o] = value

    # ------------------------------------------------------------------ result
    def initial_belief(self) -> np.ndarray:
        S = self.S
        if self.start_spec is None:
            return np.full(S, 1.0 / S)
        mode, value, _ = self.start_spec
        if mode == "uniform":
            return np.full(S, 1.0 / S)
        if mode == "vector":
            return value
        b = np.zeros(S)
        if mode == "state":
            b[value] = 1.0
            return b
        mask = np.zeros(S, dtype=bool)
        mask[value] = True
        if mode == "exclude":
            mask = ~mask
            if not mask.any():
                raise POMDPParseError("start exclude: excludes every state", self.filename,
                                      *self.location(self.start_spec[2]))
        b[mask] = 1.0 / mask.sum()
        return b


def _compact_reward(r: np.ndarray) -> np.ndarray:
    """Drop the next-state and observation axes (to size 1) where R does not vary along them."""
    if r.shape[3] > 1 and (r == r[:, :, :, :1]).all():
        r = np.ascontiguousarray(r[:, :, :, :1])
    if r.shape[2] > 1 and (r == r[:, :, :1, :]).all():
        r = np.ascontiguousarray(r[:, :, :1, :])
    return r


def parse_pomdp(text: str, filename: str = "<string>", *, dtype: torch.dtype = torch.float64,
                device: torch.device | str | None = None, name: str | None = None,
                tolerance: float = FILE_TOLERANCE) -> TabularPOMDP:
    """Parse the text of a Cassandra ``.POMDP`` file into a :class:`TabularPOMDP`.

    Parameters
    ----------
    text : str, the file's contents
    filename : str, used in error messages (and, by :func:`read_pomdp`, for the model's name)
    dtype, device : the tensors' floating type (float64 keeps the file's numbers exactly) and device
    name : the model's name (default: ``filename`` without directory and extension)
    tolerance : how far a probability row's sum may be from one (default :data:`FILE_TOLERANCE`:
        published files print six decimals, and rows of ``machine`` and ``aloha-10max`` sum to
        1 +- 4e-6); the numbers are kept as written, and the model keeps this tolerance

    Raises
    ------
    POMDPParseError
        naming the file, line and column and what was expected; for a model that parses but
        does not validate (a row not summing to one), the validator's message with the file
        name and, where one entry set the row, that entry's position.
    """
    if not isinstance(text, str):
        raise TypeError(f"parse_pomdp expects the file's text as str, got {type(text).__name__}")
    if text.startswith("\ufeff"):  # a UTF-8 byte-order mark, as some editors write
        text = text[1:]
    parser = _Parser(text, filename)
    fields = parser.parse()
    reward = _compact_reward(parser.R)
    if fields["values"] == "cost":
        reward = -reward
    b0 = parser.initial_belief()
    if name is None:
        base = os.path.basename(filename)
        name = base.rsplit(".", 1)[0] if "." in base.lstrip(".") else base
    as_tensor = lambda x: torch.as_tensor(x, dtype=dtype, device=device)  # noqa: E731

    def table(x: np.ndarray | _SparseTable) -> torch.Tensor:
        # large and sparse tables are kept sparse (TabularPOMDP's sparse form; the planners then
        # never form the (A, O, S, S) belief-MDP tensors)
        if isinstance(x, _SparseTable):
            index, values = x.coo()
            if not choose_sparse(math.prod(x.shape), values.shape[0]):
                from .limits import check_memory

                check_memory(8 * math.prod(x.shape), f"the dense {x.what} table {x.shape}")
                dense = np.zeros(x.shape)
                dense[tuple(index)] = values
                return as_tensor(dense)
            return torch.sparse_coo_tensor(torch.from_numpy(index), as_tensor(values), x.shape,
                                           check_invariants=True).coalesce()
        t = as_tensor(x)
        return sparse_tensor(t) if choose_sparse(x.size, int(np.count_nonzero(x))) else t

    kwargs = dict(
        transition=table(parser.T),
        observation=table(parser.Z),
        reward=as_tensor(reward),
        initial_belief=as_tensor(b0),
        discount=fields["discount"],
        state_names=parser.state_names if parser.state_named else None,
        action_names=parser.action_names if parser.action_named else None,
        observation_names=parser.obs_names if parser.obs_named else None,
        name=name,
        tolerance=tolerance,
    )
    try:
        return TabularPOMDP(**kwargs)
    except POMDPError as error:
        raise _locate_invalid(parser, error, tolerance) from None


def _first_bad_row(table: np.ndarray | _SparseTable, tolerance: float) -> tuple[int, ...] | None:
    """The row the validator names first: non-finite, then negative, then a wrong sum."""
    if isinstance(table, _SparseTable):
        return table.first_bad_row(tolerance)
    for bad in (~np.isfinite(table), table < 0):
        if bad.any():
            return tuple(int(i) for i in np.argwhere(bad)[0][:-1])
    wrong = np.abs(table.sum(-1) - 1) > tolerance
    if wrong.any():
        return tuple(int(i) for i in np.argwhere(wrong)[0]) if wrong.ndim else ()
    return None


def _locate_invalid(parser: _Parser, error: POMDPError, tolerance: float) -> POMDPParseError:
    """The validator's message, with the file and the entry that set the offending row."""
    message = str(error)
    where = None
    if message.startswith("T["):
        row, source, kind = _first_bad_row(parser.T, tolerance), parser.t_source, "T:"
    elif message.startswith("O["):
        row, source, kind = _first_bad_row(parser.Z, tolerance), parser.o_source, "O:"
    elif message.startswith("b0[") and parser.start_spec is not None:
        row, source, kind = (), None, "start:"
        where = parser.start_spec[2]
    else:
        row = None
    if row is not None and source is not None:
        index = int(source[row])
        if index >= 0:
            where = index
        else:
            message += f" (no {kind} entry sets this row)"
    if where is None:
        return POMDPParseError(message, parser.filename)
    line, column = parser.location(where)
    return POMDPParseError(f"{message} (set by the {kind} entry here)", parser.filename, line, column)


def read_pomdp(path: str | os.PathLike, **options: Any) -> TabularPOMDP:
    """Read a ``.POMDP`` file; the model's name is the file's stem (``tiger.95.POMDP`` -> ``tiger.95``).

    ``options`` go to :func:`parse_pomdp` (``dtype``, ``device``, ``name``)."""
    path = Path(path)
    from .limits import check_memory

    try:  # the text and its token list take about 12 bytes per byte of file
        size = os.path.getsize(path)
    except OSError:
        size = 0
    check_memory(12 * size, f"{path} ({size} bytes of text)")
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        text = f.read()
    options.setdefault("name", path.stem)
    return parse_pomdp(text, filename=str(path), **options)


# --------------------------------------------------------------------------- writer
def _fmt(x: float) -> str:
    """Shortest text that reads back to the same double, with a digit on both sides of the point."""
    s = repr(float(x))
    if "e" in s:
        mantissa, exponent = s.split("e")
        if "." not in mantissa:
            s = f"{mantissa}.0e{exponent}"
    return s


def _row(values) -> str:
    return " ".join(map(_fmt, values))


def _check_names(names, what: str) -> None:
    for n in names:
        if not _NAME.fullmatch(n) or n in RESERVED:
            raise ValueError(
                f"{what} name {n!r} cannot be written in a .POMDP file (names start with a letter, "
                f"hold only letters, digits, '_' and '-', and avoid the reserved words); "
                f"pass names=False to write counts instead")



def inexpressible_parts(pomdp: TabularPOMDP, format_name: str, allow_lossy: bool, by_name: bool = True) -> list[str]:
    """What a Cassandra-style file (``.POMDP``, POMDPX) cannot hold of ``pomdp``: terminal states
    (named, or by index with ``by_name=False``) and a non-uniform ``initial_observation``. With
    ``allow_lossy`` False and something lost, a ``ValueError`` naming ``format_name``."""
    S, O = pomdp.num_states, pomdp.num_observations
    lost = []
    if bool(pomdp.terminal.any()):
        terminal = torch.nonzero(pomdp.terminal).flatten().tolist()
        lost.append(f"terminal states {[pomdp.state_names[i] for i in terminal] if by_name else terminal}")
    observation = pomdp.initial_observation.to("cpu", torch.float64)
    if not torch.equal(observation, torch.full((S, O), 1.0 / O, dtype=torch.float64)):
        lost.append("the initial observation distribution")
    if lost and not allow_lossy:
        raise ValueError(f"{format_name} cannot express {' and '.join(lost)} of {pomdp.name!r}; pass allow_lossy=True "
                         f"to write the model without them")
    return lost

def dense_for_writing(pomdp: TabularPOMDP) -> TabularPOMDP:
    """``pomdp`` with dense tables (the writers print every entry of a row or matrix): a sparse
    model is densified after a size check (:func:`ignota.models.limits.check_memory`)."""
    if not pomdp.is_sparse:
        return pomdp
    from .limits import check_memory

    a, s, o = pomdp.num_actions, pomdp.num_states, pomdp.num_observations
    check_memory(8 * (a * s * s + a * s * o), f"writing {pomdp.name!r} ({s} states, {a} actions, {o} observations) "
                                               f"as dense tables")
    return pomdp.to_dense()


def format_pomdp(pomdp: TabularPOMDP, *, names: bool = True, allow_lossy: bool = False) -> str:
    """The text of a ``.POMDP`` file describing ``pomdp`` exactly (``repr``-exact numbers).

    :func:`parse_pomdp` of the result gives back the same tensors, names and discount (the
    reward in its compact shape). Sparse tables (under a fifth non-zero) are written as single
    entries, dense ones as matrices.

    Parameters
    ----------
    names : bool, write the state, action and observation names (else counts)
    allow_lossy : bool, write a model with terminal states or a non-uniform
        ``initial_observation``, which the format cannot express (they are dropped, and a
        comment says so); without it such a model raises ``ValueError``.
    """
    S, A, O = pomdp.num_states, pomdp.num_actions, pomdp.num_observations
    cpu = dense_for_writing(pomdp.to("cpu", torch.float64))
    lost = inexpressible_parts(cpu, "the .POMDP format", allow_lossy)
    if names:
        _check_names(pomdp.state_names, "state")
        _check_names(pomdp.action_names, "action")
        _check_names(pomdp.observation_names, "observation")
    out: list[str] = [f"# {pomdp.name}: written by ignota (Cassandra's .POMDP format)"]
    for item in lost:
        out.append(f"# not expressible in this format and dropped: {item}")
    out.append(f"discount: {_fmt(pomdp.discount)}")
    out.append("values: reward")
    out.append("states: " + (" ".join(pomdp.state_names) if names else str(S)))
    out.append("actions: " + (" ".join(pomdp.action_names) if names else str(A)))
    out.append("observations: " + (" ".join(pomdp.observation_names) if names else str(O)))
    out.append("start: " + _row(cpu.initial_belief.tolist()))
    out.append("")
    _write_table(out, "T", cpu.transition.numpy(), S)
    _write_table(out, "O", cpu.observation.numpy(), O)
    r = cpu.reward.numpy()
    r = np.broadcast_to(r, (A, S) + r.shape[2:])
    if r.shape[2] == 1 and r.shape[3] == 1:
        for a in range(A):
            for s in range(S):
                if r[a, s, 0, 0] != 0 or math.copysign(1.0, r[a, s, 0, 0]) < 0:
                    out.append(f"R: {a} : {s} : * : * {_fmt(r[a, s, 0, 0])}")
    elif r.shape[3] == 1:
        for a, s, s2 in zip(*np.nonzero((r[..., 0] != 0) | np.signbit(r[..., 0]))):
            out.append(f"R: {a} : {s} : {s2} : * {_fmt(r[a, s, s2, 0])}")
    elif r.shape[2] == 1:
        for a in range(A):
            for s in range(S):
                out.append(f"R: {a} : {s} : * {_row(r[a, s, 0])}")
    else:
        for a in range(A):
            for s in range(S):
                out.append(f"R: {a} : {s}")
                out.extend(_row(r[a, s, s2]) for s2 in range(S))
    out.append("")
    return "\n".join(out)


def _write_table(out: list[str], key: str, table: np.ndarray, columns: int) -> None:
    """``T:`` or ``O:``: per action a matrix, or single entries when sparse."""
    for a in range(table.shape[0]):
        m = table[a]
        nonzero = (m != 0) | np.signbit(m)
        if nonzero.sum() * 5 < m.size:
            out.extend(f"{key}: {a} : {i} : {j} {_fmt(m[i, j])}" for i, j in zip(*np.nonzero(nonzero)))
        else:
            out.append(f"{key}: {a}")
            out.extend(_row(m[i]) for i in range(m.shape[0]))


def write_pomdp(pomdp: TabularPOMDP, path: str | os.PathLike, **options: Any) -> Path:
    """Write :func:`format_pomdp` of ``pomdp`` to ``path`` atomically (a temporary file, then
    ``os.replace``); ``options`` go to :func:`format_pomdp`. Returns the path."""
    return write_text_atomic(path, format_pomdp(pomdp, **options))
