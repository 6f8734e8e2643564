"""Heuristic search value iteration (Smith and Simmons 2004, 2005; thesis 2.6.4).

HSVI keeps two bounds on the optimal value function and refines them along trials from ``b0``:

- the **lower bound** is a set of alpha vectors (:class:`AlphaVectors`), started from the blind
  policies ("always do a": ``alpha_a = R_a + gamma T_a alpha_a``) and refined by point-based
  alpha-vector backups at the beliefs a trial visits (the backup of thesis eq. 2.35-2.37 taken
  only at one belief, so no linear program is needed);
- the **upper bound** is a set of belief points with values, interpolated by the sawtooth rule
  (Hauskrecht 2000: ``U(b) = c . b + min_i phi_i(b) (v_i - c . b_i)``,
  ``phi_i(b) = min_{s: b_i(s) > 0} b(s) / b_i(s)``, with ``c`` the corner values), started from
  the fast informed bound (FIB, Hauskrecht 2000) over the MDP values of
  :func:`ignota.policies.value_iteration.value_iteration`, and refined by Bellman backups at the
  beliefs a trial visits.

A trial descends from ``b0``: the action with the highest upper-bound Q-value, then the
observation with the highest weighted excess uncertainty ``P(o | b, a) excess(SE(b, a, o), t+1)``
(eq. 2.38), ``excess(b, t) = (U(b) - L(b)) - eps gamma^{-t}`` (eq. 2.39), until the excess is
not positive; the bounds are then backed up along the path in reverse. The run ends when
``U(b0) - L(b0) <= gap`` or at the time limit; both bounds, the trace of bounds against time,
and the lower-bound policy are available at any point.

HSVI2 refinements (Smith and Simmons 2005) used here: the trial precision is
``eps = max(gap, zeta (U(b0) - L(b0)))`` with ``zeta = 0.5`` (a trial only has to shrink the
current gap, so early trials stay shallow); the lower bound is pruned to the vectors that are
best at some visited belief, and upper points that no longer improve on the others are dropped;
before each pruning the lower bound is backed up at the last 400 visited beliefs in one batch
(:meth:`HSVI.sweep`). Bound evaluations are batched over the ``A x O`` successors of a belief, in
numpy on CPU copies of the model (a trial node is a few tiny products, where torch's
per-operation overhead dominated: see :class:`HSVI`); on large batches the sawtooth only
visits the points whose support lies inside the query's (the others contribute nothing), which
is what makes it cheap on the sparse beliefs of navigation problems. By default the sawtooth
runs in a compiled kernel over each point's support instead (the same values), trial beliefs
are cached with the upper bound at their successors, and trials have no fixed depth cap (see
:class:`HSVI`'s ``cache``, ``compiled`` and ``max_depth``, and docs/deviations.md). On large
models (``sparse_beliefs``) trial beliefs are kept as their support and values, and every
product of a trial node runs over supports only. A backup at a corner belief ``e_s`` lowers the
corner value ``c(s)`` (so that the improvements of many corners add up), and a trial goes on
from its next belief with the entries below 1e-10 of the largest dropped (docs/deviations.md).
"""

from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch
from numba import njit
from threadpoolctl import threadpool_limits
from torch import Tensor

from ignota.models import TabularPOMDP

from .alpha_vectors import AlphaVectors
from .belief_mdp import BeliefMDP, live_belief

__all__ = ["HSVI", "HSVIResult", "hsvi", "blind_lower_bound", "fast_informed_bound", "SawtoothUpperBound"]

log = logging.getLogger(__name__)


#: smallest belief entry inverted exactly by the sawtooth (see :meth:`SawtoothUpperBound.add`)
_TINY = 1e-300


def _numpy(t: Tensor) -> np.ndarray:
    """A CPU numpy copy (or view, on CPU) of ``t``."""
    return t.detach().cpu().numpy()


@njit(cache=True, nogil=True)
def _sawtooth_kernel(b: np.ndarray, start: np.ndarray, length: np.ndarray, index: np.ndarray,
                     inverse: np.ndarray, delta: np.ndarray, first: int, last: int,
                     skip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``min(0, min_{first <= i < last} phi_i(b_m) delta_i)`` for each row of ``b`` ``(M, S)``, with
    point ``i``'s support ``index[start[i]:start[i] + length[i]]`` and its inverse entries
    ``inverse[...]``. The same products and minima as the dense sum of
    :meth:`SawtoothUpperBound.evaluate`, in another order: a point is left as soon as its running
    ``phi * delta`` is no lower than the best so far (``phi`` only falls along the support, and
    ``delta <= 0``), and a zero entry of the query inside its support ends it at once. Row ``m``
    leaves out point ``skip[m]`` (``-1``: none). Returns the values and the minimising points
    (``-1`` where none is below 0)."""
    out = np.zeros(b.shape[0], b.dtype)
    arg = np.full(b.shape[0], -1, np.int64)
    for m in range(b.shape[0]):
        best = 0.0
        for i in range(first, last):
            d = delta[i]
            if d >= 0.0 or i == skip[m]:
                continue
            phi = np.inf
            for j in range(start[i], start[i] + length[i]):
                v = b[m, index[j]] * inverse[j]
                if v < phi:
                    phi = v
                    if phi * d >= best:
                        break
            if phi * d < best:
                best = phi * d
                arg[m] = i
        out[m] = best
    return out, arg


@njit(cache=True, nogil=True)
def _sawtooth_rows_kernel(pointer: np.ndarray, states: np.ndarray, probs: np.ndarray, scratch: np.ndarray,
                          start: np.ndarray, length: np.ndarray, index: np.ndarray, inverse: np.ndarray,
                          delta: np.ndarray, first: int, last: int, skip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_sawtooth_kernel` on sparse queries: row ``m`` is ``probs[pointer[m]:pointer[m + 1]]``
    at the states ``states[...]``. Each row is scattered into ``scratch`` ``(S,)`` (zeros, left
    zeroed), then the same loop as there runs: the same values, bit for bit."""
    n_r = pointer.shape[0] - 1
    out = np.zeros(n_r, probs.dtype)
    arg = np.full(n_r, -1, np.int64)
    for m in range(n_r):
        for j in range(pointer[m], pointer[m + 1]):
            scratch[states[j]] = probs[j]
        best = 0.0
        for i in range(first, last):
            d = delta[i]
            if d >= 0.0 or i == skip[m]:
                continue
            phi = np.inf
            for j in range(start[i], start[i] + length[i]):
                v = scratch[index[j]] * inverse[j]
                if v < phi:
                    phi = v
                    if phi * d >= best:
                        break
            if phi * d < best:
                best = phi * d
                arg[m] = i
        out[m] = best
        for j in range(pointer[m], pointer[m + 1]):
            scratch[states[j]] = 0.0
    return out, arg


@njit(cache=True, nogil=True)
def _sawtooth_rows_indexed(pointer: np.ndarray, states: np.ndarray, probs: np.ndarray, scratch: np.ndarray,
                           start: np.ndarray, length: np.ndarray, index: np.ndarray, inverse: np.ndarray,
                           delta: np.ndarray, first: int, last: int, by_state: np.ndarray,
                           listed: np.ndarray) -> np.ndarray:
    """:func:`_sawtooth_rows_kernel`'s values, visiting only the points whose first support state
    lies in the row's support (``listed[by_state[s]:by_state[s + 1]]``: the points whose lowest
    support state is ``s``); the others have ``phi = 0``. The same products, and a min does not
    depend on the order: the same values bit for bit. (Tag, 870 states: a belief's support is
    at most 29 states, so most of thousands of points are never touched.)"""
    n_r = pointer.shape[0] - 1
    out = np.zeros(n_r, probs.dtype)
    for m in range(n_r):
        for j in range(pointer[m], pointer[m + 1]):
            scratch[states[j]] = probs[j]
        best = 0.0
        for q in range(pointer[m], pointer[m + 1]):
            s = states[q]
            for t in range(by_state[s], by_state[s + 1]):
                i = listed[t]
                if i < first or i >= last:
                    continue
                d = delta[i]
                if d >= 0.0:
                    continue
                phi = np.inf
                for j in range(start[i], start[i] + length[i]):
                    v = scratch[index[j]] * inverse[j]
                    if v < phi:
                        phi = v
                        if phi * d >= best:
                            break
                if phi * d < best:
                    best = phi * d
        out[m] = best
        for j in range(pointer[m], pointer[m + 1]):
            scratch[states[j]] = 0.0
    return out


@njit(cache=True, nogil=True)
def _rows_max_dot(vectors: np.ndarray, first: int, last: int, pointer: np.ndarray, states: np.ndarray,
                  probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each sparse row ``m`` (as in :func:`_sawtooth_rows_kernel`), ``max_{first <= k < last}
    vectors[k] . row_m`` and the first ``k`` reaching it (``-inf`` and ``first`` when there are no
    vectors; ``0`` and ``first`` for an empty row, as numpy's ``argmax`` of zeros): the lower bound
    over the support only."""
    n_r = pointer.shape[0] - 1
    best = np.full(n_r, -np.inf, probs.dtype)
    arg = np.full(n_r, first, np.int64)
    for k in range(first, last):
        for r in range(n_r):
            acc = 0.0
            for j in range(pointer[r], pointer[r + 1]):
                acc += probs[j] * vectors[k, states[j]]
            if acc > best[r]:
                best[r] = acc
                arg[r] = k
    return best, arg


@njit(cache=True, nogil=True)
def _rows_max_dot_t(vectors_t: np.ndarray, first: int, last: int, pointer: np.ndarray, states: np.ndarray,
                    probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_rows_max_dot` with the vectors stored state-major, ``vectors_t`` ``(S, capacity)``:
    each entry of a row adds ``p * vectors_t[s, first:last]``, a contiguous run (vectorised by the
    compiler; 2.4x faster on RockSample[7,8] nodes), the same sums in the same order, so the same
    values bit for bit."""
    n_r = pointer.shape[0] - 1
    n_k = last - first
    best = np.full(n_r, -np.inf, probs.dtype)
    arg = np.full(n_r, first, np.int64)
    acc = np.empty(n_k, probs.dtype)
    for r in range(n_r):
        acc[:] = 0.0
        for j in range(pointer[r], pointer[r + 1]):
            p = probs[j]
            row = vectors_t[states[j]]
            for k in range(n_k):
                acc[k] += p * row[first + k]
        for k in range(n_k):
            if acc[k] > best[r]:
                best[r] = acc[k]
                arg[r] = first + k
    return best, arg


def _rows_dot(c: np.ndarray, pointer: np.ndarray, states: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """``c . row_m`` for each sparse row ``m``, ``(M,)``."""
    rows = np.repeat(np.arange(pointer.shape[0] - 1), np.diff(pointer))
    return np.bincount(rows, weights=c[states] * probs, minlength=pointer.shape[0] - 1)


class _Rows:
    """The unnormalised successors of a sparse belief as CSR rows over ``(a, o)``
    (:meth:`BeliefMDP.successors_sparse`): row ``a O + o`` is ``probs[pointer[r]:pointer[r + 1]]``
    at ``states[...]``; ``prob`` ``(A, O)`` their sums, ``P(o | b, a)``."""

    __slots__ = ("pointer", "states", "probs", "prob", "nbytes")

    def __init__(self, pointer: np.ndarray, states: np.ndarray, probs: np.ndarray, shape: tuple[int, int]):
        self.pointer, self.states, self.probs = pointer, states, probs
        rows = np.repeat(np.arange(pointer.shape[0] - 1), np.diff(pointer))
        self.prob = np.bincount(rows, weights=probs, minlength=pointer.shape[0] - 1).reshape(shape)
        self.nbytes = pointer.nbytes + states.nbytes + probs.nbytes + self.prob.nbytes

    def child(self, row: int, p: float) -> tuple[np.ndarray, np.ndarray]:
        """Row ``row`` normalised by ``p``: the successor belief ``(index, values)``."""
        lo, hi = self.pointer[row], self.pointer[row + 1]
        return self.states[lo:hi].copy(), self.probs[lo:hi] / p


#: trial beliefs drop the entries below this fraction of their largest (:func:`_trim`)
TRIM = 1e-10


def _trim(b: np.ndarray | tuple[np.ndarray, np.ndarray]) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """The belief ``b`` (dense, or ``(states, values)``) with the entries below ``TRIM`` times its
    largest set to zero and renormalised (as ZMDP drops entries below 1e-10 in its sparse
    products). A belief driven towards a face of the simplex geometrically (paint.95: ``b(s0) =
    0.5 * 0.1^t``) is otherwise a new belief at every step, with a tiny entry that makes its
    sawtooth point useless at the next one (``phi = b(s) / b_i(s)``), and trials never stop. Only
    where a trial goes next changes: the parent's backups use its exact successors, and the
    point added at the trimmed belief is that belief's own backup, so the bounds stay true."""
    values = b[1] if isinstance(b, tuple) else b
    small = values < TRIM * values.max()
    if not bool((small & (values > 0)).any()):
        return b
    if isinstance(b, tuple):
        keep = ~small
        kept = values[keep]
        return b[0][keep], kept / kept.sum()
    out = np.where(small, 0.0, values)
    return out / out.sum()


def _with_room(array: np.ndarray, used: int, extra: int) -> np.ndarray:
    """``array`` if ``extra`` more rows fit after its first ``used``; else a zeroed array of at
    least twice the rows holding those ``used`` rows (buffers that double when full)."""
    if used + extra <= array.shape[0]:
        return array
    grown = np.zeros((max(2 * array.shape[0], used + extra),) + array.shape[1:], array.dtype)
    grown[:used] = array[:used]
    return grown


# --------------------------------------------------------------------------- initial bounds
def blind_lower_bound(model: BeliefMDP) -> AlphaVectors:
    """The blind-policy vectors ``alpha_a = (I - gamma T_a)^{-1} R_a`` (one per action), each the
    exact value of always taking ``a``; shape ``(A, S)``. Needs ``gamma < 1``."""
    if model.discount >= 1.0:
        raise ValueError("HSVI's blind-policy lower bound needs a discount below 1")
    if model.sparse:  # one sparse LU solve per action (BeliefMDP.transition_solve)
        vectors = torch.stack([model.transition_solve(a, model.reward[a]) for a in range(model.num_actions)])
        return AlphaVectors(vectors, torch.arange(model.num_actions, device=model.device))
    n_s = model.num_states
    eye = torch.eye(n_s, dtype=model.dtype, device=model.device)
    system = eye.unsqueeze(0) - model.discount * model.live_transition  # (A, S, S)
    vectors = torch.linalg.solve(system, model.reward.unsqueeze(-1)).squeeze(-1)
    return AlphaVectors(vectors, torch.arange(model.num_actions, device=model.device))


def fast_informed_bound(pomdp: TabularPOMDP, model: BeliefMDP, tolerance: float = 1e-9,
                        max_iterations: int = 100_000, deadline: float | None = None,
                        mdp_deadline: float | None = None, chunk_entries: int = 2**24) -> Tensor:
    """The fast informed bound ``Q[a, s]`` ``(A, S)`` (Hauskrecht 2000):
    ``Q(a, s) = R(a, s) + gamma sum_o max_a' sum_s' T(s, a, s') O(a, s', o) Q(a', s')``.

    Started from the MDP Q-values by policy iteration
    (:func:`ignota.policies.value_iteration.policy_iteration`, so any discount below 1 works),
    raised by their Bellman-residual margin so that they are an upper bound whether or not
    they converged, and iterated; the operator is monotone and maps upper bounds to upper
    bounds, so every iterate is an upper bound on ``V*``: stopping early at ``deadline`` (a
    :func:`time.perf_counter` value) or ``max_iterations`` leaves a valid, looser bound.
    ``mdp_deadline`` (default ``deadline``) stops the policy iteration instead (a cut policy
    iteration leaves a much looser start than cut FIB iterations: RockSample[7,8]'s upper
    bound at ``b0`` was 268 instead of 27.7 when a loaded machine cut it at 2 s). Where the
    ``(A, O, A, S)`` products pass ``chunk_entries`` they are formed one ``a'`` at a time (a running
    max; RockSample[11,11], 249,856 states: 1 GB at once, a 9 s iteration), and a deadline passed
    inside an iteration drops that iteration."""
    from .value_iteration import mdp_upper_margin, policy_iteration

    mdp = policy_iteration(pomdp, deadline=deadline if mdp_deadline is None else max(mdp_deadline, deadline or 0.0))
    gamma = model.discount
    margin = mdp_upper_margin(mdp)
    q = (mdp.q_values.to(dtype=model.dtype, device=model.device) + margin) * model.live.to(model.dtype)
    for _ in range(max_iterations):
        if deadline is not None and time.perf_counter() > deadline:
            break
        # future[a, o, s] = max_a' sum_s' dyn[a, o, s, s'] Q[a', s'] (backup_vectors: (A, O, A', S))
        future = _fib_future(model, q, deadline, chunk_entries)
        if future is None:  # the deadline passed inside the iteration: keep the last iterate
            break
        new = model.reward + gamma * future.sum(1)
        change = float((q - new).abs().max())
        q = torch.minimum(q, new)
        if change < tolerance:
            break
    return q


def _fib_future(model: BeliefMDP, q: Tensor, deadline: float | None, chunk_entries: int) -> Tensor | None:
    """``max_a' backup_vectors(q)[:, :, a']`` ``(A, O, S)``: at once when ``(A, O, A, S)`` is at most
    ``chunk_entries`` entries, else one ``a'`` at a time (``None`` when ``deadline`` passes first)."""
    n_a, n_o, n_s = model.shape
    if n_a * n_o * q.shape[0] * n_s <= chunk_entries:
        return model.backup_vectors(q).max(2).values
    future = None
    for k in range(q.shape[0]):
        if deadline is not None and time.perf_counter() > deadline:
            return None
        part = model.backup_vectors(q[k:k + 1])[:, :, 0]
        future = part if future is None else torch.maximum(future, part)
    return future


class SawtoothUpperBound:
    """Sawtooth interpolation over belief points (Hauskrecht 2000), an upper bound on ``V*``.

    ``U(b) = c . b + min(0, min_i phi_i(b) (v_i - c . b_i))`` with corner values ``c`` ``(S,)``;
    positively homogeneous, so unnormalised beliefs may be passed. Points are stored in
    preallocated CPU numpy arrays (float64 as ``corners``) that double when full: the solver's
    per-node evaluations are on a handful of beliefs, where torch's per-operation overhead
    dominated; :meth:`__call__` takes and returns tensors on ``corners``' device (CUDA
    included), :meth:`evaluate` works on numpy arrays. Large batches go through torch on
    zero-copy CPU views (the support-filtered path below). With ``compiled`` (the default)
    :meth:`evaluate` runs :func:`_sawtooth_kernel` over each point's support instead (the same
    values; it skips points early, see there); ``compiled=False`` is the plain numpy/torch path.
    """

    def __init__(self, corners: Tensor, capacity: int = 256, compiled: bool = True, dense: bool = True):
        self.corners = corners
        c = corners.detach().cpu().numpy().copy()  # (lower_corner changes it)
        self._c = c
        n_s = c.shape[0]
        # ``dense=False``: the points are kept only as their support lists (below, with their
        # entries in _list_value), never as (S, capacity) arrays; the compiled kernels only
        # (HSVI's sparse beliefs, thousands of states)
        self.dense = bool(dense)
        if not dense and not compiled:
            raise ValueError("a sawtooth without dense arrays needs the compiled kernel (compiled=True)")
        if not dense:
            capacity, n_s = 1, 1  # the dense arrays are unused placeholders
        self._points = np.zeros((capacity, n_s), c.dtype)
        # stored state-major, (S, capacity), so that the min over states in the sawtooth is an
        # elementwise minimum of contiguous slabs (numpy reduces a short last axis slowly)
        self._inv = np.zeros((n_s, capacity), c.dtype)  # 1/b_i(s) where positive, else 0
        self._mask = np.zeros((n_s, capacity), c.dtype)  # 0 where b_i(s) > 0, else inf
        self._delta = np.zeros(capacity, c.dtype)  # v_i - c . b_i  (<= 0)
        self._support = np.zeros((capacity, n_s), c.dtype)  # 1 where b_i(s) > 0
        # ids in order of addition, increasing along the stored points (``keep`` keeps the order):
        # a cached bound over the points up to some id is brought up to date with the points
        # from ``first_index(id)`` on (see HSVI's belief-node cache)
        self._ids = np.zeros(capacity, np.int64)
        self.next_id = 0
        self.size = 0
        self.corner_version = 0  # counts the changes of the corner values (lower_corner)
        self._indexed: tuple[int, int] = (-1, -1)  # (size, next_id) of the last _state_index
        self._index_cache: tuple[np.ndarray, np.ndarray] = (np.zeros(1, np.int64), np.zeros(0, np.int64))
        # the compiled path (:func:`_sawtooth_kernel`) reads each point's support as a list:
        # point i's states are _list_index[_list_start[i]:_list_start[i] + _list_length[i]]
        # (appended by add, rebuilt by keep or when the arrays were set from outside)
        self.compiled = bool(compiled)
        self._list_start = np.zeros(capacity, np.int64)
        self._list_length = np.zeros(capacity, np.int64)
        self._list_index = np.zeros(capacity * 8, np.int64)
        self._list_inverse = np.zeros(capacity * 8, c.dtype)
        self._list_value = np.zeros(capacity * 8 if dense else 2048, c.dtype)  # b_i(s) (dense=False only)
        self._list_used = 0  # entries of _list_index in use
        self._listed = 0  # points with a list
        if not dense:
            self._delta, self._ids = np.zeros(256, c.dtype), np.zeros(256, np.int64)
            self._list_start, self._list_length = np.zeros(256, np.int64), np.zeros(256, np.int64)
            self._list_index, self._list_inverse = np.zeros(2048, np.int64), np.zeros(2048, c.dtype)
            self._scratch = np.zeros(c.shape[0], c.dtype)

    def _out(self, array: np.ndarray) -> Tensor:
        return torch.from_numpy(np.array(array)).to(self.corners.device)

    @property
    def points(self) -> Tensor:
        if not self.dense:  # (size, S) from the lists
            pointer, states, values = self.point_rows()
            dense = np.zeros((self.size, self._c.shape[0]), self._c.dtype)
            dense[np.repeat(np.arange(self.size), np.diff(pointer)), states] = values
            return self._out(dense)
        return self._out(self._points[: self.size])

    @property
    def values_at_points(self) -> Tensor:
        n = self.size
        if not self.dense:
            return self._out(self._delta[:n] + _rows_dot(self._c, *self.point_rows()))
        return self._out(self._delta[:n] + self._points[:n] @ self._c)

    def point_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points as sparse rows ``(pointer, states, values)`` (``dense=False``: the lists,
        which are kept contiguous and in point order)."""
        n = self.size
        if self.dense:
            rows, states = np.nonzero(self._points[:n] > 0)
            pointer = np.zeros(n + 1, np.int64)
            pointer[1:] = np.cumsum(np.bincount(rows, minlength=n))
            return pointer, states.astype(np.int64), self._points[:n][rows, states]
        pointer = np.append(self._list_start[:n], self._list_used).astype(np.int64)
        u = self._list_used
        return pointer, self._list_index[:u], self._list_value[:u]

    def evaluate_rows(self, pointer: np.ndarray, states: np.ndarray, probs: np.ndarray, start: int = 0) -> np.ndarray:
        """:meth:`evaluate` on sparse rows (as :func:`_sawtooth_rows_kernel`), ``(M,)``: the same
        values (the kernel loop of the compiled path, over a scattered copy of each row)."""
        base = _rows_dot(self._c, pointer, states, probs)
        n = self.size
        if n <= start:
            return base
        scratch = self._scratch if not self.dense else np.zeros(self._c.shape[0], self._c.dtype)
        if not self.dense:  # only the points whose first support state the row has
            return base + _sawtooth_rows_indexed(pointer, states, probs, scratch, *self._lists(), self._delta,
                                                 start, n, *self._state_index())
        skip = np.full(pointer.shape[0] - 1, -1, np.int64)
        return base + _sawtooth_rows_kernel(pointer, states, probs, scratch, *self._lists(), self._delta,
                                            start, n, skip)[0]

    def _state_index(self) -> tuple[np.ndarray, np.ndarray]:
        """``(by_state (S + 1,), listed (size,))``: the points grouped by their lowest support
        state (``dense=False``; rebuilt when the points changed)."""
        n = self.size
        if self._indexed != (n, self.next_id):
            first = self._list_index[self._list_start[:n]] if n else np.zeros(0, np.int64)
            first = np.where(self._list_length[:n] > 0, first, 0)
            listed = np.argsort(first, kind="stable").astype(np.int64)
            by_state = np.zeros(self._c.shape[0] + 1, np.int64)
            by_state[1:] = np.cumsum(np.bincount(first, minlength=self._c.shape[0]))
            self._index_cache = (by_state, listed)
            self._indexed = (n, self.next_id)
        return self._index_cache

    def __call__(self, beliefs: Tensor, start: int = 0, chunk: int = 2_000_000) -> Tensor:
        """Upper bound at ``beliefs`` ``batch_shape + (S,)``; returns ``batch_shape``. With
        ``start`` only the points from index ``start`` on are used (the bound from the points
        added since, to combine with an earlier value by ``min``)."""
        b = beliefs.detach().cpu().numpy().reshape(-1, beliefs.shape[-1])
        out = self.evaluate(b, start, chunk)
        return torch.from_numpy(out).to(beliefs.device).reshape(beliefs.shape[:-1])

    def evaluate(self, b: np.ndarray, start: int = 0, chunk: int = 2_000_000) -> np.ndarray:
        """:meth:`__call__` on a numpy array ``b`` ``(M, S)``; returns ``(M,)``."""
        base = b @ self._c
        n = self.size
        if n <= start:
            return base
        if self.compiled:
            skip = np.full(b.shape[0], -1, np.int64)
            return base + _sawtooth_kernel(np.ascontiguousarray(b), *self._lists(), self._delta, start, n, skip)[0]
        inv, mask, delta = self._inv[:, start:n], self._mask[:, start:n], self._delta[start:n]
        if b.shape[0] * (n - start) * b.shape[1] <= 100_000:  # small: one dense pass is cheaper
            phi = (b.T[:, :, None] * inv[:, None, :] + mask[:, None, :]).min(0)  # (M, n)
            return base + np.minimum((phi * delta).min(1), 0.0)
        # phi_i(b) > 0 only where supp(b_i) lies inside supp(b): count the states of supp(b_i)
        # outside supp(b) with one matmul, and interpolate only over the pairs that qualify
        # (beliefs are sparse in the navigation problems, so few do)
        tb = torch.from_numpy(b)
        tinv, tmask, tdelta = torch.from_numpy(inv).T, torch.from_numpy(mask).T, torch.from_numpy(delta)
        outside = torch.from_numpy(self._support[start:n]) @ (tb <= 0).to(tb.dtype).T  # (n, M)
        pairs = torch.nonzero(outside.T == 0)  # (P, 2): (query m, point i)
        if pairs.shape[0] == 0:
            return base
        best = torch.zeros(b.shape[0], dtype=tb.dtype)
        step = max(1, chunk // b.shape[1])
        for first in range(0, pairs.shape[0], step):
            m, i = pairs[first:first + step].unbind(1)
            phi = torch.addcmul(tmask[i], tb[m], tinv[i]).amin(-1)
            best.scatter_reduce_(0, m, phi * tdelta[i], reduce="amin")
        return base + best.numpy()

    def lower_corner(self, state: int, value: float) -> bool:
        """Lower the corner value ``c[state]`` to ``value`` (an upper bound on ``V*`` at the corner
        belief ``e_state``, as a backup there gives) if that is lower; returns whether it was.
        Every point's offset ``v_i - c . b_i`` follows, so each interpolation stays an upper
        bound. A corner belief's backup is kept this way rather than as a point (as ZMDP's
        sawtooth does): a point only ever acts through the min over points, the corners act
        together, so that the improvements of many corners add up."""
        old = float(self._c[state])
        if not value < old:
            return False
        n = self.size
        if self.dense:
            self._delta[:n] += (old - value) * self._points[:n, state]
        else:
            used = self._list_used
            entries = np.flatnonzero(self._list_index[:used] == state)
            point = np.searchsorted(self._list_start[:n], entries, side="right") - 1
            self._delta[point] += (old - value) * self._list_value[entries]
        self._c[state] = value
        self.corners = self._out(self._c)
        self.corner_version += 1
        return True

    def add_sparse(self, index: np.ndarray, values: np.ndarray, value: float) -> None:
        """Add the point with entries ``values`` at the states ``index`` (increasing) and upper
        value ``value``."""
        if self.dense:
            belief = np.zeros(self._c.shape[0], self._c.dtype)
            belief[index] = values
            return self.add(belief, value)
        keep = values > 0
        index, values = np.asarray(index[keep], np.int64), values[keep]
        i, used, k = self.size, self._list_used, index.shape[0]
        for name in ("_list_index", "_list_inverse", "_list_value"):
            setattr(self, name, _with_room(getattr(self, name), used, k))
        for name in ("_list_start", "_list_length", "_delta", "_ids"):
            setattr(self, name, _with_room(getattr(self, name), i, 1))
        self._list_index[used:used + k] = index
        self._list_inverse[used:used + k] = 1.0 / np.maximum(values, _TINY)  # see add
        self._list_value[used:used + k] = values
        self._list_start[i], self._list_length[i] = used, k
        self._delta[i] = value - float(values @ self._c[index])
        self._ids[i] = self.next_id
        self._list_used = used + k
        self.next_id += 1
        self.size = self._listed = i + 1

    def add(self, belief: Tensor | np.ndarray, value: float) -> None:
        """Add the point ``belief`` ``(S,)`` with upper value ``value``."""
        if isinstance(belief, Tensor):
            belief = belief.detach().cpu().numpy()
        if not self.dense:
            index = np.flatnonzero(belief > 0)
            return self.add_sparse(index, belief[index], value)
        if self.size == self._points.shape[0]:
            grow = lambda t, axis=0: np.concatenate([t, np.zeros_like(t)], axis=axis)  # noqa: E731
            self._points, self._delta, self._support, self._ids = map(
                grow, (self._points, self._delta, self._support, self._ids))
            self._inv, self._mask = grow(self._inv, 1), grow(self._mask, 1)
        i = self.size
        pos = belief > 0
        self._points[i] = belief
        self._inv[:, i] = 0.0
        # 1 / b_i(s) overflows to inf for subnormal entries, and b(s) * inf is NaN where the
        # query has b(s) = 0: the inverse is capped at 1 / _TINY. A smaller inverse only lowers
        # phi_i, which (v_i - c . b_i <= 0) raises the interpolation: still an upper bound.
        self._inv[pos, i] = 1.0 / np.maximum(belief[pos], _TINY)
        self._mask[:, i] = np.inf
        self._mask[pos, i] = 0.0
        self._delta[i] = value - float(belief @ self._c)
        self._support[i] = pos
        self._ids[i] = self.next_id
        self.next_id += 1
        self.size += 1
        if self._listed == i:
            self._list_append(i)

    def _list_append(self, i: int) -> None:
        """Append point ``i``'s support list (see ``__init__``)."""
        states = np.flatnonzero(self._support[i] > 0)
        used, k = self._list_used, states.shape[0]
        self._list_index = _with_room(self._list_index, used, k)
        self._list_inverse = _with_room(self._list_inverse, used, k)
        self._list_start = _with_room(self._list_start, i, 1)
        self._list_length = _with_room(self._list_length, i, 1)
        self._list_index[used:used + k] = states
        self._list_inverse[used:used + k] = self._inv[states, i]
        self._list_start[i], self._list_length[i] = used, k
        self._list_used = used + k
        self._listed = i + 1

    def _lists(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The support lists of all points (rebuilt first where they are out of date)."""
        if self.dense and self._listed != self.size:
            n = self.size
            rows, states = np.nonzero(self._support[:n] > 0)  # row-major: point by point
            k = rows.shape[0]
            self._list_index = _with_room(self._list_index, 0, k)
            self._list_inverse = _with_room(self._list_inverse, 0, k)
            self._list_start = _with_room(self._list_start, 0, n)
            self._list_length = _with_room(self._list_length, 0, n)
            self._list_index[:k] = states
            self._list_inverse[:k] = self._inv[states, rows]
            length = np.bincount(rows, minlength=n)
            self._list_length[:n] = length
            self._list_start[:n] = np.cumsum(length) - length
            self._list_used, self._listed = k, n
        return self._list_start, self._list_length, self._list_index, self._list_inverse

    def first_index(self, point_id: int) -> int:
        """The index of the first stored point whose id is at least ``point_id`` (``size`` if none):
        the points added since ``point_id`` was :attr:`next_id`."""
        return int(np.searchsorted(self._ids[: self.size], point_id))

    def keep(self, index: Tensor | np.ndarray) -> None:
        """Keep only the points ``index`` (increasing integer indices, so that ids stay in order)."""
        index = index.cpu().numpy() if isinstance(index, Tensor) else np.asarray(index)
        k = index.shape[0]
        if not self.dense:  # compact the lists, in point order
            length = self._list_length[index]
            entries = np.repeat(self._list_start[index] - (np.cumsum(length) - length), length) + np.arange(length.sum())
            for name in ("_list_index", "_list_inverse", "_list_value"):
                t = getattr(self, name)
                t[:entries.shape[0]] = t[entries]
            self._list_length[:k] = length
            self._list_start[:k] = np.cumsum(length) - length
            self._delta[:k], self._ids[:k] = self._delta[index], self._ids[index]
            self._list_used, self.size, self._listed = int(length.sum()), k, k
            return
        for name in ("_points", "_delta", "_support", "_ids"):
            t = getattr(self, name)
            t[:k] = t[index]
        for name in ("_inv", "_mask"):
            t = getattr(self, name)
            t[:, :k] = t[:, index]
        self.size = k
        self._listed = -1  # rebuilt on the next compiled evaluation

    def prune(self) -> int:
        """Drop points whose value the other points' interpolation already reaches; returns the
        number dropped."""
        n = self.size
        if n < 2:
            return 0
        if not self.dense:  # the points as sparse queries, each skipping itself
            pointer, states, values = self.point_rows()
            base = _rows_dot(self._c, pointer, states, values)
            best, nearest = _sawtooth_rows_kernel(pointer, states, values, self._scratch, *self._lists(),
                                                  self._delta, 0, n, np.arange(n, dtype=np.int64))
            return self._drop_redundant_rows(pointer, states, values, (base + best) <= self._delta[:n] + base + 1e-12,
                                             nearest)
        pts = self._points[:n]
        base = pts @ self._c
        vals = self._delta[:n] + base
        keep = np.ones(n, dtype=bool)
        if self.compiled:  # each point's bound from the others, and the point reaching it
            best, nearest = _sawtooth_kernel(np.ascontiguousarray(pts), *self._lists(), self._delta, 0, n,
                                             np.arange(n, dtype=np.int64))
            return self._drop_redundant(pts, keep, (base + best) <= vals + 1e-12, nearest)
        # (n, n): point j's bound at point i, chunked over i to bound the (rows, n, S) temporary
        others = np.empty((n, n), pts.dtype)
        rows = max(1, 4_000_000 // max(1, n * pts.shape[1]))
        for first in range(0, n, rows):
            phi = (pts[first:first + rows].T[:, :, None] * self._inv[:, None, :n] + self._mask[:, None, :n]).min(0)
            others[first:first + rows] = phi * self._delta[None, :n]
        np.fill_diagonal(others, 0.0)
        # point i is redundant when some other point's sawtooth reaches its value
        redundant = (base + others.min(1)) <= vals + 1e-12
        return self._drop_redundant(pts, keep, redundant, others.argmin(1))

    def _drop_redundant_rows(self, pointer: np.ndarray, states: np.ndarray, values: np.ndarray,
                             redundant: np.ndarray, nearest: np.ndarray) -> int:
        """:meth:`_drop_redundant` for points as sparse rows (``dense=False``)."""
        keep = np.ones(self.size, dtype=bool)
        for i in np.flatnonzero(redundant).tolist():
            j = int(nearest[i])
            if j > i and redundant[j] and keep[j]:
                si, sj = states[pointer[i]:pointer[i + 1]], states[pointer[j]:pointer[j + 1]]
                vi, vj = values[pointer[i]:pointer[i + 1]], values[pointer[j]:pointer[j + 1]]
                if np.array_equal(si, sj) and bool(np.all(np.abs(vi - vj) <= 1e-8 + 1e-5 * np.abs(vj))):
                    continue
            keep[i] = False
        keep[~redundant] = True
        dropped = int((~keep).sum())
        if dropped:
            self.keep(np.flatnonzero(keep))
        return dropped

    def _drop_redundant(self, pts: np.ndarray, keep: np.ndarray, redundant: np.ndarray, nearest: np.ndarray) -> int:
        """Drop the ``redundant`` points (``nearest[i]``: a point whose sawtooth reaches point
        ``i``'s value); of two identical points, each redundant by the other, keep the first."""
        for i in np.flatnonzero(redundant).tolist():
            j = int(nearest[i])
            if j > i and redundant[j] and keep[j] and bool(np.all(np.abs(pts[i] - pts[j]) <= 1e-8 + 1e-5 * np.abs(pts[j]))):
                continue
            keep[i] = False
        keep[~redundant] = True
        dropped = int((~keep).sum())
        if dropped:
            self.keep(np.flatnonzero(keep))
        return dropped


# --------------------------------------------------------------------------- results
@dataclass
class HSVIResult:
    """What :func:`hsvi` returns.

    Attributes
    ----------
    lower, upper : float, bounds on ``V*(b0)``
    alpha : AlphaVectors, the lower bound (its greedy policy earns at least ``lower``)
    converged : bool, ``upper - lower <= gap`` was reached
    seconds : float
    trials : int
    trace : list of dict ``{"seconds", "trials", "lower", "upper"}``, bounds against time
    """

    lower: float
    upper: float
    alpha: AlphaVectors
    converged: bool
    seconds: float
    trials: int
    trace: list[dict] = field(default_factory=list)
    upper_points: int = 0

    @property
    def gap(self) -> float:
        return self.upper - self.lower

    def policy(self) -> Callable[[Tensor], int]:
        """``belief (S,) -> action``: greedy on the lower bound (usable with ``BeliefAgent``)."""
        return self.alpha.action

    def action(self, belief: Tensor) -> int:
        """The greedy action on the lower bound at one belief ``(S,)``."""
        return self.alpha.action(belief)

    def to_json(self) -> dict:
        return {"lower": self.lower, "upper": self.upper, "converged": self.converged,
                "seconds": self.seconds, "trials": self.trials, "alpha_vectors": len(self.alpha),
                "upper_points": self.upper_points, "trace": self.trace}


# --------------------------------------------------------------------------- the solver
class _Node:
    """A belief that trials reached, with what its next visit can reuse: ``tau`` ``(A, O, S)``, its
    unnormalised successors (kept while the cache has room), and ``up`` ``(A, O)``, the upper bound
    at them (``P(o | b, a) U(SE(b, a, o))``) over the sawtooth points with ids below ``up_id``."""

    __slots__ = ("b", "tau", "up", "up_id", "up_corners")

    def __init__(self, b: np.ndarray):
        self.b = b
        self.tau: np.ndarray | None = None
        self.up: np.ndarray | None = None
        self.up_id = 0
        self.up_corners = 0  # the sawtooth's corner_version when ``up`` was computed


class HSVI:
    """An HSVI solver with anytime access (see the module docstring).

    The bounds may live on any device (the model's tensors, the FIB and the blind vectors are
    computed on ``pomdp``'s device), but the trial bookkeeping (successors of one belief, its
    bounds, the backups along a path) runs on CPU numpy copies: these are a few small products
    per node, where torch's per-operation overhead (and a GPU's launch latency) cost more than
    the arithmetic. Batched work (sweeps, large sawtooth batches) goes through torch on
    zero-copy CPU views; :meth:`lower_bound`, :meth:`upper_bound` and :attr:`alpha` return
    tensors on ``pomdp``'s device.

    Parameters
    ----------
    pomdp : TabularPOMDP (discount below 1)
    zeta : trial precision factor (HSVI2): ``eps = max(gap, zeta * width(b0))``
    max_depth : cap on the trial depth; ``None`` (the default): adaptive, the depth at which the
        trial must end anyway, ``log(W / eps) / log(1 / gamma)`` with ``W`` the widest the bounds
        can be at any belief (corner values minus the best blind vector), and, under a time
        limit, the descent ends once it has used a quarter of the time left (so that the
        backups along it fit); see docs/deviations.md
    prune_every : prune both bounds every this many trials (and whenever they grew by 30 %)
    sweeps : before each pruning, back the lower bound up at the last 400 visited beliefs in one
        batch (:meth:`sweep`)
    deadline : a :func:`time.perf_counter` value by which setup must end: the fast informed
        bound's iterations stop there (every iterate is an upper bound), so a time limit counts
        the setup too (:func:`hsvi` passes it)
    mdp_deadline : the same for the policy iteration the fast informed bound starts from
        (default ``deadline``; :func:`hsvi` gives it a third of the limit)
    cache : keep trial beliefs as nodes with their successors and the upper bound there, and
        bring it up to date with the points added since on a later visit (:meth:`_node`); the
        same bounds as ``cache=False`` (tested), much less sawtooth work where trials revisit
        beliefs
    cache_bytes : the node cache's budget (emptied when full; successors in another half)
    compiled : the sawtooth's compiled kernel (:func:`_sawtooth_kernel`); ``False``: the plain
        numpy/torch path (the same values)
    sparse_beliefs : keep trial beliefs as ``(states, values)`` over their support, successors
        as sparse rows (:meth:`BeliefMDP.successors_sparse`), the sawtooth over each point's
        support list (no dense point arrays), the lower bound as ``alpha[:, support] . values``
        and the alpha backup only for the best action (its value at the belief is known from the
        children's bounds). ``None`` (the default): when the model has at least
        ``SPARSE_BELIEF_STATES`` states (RockSample[7,8]: a belief has at most 256 of 12,800);
        the same bounds as the dense path (tested to 1e-9)
    """

    #: the number of states from which trials keep beliefs sparse by default
    SPARSE_BELIEF_STATES = 400

    def __init__(self, pomdp: TabularPOMDP, zeta: float = 0.5, max_depth: int | None = None, prune_every: int = 50,
                 sweeps: bool = True, deadline: float | None = None, mdp_deadline: float | None = None, cache: bool = True,
                 cache_bytes: int = 256 * 2**20, compiled: bool = True, sparse_beliefs: bool | None = None):
        if not 0.0 < pomdp.discount < 1.0:
            raise ValueError(f"HSVI needs a discount in (0, 1), got {pomdp.discount}")
        if not 0.0 < zeta <= 1.0:
            raise ValueError(f"zeta must lie in (0, 1], got {zeta}")
        self.pomdp = pomdp
        # the factored form (sparse T, observation factor; BeliefMDP's sparse form) even for a
        # dense file: successors and backups cost O(A S^2 + A O S), not O(A O S^2) (measured 2-100x
        # faster per trial node on hallway2, tiger-grid and machine); on CPU only (the sparse form
        # is scipy's), a model on another device keeps the dense form
        as_given = not isinstance(pomdp, TabularPOMDP) or pomdp.is_sparse or pomdp.device.type != "cpu"
        self.model = BeliefMDP.from_pomdp(pomdp if as_given else pomdp.to_sparse())
        self.zeta = zeta
        self.max_depth = None if max_depth is None else int(max_depth)
        self.prune_every = int(prune_every)
        self.sweeps = bool(sweeps)
        self.b0 = live_belief(pomdp, pomdp.initial_belief)
        blind = blind_lower_bound(self.model)
        self.fib = fast_informed_bound(pomdp, self.model, deadline=deadline, mdp_deadline=mdp_deadline)
        n_s = self.model.num_states
        if sparse_beliefs is None:
            sparse_beliefs = n_s >= self.SPARSE_BELIEF_STATES
        self.sparse_beliefs = bool(sparse_beliefs)
        if self.sparse_beliefs and not compiled:
            raise ValueError("sparse_beliefs needs the compiled sawtooth (compiled=True)")
        self.upper = SawtoothUpperBound(self.fib.max(0).values, compiled=compiled, dense=not self.sparse_beliefs)
        # CPU numpy working copies (see the class docstring)
        m = self.model
        self._device = m.device
        self._gamma = m.discount
        self._shape = (m.num_actions, m.num_observations, m.num_states)
        self._reward = _numpy(m.reward)  # (A, S)
        # successors and alpha backups go through the model (dense or sparse, BeliefMDP):
        # successors_numpy(b (S,) or (N, S)) -> (A, O, S) or (N, A, O, S);
        # backup_numpy(chosen (A, O, S) or (N, A, O, S)) -> (A, S) or (N, A, S)
        self._fib = _numpy(self.fib)  # (A, S)
        self._b0 = _numpy(self.b0)
        self._vec = _numpy(blind.vectors).copy()  # (capacity, S); the first _n_vec rows are the bound
        self._act = _numpy(blind.actions).astype(np.int64)
        self._n_vec = self._vec.shape[0]
        self._set_vectors_t()
        self.trials = 0
        self.trace: list[dict] = []
        self.seconds = 0.0
        # visited beliefs: the first _n_visited rows (sparse beliefs: a list of (states, values))
        self._visited = np.zeros((1024 if not self.sparse_beliefs else 0, m.num_states), self._b0.dtype)
        self._visited_sparse: list[tuple[np.ndarray, np.ndarray]] = []
        self._n_visited = 0
        self._pruned_sizes = (0, 0)
        # belief nodes reached by trials (see _node): rounded belief bytes -> _Node
        self.cache = bool(cache)
        self.cache_bytes = int(cache_bytes)
        self._nodes: dict[bytes, _Node] = {}
        self.cache_hits = 0  # trial nodes found in the cache
        # prune (and sweep the last 100 visited beliefs first) when a bound doubled in size since
        # the last pruning (30 % and 400 beliefs before: 4x3.95 to gap 0.001 took 5.8 s, not 3.4 s)
        self._growth, self._sweep_beliefs = 2.0, 100
        # U(b) - L(b) <= b . (c - alpha_a) <= max_s (c(s) - alpha_a(s)) for every blind vector a
        self._width = float((self.upper._c[None] - self._vec[: self._n_vec]).max(1).min())
        self._node_bytes = 0  # what decides when the cache is emptied (successors not counted:
        self._tau_bytes = 0  # they change speed only, so that a resumed run clears it as the first did)

    # ---------------------------------------------------------------- bounds
    @property
    def _vectors(self) -> np.ndarray:
        return self._vec[: self._n_vec]

    def _append(self, vectors: np.ndarray, actions: np.ndarray) -> None:
        n, k = self._n_vec, vectors.shape[0]
        self._vec, self._act = _with_room(self._vec, n, k), _with_room(self._act, n, k)
        self._vec[n:n + k], self._act[n:n + k] = vectors, actions
        self._n_vec = n + k
        if self._vec_t is not None:
            if n + k > self._vec_t.shape[1]:  # (S, capacity) C-ordered: columns that double
                grown = np.zeros((self._vec_t.shape[0], max(2 * self._vec_t.shape[1], n + k)), self._vec_t.dtype)
                grown[:, :n] = self._vec_t[:, :n]
                self._vec_t = grown
            self._vec_t[:, n:n + k] = vectors.T

    def _set_vectors_t(self) -> None:
        """The state-major copy of the vectors (sparse beliefs; :func:`_rows_max_dot_t`), rebuilt
        from ``_vec``."""
        self._vec_t = None
        if self.sparse_beliefs:
            self._vec_t = np.zeros((self._shape[2], max(64, self._vec.shape[0])), self._vec.dtype)
            self._vec_t[:, : self._n_vec] = self._vec[: self._n_vec].T

    def _max_dot(self, first: int, last: int, pointer: np.ndarray, states: np.ndarray,
                 probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`_rows_max_dot` over the vectors ``first..last`` (state-major kernel)."""
        return _rows_max_dot_t(self._vec_t, first, last, pointer, states, probs)

    @property
    def alpha(self) -> AlphaVectors:
        n = self._n_vec
        return AlphaVectors(torch.from_numpy(self._vec[:n].copy()).to(self._device),
                            torch.from_numpy(self._act[:n].copy()).to(self._device))

    def _lower(self, b: np.ndarray) -> np.ndarray:
        return (b @ self._vectors.T).max(-1)

    def _upper(self, b: np.ndarray) -> np.ndarray:
        """``min(FIB, sawtooth)`` at ``b`` ``(M, S)``; returns ``(M,)``."""
        return np.minimum((b @ self._fib.T).max(-1), self.upper.evaluate(b))

    def lower_bound(self, beliefs: Tensor) -> Tensor:
        """``L(b)`` for ``beliefs`` ``batch_shape + (S,)`` (unnormalised allowed)."""
        b = _numpy(beliefs).reshape(-1, beliefs.shape[-1])
        return torch.from_numpy(self._lower(b)).to(beliefs.device).reshape(beliefs.shape[:-1])

    def upper_bound(self, beliefs: Tensor) -> Tensor:
        """``U(b) = min(FIB(b), sawtooth(b))`` for ``beliefs`` ``batch_shape + (S,)``."""
        b = _numpy(beliefs).reshape(-1, beliefs.shape[-1])
        return torch.from_numpy(self._upper(b)).to(beliefs.device).reshape(beliefs.shape[:-1])

    def bounds(self) -> tuple[float, float]:
        """``(L(b0), U(b0))``."""
        b = self._b0[None]
        return float(self._lower(b)[0]), float(self._upper(b)[0])

    def policy(self) -> Callable[[Tensor], int]:
        """The lower-bound policy now: ``belief -> action``."""
        return self.alpha.action

    def action(self, belief: Tensor) -> int:
        """The greedy action on the lower bound now, at one belief ``(S,)``."""
        return self.alpha.action(belief)

    # ---------------------------------------------------------------- backups
    def _sparse_upper(self, tau: np.ndarray, live: np.ndarray, start: int = 0) -> np.ndarray:
        """Upper bound at the unnormalised successors ``tau`` ``(A, O, S)``, evaluated only at the
        flat indices ``live`` (the others have probability zero, hence value zero; with
        ``start``, the bound of the points from ``start`` on, infinite off ``live``)."""
        if isinstance(tau, _Rows):
            return self._rows_upper(tau, start)
        flat = tau.reshape(-1, tau.shape[-1])[live]
        if start == 0:
            out = np.zeros(tau.shape[0] * tau.shape[1], tau.dtype)
            out[live] = self._upper(flat)
        else:
            out = np.full(tau.shape[0] * tau.shape[1], np.inf, tau.dtype)
            out[live] = self.upper.evaluate(flat, start)
        return out.reshape(tau.shape[:2])

    def _rows_upper(self, rows: _Rows, start: int = 0) -> np.ndarray:
        """:meth:`_sparse_upper` on sparse successors: ``min(FIB, sawtooth)`` over each row's
        support (zero on empty rows), or with ``start`` the sawtooth of the points from ``start``
        on (infinite on empty rows)."""
        shape = rows.prob.shape
        saw = self.upper.evaluate_rows(rows.pointer, rows.states, rows.probs, start)
        empty = np.diff(rows.pointer) == 0
        if start == 0:
            fib = _rows_max_dot(self._fib, 0, self._fib.shape[0], rows.pointer, rows.states, rows.probs)[0]
            out = np.minimum(fib, saw)
            out[empty] = 0.0
        else:
            out = np.where(empty, np.inf, saw)
        return out.reshape(shape)

    def _node(self, b: np.ndarray | tuple[np.ndarray, np.ndarray]) -> _Node:
        """The cached node of belief ``b`` ``(S,)`` (a new one the first time). Beliefs are matched
        after rounding to 1e-10, and a match's own belief is used from then on (a trial through a
        near-duplicate continues from the first copy; every bound there is computed for that copy,
        so they stay exact). Without ``cache`` every call gives a new node. When the cache would
        pass ``cache_bytes`` (beliefs and upper values; successors are kept in another
        ``cache_bytes / 2``) it is emptied: it only holds what can be recomputed."""
        if not self.cache:
            return _Node(b)
        if isinstance(b, tuple):  # (states, values): the dense key's non-zero entries
            rounded = np.round(b[1], 10)
            nonzero = rounded != 0
            key = b[0][nonzero].tobytes() + rounded[nonzero].tobytes()
        else:
            key = np.round(b, 10).tobytes()
        node = self._nodes.get(key)
        self.cache_hits += node is not None
        if node is None:
            size = (b[0].nbytes + b[1].nbytes if isinstance(b, tuple) else b.nbytes) + 8 * self._shape[0] * self._shape[1] + 200
            if self._node_bytes + size > self.cache_bytes:
                self._nodes.clear()
                self._node_bytes = self._tau_bytes = 0
            node = self._nodes[key] = _Node(b)
            self._node_bytes += size
        return node

    def _successors(self, node: _Node) -> np.ndarray:
        """``tau`` ``(A, O, S)`` of ``node``'s belief, from the cache where it was kept."""
        if node.tau is not None:
            return node.tau
        if self.sparse_beliefs:
            tau = _Rows(*self.model.successors_sparse(*node.b), self._shape[:2])
        else:
            tau = self.model.successors_numpy(node.b)
        if self.cache and self._tau_bytes + tau.nbytes <= self.cache_bytes // 2:
            node.tau = tau
            self._tau_bytes += tau.nbytes
        return tau

    def _children_upper(self, node: _Node, tau: np.ndarray, live: np.ndarray) -> np.ndarray:
        """The upper bound at ``node``'s successors ``(A, O)`` (``P(o | b, a) U(SE(b, a, o))``, zero
        where ``P = 0``): the cached value combined by ``min`` with the points added since it was
        computed (exact, the sawtooth being a min over points; a point pruned since was
        redundant, so dropping it changed nothing), or computed afresh."""
        up = self.upper
        if node.up is None or node.up_corners != up.corner_version:  # (corner values lowered since: afresh)
            value = self._sparse_upper(tau, live)
        else:
            first = up.first_index(node.up_id)
            value = node.up if first >= up.size else np.minimum(node.up, self._sparse_upper(tau, live, first))
        node.up, node.up_id, node.up_corners = value, up.next_id, up.corner_version
        return value

    def _update(self, entry: dict) -> None:
        """Back up both bounds at a trial node, reusing the child bounds computed on the way
        down and combining them with the vectors and points added since (exact: the lower
        bound is a max over vectors and the upper bound a min over points)."""
        node, tau = entry["node"], entry["tau"]
        if isinstance(tau, _Rows):
            return self._update_sparse(entry)
        b = node.b
        n_a, n_o, n_s = self._shape
        n_old = entry["n_vectors"]
        k, low = entry["k"], entry["low"]
        if self._n_vec > n_old:
            vals = (tau.reshape(-1, n_s) @ self._vec[n_old:self._n_vec].T).reshape(n_a, n_o, -1)  # (A, O, K_new)
            k_new = vals.argmax(-1)
            better = vals.max(-1) > low
            k = np.where(better, k_new + n_old, k)
        up_tau = self._children_upper(node, tau, entry["live"])
        # lower bound: point-based alpha backup at b (eq. 2.35-2.37 at one belief)
        chosen = self._vec[k]  # (A, O, S)
        cand = self._reward + self._gamma * self.model.backup_numpy(chosen)  # (A, S)
        vals = cand @ b
        a = int(vals.argmax())
        if vals[a] > float(self._lower(b[None])[0]) + 1e-12:
            self._append(cand[a:a + 1], np.array([a]))
        # upper bound: Bellman backup of the sawtooth at b
        value = float((self._reward @ b + self._gamma * up_tau.sum(-1)).max())
        since = self.upper.first_index(entry["up_b_id"])
        current = min(entry["up_b"], float(self.upper.evaluate(b[None], since)[0]))
        if value < current - 1e-12:
            corner = np.flatnonzero(b > 0)
            if corner.shape[0] == 1:  # a corner belief: its value is the corner's (lower_corner)
                self.upper.lower_corner(int(corner[0]), value)
            else:
                self.upper.add(b, value)

    def _update_sparse(self, entry: dict) -> None:
        """:meth:`_update` at a sparse belief: the lower bound over the support, and only the
        best action's alpha vector is formed (``cand[a] . b = R_a . b + gamma sum_o
        alpha_{k(a, o)} . tau[a, o]``, known from the children's lower bounds)."""
        node, rows = entry["node"], entry["tau"]
        index, values = node.b
        n_a, n_o, _ = self._shape
        n_old = entry["n_vectors"]
        k, low = entry["k"].reshape(-1), entry["low"].reshape(-1)
        if self._n_vec > n_old:
            low_new, k_new = self._max_dot(n_old, self._n_vec, rows.pointer, rows.states, rows.probs)
            better = low_new > low
            k, low = np.where(better, k_new, k), np.where(better, low_new, low)
        up_tau = self._children_upper(node, rows, entry["live"])
        reward = self._reward[:, index] @ values  # (A,)
        vals = reward + self._gamma * low.reshape(n_a, n_o).sum(1)
        a = int(vals.argmax())
        single = np.array([0, index.shape[0]], np.int64)
        if vals[a] > float(self._max_dot(0, self._n_vec, single, index, values)[0][0]) + 1e-12:
            chosen = self._vec[k.reshape(n_a, n_o)[a]]  # (O, S)
            self._append((self._reward[a] + self._gamma * self.model.backup_action_numpy(a, chosen))[None], np.array([a]))
        value = float((reward + self._gamma * up_tau.sum(-1)).max())
        since = self.upper.first_index(entry["up_b_id"])
        current = min(entry["up_b"], float(self.upper.evaluate_rows(single, index, values, since)[0]))
        if value < current - 1e-12:
            if index.shape[0] == 1:  # a corner belief (see _update)
                self.upper.lower_corner(int(index[0]), value)
            else:
                self.upper.add_sparse(index, values, value)

    def _children_lower(self, tau: np.ndarray | _Rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(P(o | b, a), max_k alpha_k . tau[a, o], argmax)``, each ``(A, O)``, at a node's
        unnormalised successors (dense ``(A, O, S)`` or sparse rows)."""
        shape = self._shape
        if isinstance(tau, _Rows):
            low, k = self._max_dot(0, self._n_vec, tau.pointer, tau.states, tau.probs)
            return tau.prob, low.reshape(shape[:2]), k.reshape(shape[:2])
        vals = (tau.reshape(-1, shape[2]) @ self._vectors.T).reshape(shape[0], shape[1], -1)
        return tau.sum(-1), vals.max(-1), vals.argmax(-1)

    def depth_limit(self, epsilon: float) -> int:
        """The most nodes a trial of precision ``epsilon`` descends: ``max_depth``, or (``None``)
        the depth past which ``eps gamma^-t`` exceeds the widest possible gap ``W``, where every
        trial stops anyway (HSVI's termination argument, Smith and Simmons 2004)."""
        if self.max_depth is not None:
            return self.max_depth
        if self._width <= epsilon:
            return 1
        return int(math.ceil(math.log(self._width / epsilon) / -math.log(self._gamma))) + 1

    def trial(self, epsilon: float, deadline: float | None = None) -> int:
        """One trial from ``b0`` with precision ``epsilon``; returns its depth. With ``deadline``
        (a :func:`time.perf_counter` value) the descent stops at the first node past it and the
        backups along the path stop there too: every backup only tightens valid bounds, so the
        bounds stay true when some are skipped."""
        gamma = self._gamma
        shape = self._shape
        path = []
        started = time.perf_counter()
        if self.sparse_beliefs:
            index = np.flatnonzero(self._b0 > 0)
            node = self._node((index, self._b0[index]))
        else:
            node = self._node(self._b0)
        threshold = epsilon
        lo, up = self.bounds()
        up_b_id = self.upper.next_id
        for _ in range(self.depth_limit(epsilon)):
            if up - lo <= threshold:
                break
            if deadline is not None and path:
                now = time.perf_counter()
                if now > deadline or (self.max_depth is None and now - started > (deadline - started) / 4):
                    break
            b = node.b
            tau = self._successors(node)  # (A, O, S) unnormalised successors (or sparse rows)
            n_vec = self._n_vec
            prob, low, k = self._children_lower(tau)  # (A, O) each
            live = np.flatnonzero(prob.reshape(-1) > 0)  # children that can occur
            up_tau = self._children_upper(node, tau, live)  # (A, O), zero where P(o | b, a) = 0
            reward = self._reward[:, b[0]] @ b[1] if isinstance(b, tuple) else self._reward @ b
            q = reward + gamma * up_tau.sum(-1)
            a = int(q.argmax())
            path.append({"node": node, "tau": tau, "live": live, "k": k, "low": low, "n_vectors": n_vec,
                         "up_b": up, "up_b_id": up_b_id})
            threshold /= gamma
            pa = prob[a]
            score = (up_tau[a] - low[a]) - pa * threshold  # unnormalised: P(o) * excess
            score = np.where(pa > 0, score, -np.inf)
            o = int(score.argmax())
            if not score[o] > 0:
                break
            p = float(pa[o])
            node = self._node(_trim(tau.child(a * shape[1] + o, p) if isinstance(tau, _Rows) else tau[a, o] / p))
            lo, up = float(low[a, o]) / p, float(up_tau[a, o]) / p
            up_b_id = self.upper.next_id
        for entry in reversed(path):
            if deadline is not None and entry is not path[0] and time.perf_counter() > deadline:
                continue  # keep b0's backup (the root) so the trial still counts
            self._update(entry)
        self._remember([entry["node"].b for entry in path])
        return len(path)

    def _remember(self, beliefs: list[np.ndarray]) -> None:
        """Append ``beliefs`` to the visited beliefs (a buffer that doubles when full)."""
        n, k = self._n_visited, len(beliefs)
        if not k:
            return
        if self.sparse_beliefs:
            self._visited_sparse.extend(b if isinstance(b, tuple) else (np.flatnonzero(b > 0), b[b > 0]) for b in beliefs)
            self._n_visited = n + k
            return
        self._visited = _with_room(self._visited, n, k)
        self._visited[n:n + k] = beliefs
        self._n_visited = n + k

    def _recent_beliefs(self, max_beliefs: int) -> np.ndarray:
        """The last ``max_beliefs`` distinct beliefs among the last ``4 max_beliefs`` visited, in
        order of their last visit ``(N, S)`` (trials at discount 0.999 cycle through a few hundred
        beliefs: a sweep would back repeats up twice)."""
        if self.sparse_beliefs:  # a list of (states, values), by the exact entries
            last: dict[bytes, int] = {}
            recent_list = self._visited_sparse[max(0, self._n_visited - 4 * max_beliefs):self._n_visited]
            for i, (index, values) in enumerate(recent_list):
                last[index.tobytes() + values.tobytes()] = i
            return [recent_list[i] for i in sorted(last.values())[-max_beliefs:]]
        recent = self._visited[max(0, self._n_visited - 4 * max_beliefs):self._n_visited]
        _, first = np.unique(recent[::-1], axis=0, return_index=True)  # each belief's last visit
        return recent[np.sort(recent.shape[0] - 1 - first)[-max_beliefs:]]  # a fresh array

    def sweep(self, max_beliefs: int = 400, chunk: int = 4_000_000, deadline: float | None = None) -> int:
        """Point-based backups of the lower bound at the most recently visited beliefs, all at
        once (vectorised over beliefs, actions and observations: thesis eq. 2.35-2.37 restricted
        to each belief); keeps the vectors that raise the bound at their belief. Returns how
        many were added. Runs in torch on CPU views of the working arrays."""
        if not self._n_visited:
            return 0
        if self.sparse_beliefs:
            return self._sweep_sparse(max_beliefs, deadline)
        pts_np = self._recent_beliefs(max_beliefs)  # (N, S)
        n_a, n_o, n_s = self._shape
        vectors = torch.from_numpy(self._vectors)
        k_n = vectors.shape[0]
        # beliefs in groups, so that the (n, A, O, S) successors stay under ``chunk`` entries
        # (RockSample[7,8]: 400 beliefs' successors would be 1 GB)
        group = max(1, chunk // max(1, n_a * n_o * max(n_s, k_n)))
        added = 0
        for first in range(0, pts_np.shape[0], group):
            part_np = pts_np[first:first + group]
            pts = torch.from_numpy(part_np)
            tau = self.model.successors_numpy(part_np)  # (n, A, O, S)
            k = torch.from_numpy((tau.reshape(-1, n_s) @ vectors.numpy().T).argmax(-1).reshape(tau.shape[:3]))
            chosen = vectors[k]  # (n, A, O, S)
            future = torch.from_numpy(self.model.backup_numpy(chosen.numpy()))  # (n, A, S)
            cand = torch.from_numpy(self._reward).unsqueeze(0) + self._gamma * future  # (n, A, S)
            vals = (cand * pts.unsqueeze(1)).sum(-1)  # (n, A)
            a = vals.argmax(1)
            new = cand[torch.arange(pts.shape[0]), a]  # (n, S)
            gain = vals.max(1).values - (pts @ vectors.T).max(-1).values
            keep = gain > 1e-9
            if bool(keep.any()):
                self._append(new[keep].numpy(), a[keep].numpy())
            added += int(keep.sum())
        return added

    def _sweep_sparse(self, max_beliefs: int, deadline: float | None = None) -> int:
        """:meth:`sweep` over sparse beliefs, one at a time (as :meth:`_update_sparse`: the value
        of each action's backup from the children's lower bounds, then the best action's vector
        only); the vectors as they were at the start, as the dense sweep."""
        n_a, n_o, _ = self._shape
        n_vec = self._n_vec
        added = 0
        for index, values in self._recent_beliefs(max_beliefs):
            if deadline is not None and time.perf_counter() > deadline:
                break  # (each backup only tightens the bound: stopping early is safe)
            rows = _Rows(*self.model.successors_sparse(index, values), self._shape[:2])
            low, k = self._max_dot(0, n_vec, rows.pointer, rows.states, rows.probs)
            vals = self._reward[:, index] @ values + self._gamma * low.reshape(n_a, n_o).sum(1)
            a = int(vals.argmax())
            single = np.array([0, index.shape[0]], np.int64)
            if vals[a] - float(self._max_dot(0, n_vec, single, index, values)[0][0]) > 1e-9:
                chosen = self._vec[k.reshape(n_a, n_o)[a]]
                self._append((self._reward[a] + self._gamma * self.model.backup_action_numpy(a, chosen))[None],
                             np.array([a]))
                added += 1
        return added

    def prune(self, deadline: float | None = None) -> None:
        """Keep the lower-bound vectors that are best at some visited belief or at ``b0``
        (passive bounded pruning, HSVI2); drop redundant upper points. With sparse beliefs a
        ``deadline`` (a :func:`time.perf_counter` value) passed while the visited beliefs are
        scanned leaves both bounds unpruned (as :meth:`sweep` stops its backups there)."""
        if self._n_visited and self.sparse_beliefs:
            n = self._n_visited
            if n > 20000:  # keep the last 20000
                del self._visited_sparse[:n - 20000]
                self._n_visited = n = 20000
            index = np.flatnonzero(self._b0 > 0)
            beliefs = self._visited_sparse + [(index, self._b0[index])]
            pointer = np.zeros(len(beliefs) + 1, np.int64)
            pointer[1:] = np.cumsum([b[0].shape[0] for b in beliefs])
            states = np.concatenate([b[0] for b in beliefs])
            probs = np.concatenate([b[1] for b in beliefs])
            best = []
            for first in range(0, len(beliefs), 256):  # in blocks, so that a deadline can stop it
                if deadline is not None and time.perf_counter() > deadline:
                    return  # (no pruning at all: every vector is a valid lower bound)
                last = min(len(beliefs), first + 256)
                best.append(self._max_dot(0, self._n_vec, pointer[first:last + 1] - pointer[first],
                                          states[pointer[first]:pointer[last]], probs[pointer[first]:pointer[last]])[1])
            best = np.unique(np.concatenate(best))
            keep = np.unique(np.concatenate([np.arange(self._shape[0]), best]))
            vec, act = self._vec[keep], self._act[keep]
            self._n_vec = keep.shape[0]
            self._vec[: self._n_vec], self._act[: self._n_vec] = vec, act
            self._vec_t[:, : self._n_vec] = self._vec_t[:, keep]
        elif self._n_visited:
            n = self._n_visited
            if n > 20000:  # keep the last 20000
                self._visited[:20000] = self._visited[n - 20000:n].copy()
                self._n_visited = n = 20000
            pts = np.concatenate([self._visited[:n], self._b0[None]])
            best = np.unique((pts @ self._vectors.T).argmax(1))
            keep = np.unique(np.concatenate([np.arange(self._shape[0]), best]))
            vec, act = self._vec[keep], self._act[keep]
            self._n_vec = keep.shape[0]
            self._vec[: self._n_vec], self._act[: self._n_vec] = vec, act
        self.upper.prune()

    # ---------------------------------------------------------------- driver
    def run(self, gap: float = 0.01, time_limit: float | None = None, max_trials: int | None = None,
            progress: bool = False, log_every: float = 1.0) -> HSVIResult:
        """Run trials until ``U(b0) - L(b0) <= gap``, ``time_limit`` seconds (of this call) or
        ``max_trials``; returns the bounds so far. ``progress`` prints bounds against time to
        stderr every ``log_every`` seconds (they are also kept in :attr:`trace`)."""
        if not gap > 0:
            raise ValueError(f"gap must be positive, got {gap}")
        if time_limit is not None and not time_limit > 0:
            raise ValueError(f"time_limit must be positive, got {time_limit}")
        start = time.perf_counter()
        deadline = None if time_limit is None else start + time_limit
        base = self.seconds
        last_log = -float("inf")
        lo, up = self.bounds()
        self._record(base, lo, up)
        converged = up - lo <= gap
        # one BLAS thread for numpy: the per-node products are tiny, and OpenBLAS's thread
        # hand-off cost 2-3x the run time on tiger.95 and 4x3.95 (torch keeps its own setting)
        with torch.no_grad(), threadpool_limits(limits=1, user_api="blas"):
            while not converged:
                elapsed = time.perf_counter() - start
                if time_limit is not None and elapsed >= time_limit:
                    break
                if max_trials is not None and self.trials >= max_trials:
                    break
                eps = max(gap, self.zeta * (up - lo))
                self.trial(eps, deadline)
                self.trials += 1
                late = deadline is not None and time.perf_counter() > deadline
                # (past the deadline no pruning: "not late and" bound only the first test before)
                if not late and ((self.prune_every and self.trials % self.prune_every == 0) or
                                 self.upper.size > self._growth * self._pruned_sizes[0] + 20 or
                                 self._n_vec > self._growth * self._pruned_sizes[1] + 20):
                    if self.sweeps:
                        self.sweep(self._sweep_beliefs, deadline=deadline)
                    self.prune(deadline=deadline)
                    self._pruned_sizes = (self.upper.size, self._vectors.shape[0])
                lo, up = self.bounds()
                converged = up - lo <= gap
                now = time.perf_counter() - start
                if now - last_log >= log_every or converged:
                    self._record(base + now, lo, up)
                    last_log = now
                    message = f"hsvi {self.pomdp.name}: {base + now:8.2f} s  trials {self.trials:6d}  [{lo:.6g}, {up:.6g}]  gap {up - lo:.4g}"
                    log.info(message)
                    if progress:
                        print(message, file=sys.stderr, flush=True)
        self.seconds = base + time.perf_counter() - start
        self._record(self.seconds, lo, up)
        return HSVIResult(lo, up, self.alpha, converged, self.seconds, self.trials, list(self.trace), self.upper.size)

    def _record(self, seconds: float, lo: float, up: float) -> None:
        if self.trace and self.trace[-1]["trials"] == self.trials:
            self.trace[-1].update(seconds=seconds, lower=lo, upper=up)
        else:
            self.trace.append({"seconds": seconds, "trials": self.trials, "lower": lo, "upper": up})


def hsvi(pomdp: TabularPOMDP, gap: float = 0.01, time_limit: float | None = None,
         max_trials: int | None = None, progress: bool = False, log_every: float = 1.0, **options: Any) -> HSVIResult:
    """Solve ``pomdp`` by HSVI to ``gap`` at ``b0`` or the time limit (see :class:`HSVI`).

    ``time_limit`` counts the setup (the belief-MDP tensors, the blind and fast informed
    bounds) as well as the trials: the fast informed bound's iterations stop at a tenth of the
    limit (near discount 1 they converge slowly; every iterate is an upper bound; a third before:
    on machine, discount 0.999, the lower bound at 20 s rose from about 220 to about 350 when
    the trials got those seconds instead, the upper bound loosened by 0.3 %), and the
    trials get what is left (at least one trial's root backup is always done).
    ``seconds`` in the result is the whole time. Returns :class:`HSVIResult` (``lower``,
    ``upper``, ``alpha``, ``converged``, ``trace``, ``policy()``); ``trace`` holds the bounds every
    ``log_every`` seconds."""
    start = time.perf_counter()
    # the fast informed bound gets at most a tenth of the limit (trials tighten the upper bound too)
    deadline = None if time_limit is None else start + time_limit / 10
    # its policy-iteration start may take up to a third (it is cheap, but a cut one is loose)
    mdp_deadline = None if time_limit is None else start + time_limit / 3
    solver = HSVI(pomdp, deadline=deadline, mdp_deadline=mdp_deadline, **options)
    setup = time.perf_counter() - start
    solver.seconds = setup
    left = None if time_limit is None else max(time_limit - setup, 1e-9)
    return solver.run(gap=gap, time_limit=left, max_trials=max_trials, progress=progress, log_every=log_every)
