"""Reader for SARSOP's POMDPX format (XML, factored), into the same :class:`TabularPOMDP`.

A POMDPX file declares state variables (each a pair ``vnamePrev``/``vnameCurr`` with a list of
values), observation variables, one action variable and reward variables, then conditional
probability tables: ``InitialStateBelief`` (``P(x_0)``), ``StateTransitionFunction``
(``P(x_1 | action, x_0)``), ``ObsFunction`` (``P(o | action, x_1)``) and ``RewardFunction``
(``R(action, x_0[, x_1, o])``, summed over the functions given). Each table is a list of
``<Entry>``: an ``<Instance>`` with one token per parent and then the child (rewards have no
child), each a value's name, ``*`` (every value, the numbers repeated) or ``-`` (every value,
one number each, in row-major order over the ``-`` positions), and a ``<ProbTable>`` (or
``<ValueTable>``) of numbers, ``identity`` or ``uniform``. Later entries override earlier ones,
as in SARSOP.

The flat state is the product of the state variables in the order declared (the first varies
slowest), named by their values joined with ``_`` (one variable: its value names); the flat
observation likewise. Small models are built dense (the product of the tables over the whole
frame). Where the dense ``A x S x S`` transition would be large (over
:data:`ignota.models.pomdp.SPARSE_MIN_ENTRIES` entries) the product is formed sparsely, one
child variable at a time over the non-zero entries so far (never the dense table), and kept
sparse when it is sparse (:func:`ignota.models.pomdp.choose_sparse`); the observation likewise.
RockSample[7,8] (12,800 product states, 17 GB dense) reads as a sparse model with 166,400
transition non-zeros. Every allocation's size is checked against the memory limit
(:mod:`ignota.models.limits`) before it is made.

Hostile input: the XML is parsed with :mod:`xml.etree.ElementTree` only after the text has
been checked to hold no ``<!DOCTYPE`` or ``<!ENTITY`` declaration (so no entity expansion, no
external entities), the file's size is capped, and every count and product of counts is checked
before it is allocated. Errors are :class:`POMDPXError` (a ``ValueError``) naming the file and
the table.
"""

from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .limits import check_memory
from .pomdp import SPARSE_MIN_ENTRIES, TabularPOMDP

__all__ = ["POMDPXError", "read_pomdpx", "parse_pomdpx"]

#: Largest file read (bytes): RockSample[7,8] is 130 kB; a POMDPX file of a model that fits in
#: memory densely is far below this.
MAX_FILE_BYTES = 256 * 2**20

_DECLARATION = re.compile(rb"<!\s*(DOCTYPE|ENTITY)", re.IGNORECASE)


class POMDPXError(ValueError):
    """A POMDPX file is malformed or describes an inconsistent model."""


@dataclass
class _Var:
    name: str
    values: list[str]

    @property
    def size(self) -> int:
        return len(self.values)


def read_pomdpx(path: str | os.PathLike, dtype: torch.dtype = torch.float64) -> TabularPOMDP:
    """Read a POMDPX file into a :class:`TabularPOMDP` (see the module docstring)."""
    path = Path(path)
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise POMDPXError(f"{path}: {size} bytes, over the {MAX_FILE_BYTES} bytes a POMDPX file may have")
    with open(path, "rb") as f:
        data = f.read(MAX_FILE_BYTES + 1)
    return parse_pomdpx(data, name=path.stem, source=str(path), dtype=dtype)


def parse_pomdpx(data: bytes | str, name: str = "pomdpx", source: str = "<string>",
                 dtype: torch.dtype = torch.float64) -> TabularPOMDP:
    """Parse POMDPX text (bytes or str); ``source`` names it in error messages."""
    raw = data.encode("utf-8") if isinstance(data, str) else data
    if _DECLARATION.search(raw):
        raise POMDPXError(f"{source}: DOCTYPE and ENTITY declarations are refused (no entity expansion)")
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as error:
        raise POMDPXError(f"{source}: not well-formed XML: {error}") from None
    return _Reader(root, source, name, dtype).model()


class _Reader:
    def __init__(self, root: ET.Element, source: str, name: str, dtype: torch.dtype):
        self.source, self.name, self.dtype = source, name, dtype
        if root.tag != "pomdpx":
            raise self.error(f"the root element is <{root.tag}>, expected <pomdpx>")
        self.root = root
        variables = self.one(root, "Variable")
        self.states: list[tuple[_Var, _Var]] = []  # (previous, current)
        self.observations: list[_Var] = []
        self.action: _Var | None = None
        self.rewards: list[str] = []
        self.domain: dict[str, _Var] = {}
        for element in variables:
            if element.tag == "StateVar":
                prev, curr = element.get("vnamePrev"), element.get("vnameCurr")
                if not prev or not curr:
                    raise self.error("a <StateVar> needs vnamePrev and vnameCurr")
                values = self.values(element, prev, "s")
                pair = (self.declare(prev, values), self.declare(curr, values))
                self.states.append(pair)
            elif element.tag == "ObsVar":
                self.observations.append(self.declare(self.vname(element), self.values(element, self.vname(element), "o")))
            elif element.tag == "ActionVar":
                if self.action is not None:
                    raise self.error("more than one <ActionVar> (only one action variable is supported)")
                self.action = self.declare(self.vname(element), self.values(element, self.vname(element), "a"))
            elif element.tag == "RewardVar":
                self.rewards.append(self.vname(element))
            else:
                raise self.error(f"unknown element <{element.tag}> in <Variable>")
        if not self.states:
            raise self.error("no <StateVar> declared")
        if self.action is None:
            raise self.error("no <ActionVar> declared")
        if not self.observations:
            raise self.error("no <ObsVar> declared")
        self.prev_names = [p.name for p, _ in self.states]
        self.curr_names = [c.name for _, c in self.states]
        self.dims = [p.size for p, _ in self.states]
        self.obs_dims = [o.size for o in self.observations]
        self.n_s = math.prod(self.dims)
        self.n_a = self.action.size
        self.n_o = math.prod(self.obs_dims)
        self.item = torch.finfo(dtype).bits // 8
        # the rows (action, state) the sparse products start from, before any allocation
        check_memory(24 * self.n_a * self.n_s, f"{source}: states={self.n_s}, actions={self.n_a} "
                                               f"(the rows of a sparse model)")

    def check_dense(self, what: str, entries: int) -> None:
        """Refuse (one line) a dense table of ``entries`` entries over the memory limit; the
        product that builds it holds about three such arrays at once."""
        check_memory(3 * self.item * entries, f"{self.source}: states={self.n_s}, actions={self.n_a}, "
                                              f"observations={self.n_o} (a dense {what} in float{8 * self.item})")

    # ------------------------------------------------------------------ helpers
    def error(self, message: str) -> POMDPXError:
        return POMDPXError(f"{self.source}: {message}")

    def one(self, parent: ET.Element, tag: str) -> ET.Element:
        found = parent.findall(tag)
        if len(found) != 1:
            raise self.error(f"expected one <{tag}> in <{parent.tag}>, found {len(found)}")
        return found[0]

    def vname(self, element: ET.Element) -> str:
        name = element.get("vname")
        if not name:
            raise self.error(f"a <{element.tag}> needs a vname")
        return name

    def values(self, element: ET.Element, name: str, prefix: str) -> list[str]:
        """The value names of a variable: its ``<ValueEnum>``, or for ``<NumValues>n</NumValues>``
        the names SARSOP gives them, ``prefix`` followed by 0..n-1 (``s`` for state variables,
        ``a`` for the action variable, ``o`` for observation variables)."""
        enum = element.find("ValueEnum")
        if enum is not None:
            values = (enum.text or "").split()
        else:
            count = element.find("NumValues")
            if count is None:
                raise self.error(f"variable {name!r} has neither <ValueEnum> nor <NumValues>")
            try:
                n = int((count.text or "").strip())
            except ValueError:
                raise self.error(f"variable {name!r}: <NumValues> must be an integer, got {count.text!r}") from None
            if not 0 < n <= 10**7:
                raise self.error(f"variable {name!r}: <NumValues> must lie in 1..10^7, got {n}")
            values = [f"{prefix}{i}" for i in range(n)]
        if not values:
            raise self.error(f"variable {name!r} has no values")
        if len(set(values)) != len(values):
            raise self.error(f"variable {name!r} repeats a value name")
        return values

    def declare(self, name: str, values: list[str]) -> _Var:
        if name in self.domain:
            raise self.error(f"variable {name!r} declared twice")
        var = _Var(name, values)
        self.domain[name] = var
        return var

    @staticmethod
    def numbers(text: str) -> list[str]:
        return (text or "").split()

    # ------------------------------------------------------------------ tables
    def table(self, element: ET.Element, where: str, *, child: bool) -> tuple[list[str], np.ndarray]:
        """A ``<CondProb>`` (``child``) or ``<Func>`` as ``(variables, array)``: the array's axes
        are the parents and then the child (for a CondProb), in the file's order."""
        var = self.one(element, "Var").text
        var = (var or "").strip()
        parents_text = (self.one(element, "Parent").text or "").split()
        parents = [] if parents_text == ["null"] else parents_text
        axes = parents + ([var] if child else [])
        for v in axes:
            if v not in self.domain:
                raise self.error(f"{where}: unknown variable {v!r} (declared: {', '.join(self.domain)})")
        if not child and var not in self.rewards:
            raise self.error(f"{where}: {var!r} is not a declared <RewardVar>")
        shape = tuple(self.domain[v].size for v in axes)
        check_memory(8 * math.prod(shape), f"{where}: a table over {', '.join(axes)} (model: states={self.n_s}, "
                                           f"actions={self.n_a}, observations={self.n_o})")
        table = np.zeros(shape)
        parameter = self.one(element, "Parameter")
        kind = parameter.get("type", "TBL").strip()
        if kind != "TBL":
            raise self.error(f"{where}: only Parameter type TBL is supported, got {kind!r}")
        entries = parameter.findall("Entry")
        if not entries:
            raise self.error(f"{where}: no <Entry>")
        for k, entry in enumerate(entries, 1):
            self.entry(entry, axes, table, f"{where}, entry {k}", child)
        return axes, table

    def entry(self, entry: ET.Element, axes: list[str], table: np.ndarray, where: str, child: bool) -> None:
        instance = (self.one(entry, "Instance").text or "").split()
        if len(instance) != len(axes) and not (len(axes) == 0 and instance == ["-"]):
            raise self.error(f"{where}: <Instance> has {len(instance)} tokens, expected {len(axes)} "
                             f"({' '.join(axes) or 'none'})")
        if not axes:
            instance = []
        index: list = []
        dash: list[int] = []
        star: list[int] = []
        for position, (token, axis) in enumerate(zip(instance, axes)):
            var = self.domain[axis]
            if token == "-":
                index.append(slice(None))
                dash.append(position)
            elif token == "*":
                index.append(slice(None))
                star.append(position)
            else:
                try:
                    index.append(var.values.index(token))
                except ValueError:
                    raise self.error(f"{where}: {token!r} is not a value of {axis!r} "
                                     f"({' '.join(var.values[:10])}{' ...' if var.size > 10 else ''})") from None
        tag = "ProbTable" if child else "ValueTable"
        values_el = entry.find(tag)
        if values_el is None:
            raise self.error(f"{where}: missing <{tag}>")
        text = (values_el.text or "").strip()
        sliced = sorted(dash + star)
        if text == "identity":
            if len(dash) != 2 or table.shape[dash[0]] != table.shape[dash[1]]:
                raise self.error(f"{where}: identity needs exactly two '-' positions of equal size")
            block = np.eye(table.shape[dash[0]])
            shape = [table.shape[p] if p in dash else 1 for p in sliced]
            table[tuple(index)] = block.reshape(shape)
            return
        if text == "uniform":
            if not child:
                raise self.error(f"{where}: uniform is for probability tables")
            table[tuple(index)] = 1.0 / table.shape[-1]
            return
        try:
            numbers = np.array([float(x) for x in text.split()])
        except ValueError:
            raise self.error(f"{where}: <{tag}> must hold numbers, identity or uniform, got {text[:40]!r}") from None
        if not np.all(np.isfinite(numbers)):
            raise self.error(f"{where}: <{tag}> holds a non-finite number")
        expected = math.prod(table.shape[p] for p in dash)
        if numbers.size == 1 and expected != 1:
            table[tuple(index)] = numbers[0]
            return
        if numbers.size != expected:
            raise self.error(f"{where}: <{tag}> has {numbers.size} numbers, expected {expected} "
                             f"(one per combination of the '-' positions) or 1")
        shape = [table.shape[p] if p in dash else 1 for p in sliced]
        table[tuple(index)] = numbers.reshape(shape) if sliced else numbers.reshape(())

    def tables(self, section: str, *, child: bool, required: bool = True) -> list[tuple[list[str], np.ndarray]]:
        found = self.root.findall(section)
        if len(found) > 1:
            raise self.error(f"<{section}> given {len(found)} times")
        if not found:
            if required:
                raise self.error(f"missing <{section}>")
            return []
        tag = "CondProb" if child else "Func"
        out = []
        for k, element in enumerate(found[0].findall(tag), 1):
            var = (element.findtext("Var") or "").strip()
            out.append(self.table(element, f"<{section}> {tag} {k} ({var})", child=child))
        return out

    # ------------------------------------------------------------------ flat model
    def expand(self, axes: list[str], table: np.ndarray, frame: list[str]) -> np.ndarray:
        """``table`` (axes named ``axes``) as an array broadcastable over ``frame``."""
        for v in axes:
            if v not in frame:
                raise self.error(f"variable {v!r} cannot appear here (allowed: {', '.join(frame)})")
        order = sorted(range(len(axes)), key=lambda i: frame.index(axes[i]))
        moved = np.transpose(table, order) if axes else table
        shape = [self.domain[v].size if v in axes else 1 for v in frame]
        return moved.reshape(shape)

    def product(self, section: str, children: list[str], parents_frame: list[str]) -> np.ndarray:
        """The product of a section's CondProbs over the frame ``parents_frame + children``; every
        child must have exactly one table."""
        frame = parents_frame + children
        tables = self.tables(section, child=True)
        seen = [axes[-1] for axes, _ in tables]
        for c in children:
            if seen.count(c) != 1:
                raise self.error(f"<{section}> must give one CondProb for {c!r}, found {seen.count(c)}")
        extra = [c for c in seen if c not in children]
        if extra:
            raise self.error(f"<{section}> has a CondProb for {extra[0]!r}, expected only {', '.join(children)}")
        out = np.ones([self.domain[v].size for v in frame])
        for axes, table in tables:
            out = out * self.expand(axes, table, frame)
        return out

    def sparse_product(self, section: str, children: list[str], parents_frame: list[str]) -> tuple[np.ndarray, ...]:
        """The product of a section's CondProbs as COO arrays ``(rows, columns, values)``: rows
        flat over ``parents_frame``, columns flat over ``children`` (first variable slowest), only
        the non-zero entries. Built one child at a time over the entries so far, so the dense
        product is never formed; every child's table may only have parents in ``parents_frame``."""
        tables = self.tables(section, child=True)
        by_child = {}
        for axes, table in tables:
            by_child.setdefault(axes[-1], []).append((axes, table))
        for c in children:
            if len(by_child.get(c, [])) != 1:
                raise self.error(f"<{section}> must give one CondProb for {c!r}, found {len(by_child.get(c, []))}")
        extra = [c for c in by_child if c not in children]
        if extra:
            raise self.error(f"<{section}> has a CondProb for {extra[0]!r}, expected only {', '.join(children)}")
        sizes = [self.domain[v].size for v in parents_frame]
        strides = [math.prod(sizes[k + 1:]) for k in range(len(sizes))]
        n_rows = math.prod(sizes)
        rows = np.arange(n_rows, dtype=np.int64)
        cols = np.zeros(n_rows, dtype=np.int64)
        vals = np.ones(n_rows)
        for c in children:
            (axes, table), = by_child[c]
            parents = axes[:-1]
            for v in parents:
                if v not in parents_frame:
                    raise self.error(f"<{section}> CondProb for {c!r}: parent {v!r} is not supported here "
                                     f"(allowed: {', '.join(parents_frame)})")
            k = table.shape[-1]
            # the table row of each entry: the parents' values decoded from the entry's row
            index = np.zeros(rows.shape[0], dtype=np.int64)
            for v in parents:
                j = parents_frame.index(v)
                index = index * sizes[j] + (rows // strides[j]) % sizes[j]
            # the table's own non-zeros by table row (CSR), so that only the entries that come
            # out are ever allocated (a dense (entries, k) block was 11 GiB on RockSample[11,11])
            flat = table.reshape(-1, k)
            nz_row, nz_value = np.nonzero(flat)
            nz_prob = flat[nz_row, nz_value]
            counts = np.bincount(nz_row, minlength=flat.shape[0])
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            per_entry = counts[index]
            total = int(per_entry.sum())
            check_memory(8 * 5 * total, f"{self.source}: <{section}> product over "
                                        f"{rows.shape[0]} entries x {k} values of {c!r} ({total} non-zeros)")
            entry = np.repeat(np.arange(rows.shape[0]), per_entry)
            # position of each output among its entry's outputs, then in the table's non-zeros
            first = np.cumsum(per_entry) - per_entry
            position = starts[index[entry]] + (np.arange(total) - first[entry])
            rows, cols = rows[entry], cols[entry] * k + nz_value[position]
            vals = vals[entry] * nz_prob[position]
        return rows, cols, vals

    def conditional(self, section: str, children: list[str], n_children: int) -> torch.Tensor:
        """``P(children | action, parents)`` as ``(A, S, n_children)``: dense when small, else by
        :meth:`sparse_product`, kept sparse when sparse (:func:`choose_sparse`)."""
        from .pomdp import choose_sparse

        a_name = self.action.name
        parents = [a_name] + (self.prev_names if section == "StateTransitionFunction" else self.curr_names)
        shape = (self.n_a, self.n_s, n_children)
        entries = math.prod(shape)
        if entries <= SPARSE_MIN_ENTRIES:
            self.check_dense("table", entries)
            dense = self.product(section, children, parents).reshape(shape)
            return torch.as_tensor(dense, dtype=self.dtype)
        rows, cols, vals = self.sparse_product(section, children, parents)
        if not choose_sparse(entries, rows.shape[0]):
            self.check_dense("table", entries)
            dense = torch.zeros(shape, dtype=self.dtype)
            dense.view(-1, n_children)[torch.from_numpy(rows), torch.from_numpy(cols)] = torch.as_tensor(vals, dtype=self.dtype)
            return dense
        index = torch.from_numpy(np.stack([rows // self.n_s, rows % self.n_s, cols]))
        return torch.sparse_coo_tensor(index, torch.as_tensor(vals, dtype=self.dtype), shape,
                                       check_invariants=True).coalesce()

    def model(self) -> TabularPOMDP:
        a_name = self.action.name
        discount_text = self.root.findtext("Discount")
        if discount_text is None:
            raise self.error("missing <Discount>")
        try:
            discount = float(discount_text.strip())
        except ValueError:
            raise self.error(f"<Discount> must be a number, got {discount_text.strip()[:40]!r}") from None
        if not 0.0 <= discount <= 1.0:
            raise self.error(f"<Discount> must lie in [0, 1], got {discount}")
        n_a, n_s, n_o = self.n_a, self.n_s, self.n_o
        self.check_dense("initial belief", n_s)
        b0 = self.product("InitialStateBelief", self.prev_names, []).reshape(n_s)
        t = self.conditional("StateTransitionFunction", self.curr_names, n_s)
        obs_names = [o.name for o in self.observations]
        z = self.conditional("ObsFunction", obs_names, n_o)
        funcs = self.tables("RewardFunction", child=False, required=False)
        frame = [a_name] + self.prev_names + self.curr_names + obs_names
        uses_next = any(v in self.curr_names for axes, _ in funcs for v in axes)
        uses_obs = any(v in obs_names for axes, _ in funcs for v in axes)
        shape = (n_a, n_s, n_s if uses_next or uses_obs else 1, n_o if uses_obs else 1)
        check_memory(8 * math.prod(shape), f"{self.source}: the reward table {shape}")
        reward = np.zeros(shape)
        n_x = len(self.prev_names)
        groups = [(0, 1), (1, 1 + n_x), (1 + n_x, 1 + 2 * n_x), (1 + 2 * n_x, len(frame))]
        for axes, table in funcs:
            full = self.expand(axes, table, frame)  # broadcastable over the frame
            target, flat = [], []
            for lo, hi in groups:  # a group of variables is used (expand it all) or not (all 1)
                used = any(full.shape[k] != 1 for k in range(lo, hi))
                sizes = [self.domain[frame[k]].size if used else 1 for k in range(lo, hi)]
                target += sizes
                flat.append(math.prod(sizes))
            reward = reward + np.broadcast_to(full, target).reshape(flat)
        names = self.state_names()
        obs = self.flat_names(self.observations)
        try:
            return TabularPOMDP(t, z,
                                torch.as_tensor(reward, dtype=self.dtype), torch.as_tensor(b0, dtype=self.dtype),
                                discount, state_names=names, action_names=list(self.action.values),
                                observation_names=obs, name=self.name)
        except ValueError as error:
            raise self.error(str(error)) from None

    def state_names(self) -> list[str]:
        return self.flat_names([p for p, _ in self.states])

    @staticmethod
    def flat_names(variables: list[_Var]) -> list[str]:
        if len(variables) == 1:
            return list(variables[0].values)
        names = [""]
        for var in variables:
            names = [f"{n}_{v}" if n else v for n in names for v in var.values]
        return names
