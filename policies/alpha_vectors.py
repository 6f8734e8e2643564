"""Alpha-vector value functions (thesis 2.6.3, eq. 2.27): ``V(b) = max_k b . alpha_k``.

:class:`AlphaVectors` holds the vectors ``(K, S)`` and the action of each ``(K,)``, evaluates
batches of beliefs, gives the greedy action (a policy usable as
``BeliefAgent(pomdp, alpha.action)``), prunes, and reads and writes pomdp-solve's ``.alpha``
format: for each vector an action line (an integer) and a line of ``S`` numbers, the entries
separated by blank lines.

Pruning (thesis 2.6.3: "pruning can be performed by solving a linear program"):
:func:`pointwise_dominated` removes duplicates and vectors dominated state by state,
:func:`prune` removes every vector that is not strictly best at some belief, by the witness
linear program of Cassandra (1998) in Lark's filtering form (vectors found best by more than
the tolerance at sampled beliefs are kept without a linear program). With two states no linear
program is needed: the useful vectors are the lines of the upper envelope over the interval
``b(1) in [0, 1]``, found by a sorted sweep (:func:`_upper_envelope_2`).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linprog
from torch import Tensor

from ignota.models.atomic import write_text_atomic

__all__ = ["AlphaVectors", "PruneInterrupted", "pointwise_dominated", "pair_dominated", "prune", "find_witness", "read_alpha", "write_alpha"]


class PruneInterrupted(Exception):
    """:func:`prune` reached its ``deadline`` before it finished (nothing is returned: the
    caller keeps what it had before the call)."""


@dataclass(frozen=True, eq=False)
class AlphaVectors:
    """A piecewise-linear convex value function.

    Parameters
    ----------
    vectors : Tensor, shape ``(K, S)``, K >= 1
    actions : LongTensor, shape ``(K,)``, the action that starts the plan of each vector
    """

    vectors: Tensor
    actions: Tensor

    def __post_init__(self) -> None:
        v = torch.as_tensor(self.vectors)
        if not v.is_floating_point():
            v = v.to(torch.get_default_dtype())
        a = torch.as_tensor(self.actions, dtype=torch.long, device=v.device)
        if v.dim() != 2 or v.shape[0] == 0:
            raise ValueError(f"vectors must have shape (K, S) with K >= 1, got {tuple(v.shape)}")
        if a.shape != (v.shape[0],):
            raise ValueError(f"actions must have shape (K={v.shape[0]},), got {tuple(a.shape)}")
        if not torch.isfinite(v).all():
            raise ValueError("alpha vectors must be finite")
        object.__setattr__(self, "vectors", v)
        object.__setattr__(self, "actions", a)

    def __len__(self) -> int:
        return self.vectors.shape[0]

    @property
    def num_states(self) -> int:
        return self.vectors.shape[1]

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "AlphaVectors":
        return AlphaVectors(self.vectors.to(device=device, dtype=dtype), self.actions.to(device=device))

    def _beliefs(self, beliefs) -> Tensor:
        b = torch.as_tensor(beliefs, dtype=self.vectors.dtype, device=self.vectors.device)
        if b.shape[-1:] != (self.num_states,):
            raise ValueError(f"beliefs must have shape (..., S={self.num_states}), got {tuple(b.shape)}")
        return b

    def values(self, beliefs: Tensor) -> Tensor:
        """``V(b) = max_k b . alpha_k`` for ``beliefs`` of shape ``batch_shape + (S,)``; returns
        ``batch_shape``. Positively homogeneous: unnormalised beliefs give scaled values."""
        return (self._beliefs(beliefs) @ self.vectors.T).max(-1).values

    def best(self, beliefs: Tensor) -> Tensor:
        """Index of the maximising vector, shape ``batch_shape`` (ties: lowest index)."""
        return (self._beliefs(beliefs) @ self.vectors.T).argmax(-1)

    def action(self, belief: Tensor) -> int:
        """The greedy action at one belief ``(S,)`` (the lower-bound policy of HSVI)."""
        return int(self.actions[self.best(belief)].item())

    __call__ = values

    def pruned(self, tolerance: float = 1e-9, beliefs: Tensor | None = None) -> "AlphaVectors":
        """The same value function without dominated vectors (:func:`prune`)."""
        keep = prune(self.vectors, tolerance=tolerance, beliefs=beliefs)
        return AlphaVectors(self.vectors[keep], self.actions[keep])

    def write(self, path: str | os.PathLike) -> None:
        write_alpha(self, path)

    @classmethod
    def read(cls, path: str | os.PathLike, num_states: int | None = None) -> "AlphaVectors":
        return read_alpha(path, num_states)


# --------------------------------------------------------------------------- pruning
def pointwise_dominated(vectors: Tensor, tolerance: float = 1e-12) -> Tensor:
    """Mask ``(K,)`` of vectors dominated state by state by another (``beta >= alpha - tol``
    everywhere), duplicates counted once (the first copy survives)."""
    v = vectors
    k = v.shape[0]
    ge = (v.unsqueeze(0) >= v.unsqueeze(1) - tolerance).all(-1)  # ge[i, j]: v_j >= v_i
    eq = ge & ge.T
    idx = torch.arange(k, device=v.device)
    strictly = ge & ~eq
    earlier_equal = eq & (idx.unsqueeze(0) < idx.unsqueeze(1))  # j < i, equal
    return (strictly | earlier_equal).any(1)


def pair_dominated(candidates: Tensor, others: Tensor, tolerance: float = 1e-9,
                   max_elements: int = 4_000_000) -> Tensor:
    """Mask ``(C,)``: candidate ``c`` lies below some mixture ``l beta_i + (1 - l) beta_j`` of two
    rows of ``others`` ``(K, S)`` (within ``tolerance``) everywhere.

    A sufficient test for LP dominance without a linear program, vectorised over candidates and
    pairs (chunked to ``max_elements``). By the LP dual of :func:`find_witness` (a candidate is
    dominated iff some convex combination of ``others`` is pointwise above it, with at most
    ``S`` rows needed) it is exact for two states.
    """
    c_n, k = candidates.shape[0], others.shape[0]
    out = torch.zeros(c_n, dtype=torch.bool, device=candidates.device)
    if k == 0 or c_n == 0:
        return out
    d = (others.unsqueeze(1) - others.unsqueeze(0))  # (K, K, S): beta_i - beta_j
    pos, neg, zero = d > 0, d < 0, d == 0
    safe = torch.where(zero, torch.ones_like(d), d)
    chunk = max(1, max_elements // max(1, k * k * others.shape[1]))
    for start in range(0, c_n, chunk):
        c = candidates[start:start + chunk]
        e = others.unsqueeze(0).unsqueeze(0) - c[:, None, None, :] + tolerance  # (C, 1, K, S): beta_j - c
        e = e.expand(-1, k, -1, -1)
        ratio = -e / safe  # lambda bound per state
        inf = torch.tensor(float("inf"), dtype=d.dtype, device=d.device)
        lo = torch.where(pos, ratio, -inf).amax(-1).clamp(min=0.0)
        hi = torch.where(neg, ratio, inf).amin(-1).clamp(max=1.0)
        ok = torch.where(zero, e >= 0, torch.ones_like(zero)).all(-1)
        out[start:start + chunk] = ((lo <= hi) & ok).flatten(1).any(1)
    return out


def _local_pair_dominated(candidates: Tensor, others: Tensor, points: Tensor, tolerance: float,
                          neighbours: int = 8) -> Tensor:
    """:func:`pair_dominated` restricted, per candidate, to pairs among the ``neighbours`` rows of
    ``others`` that are best at the sample point where the candidate comes closest to their
    upper surface (the dominating pair, when there is one, usually lies there). Sound, not
    complete; vectorised over candidates: ``(C, m, m, S)``."""
    m = min(neighbours, others.shape[0])
    surface = (points @ others.T).max(1).values  # (P,)
    closest = (candidates @ points.T - surface).argmax(1)  # (C,)
    top = (points[closest] @ others.T).topk(m, dim=1).indices  # (C, m)
    w = others[top]  # (C, m, S)
    d = w.unsqueeze(2) - w.unsqueeze(1)  # (C, m, m, S): w_i - w_j
    e = (w - candidates.unsqueeze(1) + tolerance).unsqueeze(1).expand(-1, m, -1, -1)  # w_j - c
    pos, neg, zero = d > 0, d < 0, d == 0
    ratio = -e / torch.where(zero, torch.ones_like(d), d)
    inf = torch.tensor(float("inf"), dtype=d.dtype, device=d.device)
    lo = torch.where(pos, ratio, -inf).amax(-1).clamp(min=0.0)
    hi = torch.where(neg, ratio, inf).amin(-1).clamp(max=1.0)
    ok = torch.where(zero, e >= 0, torch.ones_like(zero)).all(-1)
    return ((lo <= hi) & ok).flatten(1).any(1)


def _ascent_beliefs(candidates: Tensor, others: Tensor, points: Tensor, steps: int = 40) -> Tensor:
    """Beliefs ``(M, S)`` where a candidate ``(C, S)`` beats every row of ``others`` ``(K, S)``,
    found by exponentiated-gradient ascent of ``b . c - max_k b . beta_k`` over the simplex from
    the sample point ``points`` ``(P, S)`` where it comes closest (a heuristic: it may miss a
    witness, never invents one; the caller keeps only vectors strictly best at what it returns)."""
    surface = (points @ others.T).max(1).values
    b = points[(candidates @ points.T - surface).argmax(1)].clamp(min=1e-12)  # (C, S)
    b = b / b.sum(1, keepdim=True)
    scale = float((others.amax(0) - others.amin(0)).max().clamp(min=1e-12))
    eta = 4.0 / scale
    best_gap = torch.full((candidates.shape[0],), -float("inf"), dtype=b.dtype, device=b.device)
    best_b = b.clone()
    for _ in range(steps):
        vals = b @ others.T  # (C, K)
        mx, arg = vals.max(1)
        gap = (b * candidates).sum(1) - mx
        better = gap > best_gap
        best_gap = torch.where(better, gap, best_gap)
        best_b[better] = b[better]
        b = b * torch.exp(eta * (candidates - others[arg]))
        b = b / b.sum(1, keepdim=True)
    return best_b[best_gap > 0]


def find_witness(alpha: np.ndarray, others: np.ndarray, tolerance: float = 1e-9) -> np.ndarray | None:
    """A belief where ``alpha`` beats every row of ``others`` by more than ``tolerance``, or None.

    The linear program of Cassandra (1998): maximise ``delta`` subject to
    ``b . (alpha - beta) >= delta`` for every ``beta`` in ``others``, ``b`` in the simplex.
    """
    s = alpha.shape[0]
    if others.shape[0] == 0:
        b = np.zeros(s)
        b[int(np.argmax(alpha))] = 1.0
        return b
    c = np.zeros(s + 1)
    c[-1] = -1.0
    a_ub = np.hstack([others - alpha, np.ones((others.shape[0], 1))])
    a_eq = np.zeros((1, s + 1))
    a_eq[0, :s] = 1.0
    res = linprog(c, A_ub=a_ub, b_ub=np.zeros(others.shape[0]), A_eq=a_eq, b_eq=[1.0],
                  bounds=[(0, None)] * s + [(None, None)], method="highs")
    if res.status != 0:
        raise RuntimeError(f"witness linear program failed: {res.message}")
    if -res.fun > tolerance:
        b = np.clip(res.x[:s], 0.0, None)
        return b / b.sum()
    return None


def _upper_envelope_2(vectors: Tensor, tolerance: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Exact pruning of a two-state set without linear programs (the belief simplex is the
    interval ``x = b(1)`` in ``[0, 1]`` and each vector the line ``v_0 + (v_1 - v_0) x``).

    The upper envelope over the real line is found by a sorted sweep (the convex-hull trick;
    lines of equal slope keep the highest, the lowest index among exact duplicates; lines that
    only touch the envelope at a point are dropped), after qhull (``scipy.spatial.ConvexHull`` of
    the dual points ``(slope, intercept)``) has removed the lines that cannot be on it. The lines
    whose envelope interval misses ``[0, 1]`` are dropped, and then, smallest first, every line
    whose margin ``max_x f_i(x) - max(f_prev(x), f_next(x))`` over ``[0, 1]`` against its
    surviving neighbours is at most ``tolerance`` (the witness LP's criterion, :func:`find_witness`).

    Returns the kept row indices (ordered by slope) and their witness positions ``x`` (the
    argmax of the margin), both ``(H,)``.
    """
    v = vectors.detach().cpu().numpy().astype(np.float64, copy=False)
    k = v.shape[0]
    c = v[:, 0].copy()
    m = v[:, 1] - v[:, 0]
    cand = np.arange(k)
    if k > 32:
        pts = np.stack([m, c], 1)
        try:
            from scipy.spatial import ConvexHull, QhullError
            cand = np.sort(ConvexHull(pts).vertices)
        except (QhullError, ValueError):  # all points collinear or too few distinct ones
            cand = np.arange(k)
    # sort by slope, then intercept descending, then index
    order = cand[np.lexsort((cand, -c[cand], m[cand]))]
    stack: list[int] = []
    ms, cs = m.tolist(), c.tolist()
    for i in order.tolist():
        mi, ci = ms[i], cs[i]
        if stack and ms[stack[-1]] == mi:
            continue  # the top has the same slope and an intercept at least as high
        while len(stack) >= 2:
            a, b = stack[-2], stack[-1]
            # b is never strictly above both a and i when x(a, i) <= x(a, b)
            if (cs[a] - ci) * (ms[b] - ms[a]) <= (cs[a] - cs[b]) * (mi - ms[a]):
                stack.pop()
            else:
                break
        stack.append(i)
    h = np.asarray(stack, dtype=np.int64)
    if h.size > 1:  # drop lines whose envelope interval misses [0, 1]
        hm, hc = m[h], c[h]
        x = (hc[:-1] - hc[1:]) / (hm[1:] - hm[:-1])  # breakpoints, increasing
        left = np.concatenate([[-np.inf], x])
        right = np.concatenate([x, [np.inf]])
        h = h[(right > 0.0) & (left < 1.0)]
    h = h.tolist()

    def margins(h: list[int]) -> tuple[np.ndarray, np.ndarray]:
        n = len(h)
        if n == 1:
            return np.array([np.inf]), np.array([0.5 if m[h[0]] == 0 else float(m[h[0]] > 0)])
        hm, hc = m[h], c[h]
        pm = np.concatenate([[np.nan], hm[:-1]]); pc = np.concatenate([[np.nan], hc[:-1]])
        nm = np.concatenate([hm[1:], [np.nan]]); nc = np.concatenate([hc[1:], [np.nan]])
        with np.errstate(divide="ignore", invalid="ignore"):
            xpn = np.clip((pc - nc) / (nm - pm), 0.0, 1.0)
        xs = np.stack([np.zeros(n), np.ones(n), np.where(np.isnan(xpn), 0.0, xpn)], 1)  # (n, 3)
        fi = hc[:, None] + hm[:, None] * xs
        fp = np.where(np.isnan(pm)[:, None], -np.inf, pc[:, None] + pm[:, None] * xs)
        fn = np.where(np.isnan(nm)[:, None], -np.inf, nc[:, None] + nm[:, None] * xs)
        d = fi - np.maximum(fp, fn)
        j = d.argmax(1)
        return d[np.arange(n), j], xs[np.arange(n), j]

    while True:
        mg, wx = margins(h)
        worst = int(mg.argmin())
        if len(h) == 1 or mg[worst] > tolerance:
            return np.asarray(h, dtype=np.int64), wx
        h.pop(worst)


#: above this many states the simplex corners are left out of the sample points (an (S, S)
#: identity is 1.3 GB at S = 12,800); the points only seed the pruning, the LPs decide
MAX_CORNER_STATES = 2048


def _sample_beliefs(num_states: int, dtype, device, count: int = 256) -> Tensor:
    """Corners (up to :data:`MAX_CORNER_STATES` states), centre and ``count`` fixed Dirichlet(1)
    points of the simplex (seeded: the same points every call)."""
    corners = torch.eye(num_states if num_states <= MAX_CORNER_STATES else 0, num_states, dtype=dtype)
    centre = torch.full((1, num_states), 1.0 / num_states, dtype=dtype)
    g = torch.Generator().manual_seed(num_states)
    e = -torch.log(torch.rand(count, num_states, generator=g, dtype=dtype))
    return torch.cat([corners, centre, e / e.sum(1, keepdim=True)]).to(device)


def prune(vectors: Tensor, tolerance: float = 1e-9, beliefs: Tensor | None = None,
          return_witnesses: bool = False, deadline: float | None = None) -> Tensor | tuple[Tensor, Tensor]:
    """Indices (sorted LongTensor) of a minimal subset of ``vectors`` ``(K, S)`` with the same
    upper surface over the belief simplex (thesis 2.6.3, the ``prune`` of eq. 2.37).

    Two states: the exact upper envelope of lines by a sorted sweep, no linear program
    (:func:`_upper_envelope_2`). Otherwise Lark's filtering: vectors that are best at the simplex corners, its centre, fixed random
    points or the optional ``beliefs`` ``(N, S)`` are kept; the rest are dropped when a kept
    vector or a mixture of two (:func:`pair_dominated`) lies above them; witness beliefs are
    sought for the rest by mirror ascent (:func:`_ascent_beliefs`, no LP), and the remaining ones are tested by
    :func:`find_witness` against the kept set; where a witness belief is found, the best
    remaining candidate there is kept. Vectors within ``tolerance`` of the surface everywhere
    are dropped. With ``return_witnesses`` also returns the beliefs ``(M, S)`` at which kept
    vectors were found best (to seed the next call). ``deadline`` (a :func:`time.perf_counter`
    value) is checked before each linear program: past it :class:`PruneInterrupted` is raised.
    """
    k_all, s = vectors.shape
    if k_all <= 1:
        idx = torch.arange(k_all, device=vectors.device)
        return (idx, vectors.new_zeros(0, s)) if return_witnesses else idx
    v = vectors
    if s == 2:
        rows, x = _upper_envelope_2(v, tolerance)
        order = torch.as_tensor(rows, dtype=torch.long, device=v.device)
        if not return_witnesses:
            return torch.sort(order).values
        xt = torch.as_tensor(x, dtype=v.dtype, device=v.device)
        witnesses = torch.stack([1.0 - xt, xt], 1)
        order, perm = torch.sort(order)
        return order, witnesses[perm]
    return _lark_prune(v, tolerance, beliefs, return_witnesses, deadline)


def _lark_prune(v: Tensor, tolerance: float, beliefs: Tensor | None, return_witnesses: bool,
                deadline: float | None = None):
    """Lark's filter with witness linear programs (the body of :func:`prune` for any ``S``, given
    at least two vectors)."""
    k_all, s = v.shape
    points = _sample_beliefs(s, v.dtype, v.device)
    if beliefs is not None and beliefs.numel():
        points = torch.cat([points, beliefs.to(dtype=v.dtype, device=v.device)])
    # a vector is certainly useful where it beats every other by more than the tolerance (a
    # vector merely tied for best at a sample point may be weakly dominated: it goes to the LP)
    top = (points @ v.T).topk(2, dim=1)
    strict = top.values[:, 0] - top.values[:, 1] > tolerance
    points = points[strict]
    best = top.indices[strict, 0]
    kept_t, first = torch.unique(best, return_inverse=True)
    kept = kept_t.tolist()
    witness_rows = [points[(first == i).nonzero()[0, 0]] for i in range(len(kept))]
    mask = torch.ones(k_all, dtype=torch.bool, device=v.device)
    mask[kept_t] = False
    rest = torch.nonzero(mask).squeeze(1)
    if rest.numel():
        w = v[kept_t]
        single = (w.unsqueeze(0) >= v[rest].unsqueeze(1) - tolerance).all(-1).any(1)
        rest = rest[~single]
    if rest.numel() and kept_t.numel():
        rest = rest[~_local_pair_dominated(v[rest], v[kept_t], points, tolerance)]
    if rest.numel() and kept_t.numel():
        # most remaining candidates are useful: look for their witness beliefs by mirror ascent
        # (vectorised over candidates) before any LP; the strict best at a belief found is kept
        found = _ascent_beliefs(v[rest], v[kept_t], points)
        if found.shape[0]:
            top = (found @ v.T).topk(2, dim=1)
            ok = top.values[:, 0] - top.values[:, 1] > tolerance
            new_best, where = top.indices[ok, 0], found[ok]
            for b_idx, row in zip(new_best.tolist(), where):
                if b_idx not in kept:
                    kept.append(b_idx)
                    witness_rows.append(row)
            kept_set = set(kept)
            rest_list = [i for i in rest.tolist() if i not in kept_set]
            rest = torch.tensor(rest_list, dtype=torch.long, device=v.device)
    vn = v.detach().cpu().numpy()
    lp_points = _sample_beliefs(s, v.dtype, v.device)
    candidates = rest.tolist()
    while candidates:
        if deadline is not None and time.perf_counter() > deadline:
            raise PruneInterrupted(f"pruning stopped at its deadline with {len(candidates)} candidates left")
        i = candidates.pop()
        kv = v[kept]
        if bool((kv >= v[i] - tolerance).all(-1).any()) or (
                bool(kept) and bool(_local_pair_dominated(v[i:i + 1], kv, lp_points, tolerance)[0])):
            continue
        witness = find_witness(vn[i], vn[kept], tolerance)
        if witness is None:
            continue
        pool = candidates + [i]
        score = vn[pool] @ witness
        # ties at the witness go to the highest value at the centre: a vector weakly dominated
        # by another tied one is never chosen
        tied = np.flatnonzero(score == score.max())
        j = pool[int(tied[np.argmax(vn[pool][tied].sum(1))])]
        if j != i:
            candidates.remove(j)
            candidates.append(i)
        kept.append(j)
        witness_rows.append(torch.as_tensor(witness, dtype=v.dtype, device=v.device))
    order = torch.tensor(kept, dtype=torch.long, device=v.device)
    if not return_witnesses:
        return torch.sort(order).values
    return torch.sort(order).values, torch.stack(witness_rows)


# --------------------------------------------------------------------------- .alpha files
def write_alpha(alpha: AlphaVectors, path: str | os.PathLike) -> None:
    """Write pomdp-solve's ``.alpha`` format atomically (17 significant digits)."""
    path = Path(path)
    lines = []
    for a, vec in zip(alpha.actions.tolist(), alpha.vectors.detach().cpu().tolist()):
        lines.append(str(int(a)))
        lines.append(" ".join(repr(float(x)) for x in vec))
        lines.append("")
    write_text_atomic(path, "\n".join(lines))


def read_alpha(path: str | os.PathLike, num_states: int | None = None) -> AlphaVectors:
    """Read pomdp-solve's ``.alpha`` format; errors name the file and line.

    Each vector is an action line (a non-negative integer) followed by its values, which may
    continue over several lines until ``num_states`` numbers are read (with ``num_states``
    None, one line); blank lines separate vectors.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    actions: list[int] = []
    vectors: list[list[float]] = []
    current: list[float] | None = None
    current_line = 0
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if current is None:
            tokens = line.split()
            if len(tokens) != 1:
                raise ValueError(f"{path}:{number}: expected an action line (one integer), got {raw.strip()!r}")
            try:
                action = int(tokens[0])
            except ValueError:
                raise ValueError(f"{path}:{number}: expected an integer action, got {tokens[0]!r}") from None
            if action < 0:
                raise ValueError(f"{path}:{number}: action must be non-negative, got {action}")
            actions.append(action)
            current, current_line = [], number
            continue
        for token in line.split():
            try:
                value = float(token)
            except ValueError:
                raise ValueError(f"{path}:{number}: expected a number, got {token!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"{path}:{number}: value {token!r} is not finite")
            current.append(value)
        expected = num_states if num_states is not None else (len(vectors[0]) if vectors else len(current))
        if len(current) > expected:
            raise ValueError(f"{path}:{number}: vector has {len(current)} entries, expected {expected}")
        if len(current) == expected:
            vectors.append(current)
            current = None
    if current is not None:
        expected = num_states if num_states is not None else (len(vectors[0]) if vectors else "some")
        raise ValueError(f"{path}:{current_line}: vector for the action on this line is incomplete "
                         f"({len(current)} of {expected} entries)")
    if not vectors:
        raise ValueError(f"{path}: no alpha vectors found")
    return AlphaVectors(torch.tensor(vectors, dtype=torch.get_default_dtype()), torch.tensor(actions))
