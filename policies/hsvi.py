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
is what makes it cheap on the sparse beliefs of navigation problems.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch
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
                        max_iterations: int = 100_000, deadline: float | None = None) -> Tensor:
    """The fast informed bound ``Q[a, s]`` ``(A, S)`` (Hauskrecht 2000):
    ``Q(a, s) = R(a, s) + gamma sum_o max_a' sum_s' T(s, a, s') O(a, s', o) Q(a', s')``.

    Started from the MDP Q-values by policy iteration
    (:func:`ignota.policies.value_iteration.policy_iteration`, so any discount below 1 works),
    raised by their Bellman-residual margin so that they are an upper bound whether or not
    they converged, and iterated; the operator is monotone and maps upper bounds to upper
    bounds, so every iterate is an upper bound on ``V*``: stopping early at ``deadline`` (a
    :func:`time.perf_counter` value) or ``max_iterations`` leaves a valid, looser bound."""
    from .value_iteration import mdp_upper_margin, policy_iteration

    mdp = policy_iteration(pomdp, deadline=deadline)
    gamma = model.discount
    margin = mdp_upper_margin(mdp)
    q = (mdp.q_values.to(dtype=model.dtype, device=model.device) + margin) * model.live.to(model.dtype)
    for _ in range(max_iterations):
        if deadline is not None and time.perf_counter() > deadline:
            break
        # future[a, o, s] = max_a' sum_s' dyn[a, o, s, s'] Q[a', s'] (backup_vectors: (A, O, A', S))
        future = model.backup_vectors(q).max(2).values
        new = model.reward + gamma * future.sum(1)
        change = float((q - new).abs().max())
        q = torch.minimum(q, new)
        if change < tolerance:
            break
    return q


class SawtoothUpperBound:
    """Sawtooth interpolation over belief points (Hauskrecht 2000), an upper bound on ``V*``.

    ``U(b) = c . b + min(0, min_i phi_i(b) (v_i - c . b_i))`` with corner values ``c`` ``(S,)``;
    positively homogeneous, so unnormalised beliefs may be passed. Points are stored in
    preallocated CPU numpy arrays (float64 as ``corners``) that double when full: the solver's
    per-node evaluations are on a handful of beliefs, where torch's per-operation overhead
    dominated; :meth:`__call__` takes and returns tensors on ``corners``' device (CUDA
    included), :meth:`evaluate` works on numpy arrays. Large batches go through torch on
    zero-copy CPU views (the support-filtered path below).
    """

    def __init__(self, corners: Tensor, capacity: int = 256):
        self.corners = corners
        c = corners.detach().cpu().numpy()
        self._c = c
        n_s = c.shape[0]
        self._points = np.zeros((capacity, n_s), c.dtype)
        # stored state-major, (S, capacity), so that the min over states in the sawtooth is an
        # elementwise minimum of contiguous slabs (numpy reduces a short last axis slowly)
        self._inv = np.zeros((n_s, capacity), c.dtype)  # 1/b_i(s) where positive, else 0
        self._mask = np.zeros((n_s, capacity), c.dtype)  # 0 where b_i(s) > 0, else inf
        self._delta = np.zeros(capacity, c.dtype)  # v_i - c . b_i  (<= 0)
        self._support = np.zeros((capacity, n_s), c.dtype)  # 1 where b_i(s) > 0
        self.size = 0

    def _out(self, array: np.ndarray) -> Tensor:
        return torch.from_numpy(np.array(array)).to(self.corners.device)

    @property
    def points(self) -> Tensor:
        return self._out(self._points[: self.size])

    @property
    def values_at_points(self) -> Tensor:
        n = self.size
        return self._out(self._delta[:n] + self._points[:n] @ self._c)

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

    def add(self, belief: Tensor | np.ndarray, value: float) -> None:
        """Add the point ``belief`` ``(S,)`` with upper value ``value``."""
        if isinstance(belief, Tensor):
            belief = belief.detach().cpu().numpy()
        if self.size == self._points.shape[0]:
            grow = lambda t, axis=0: np.concatenate([t, np.zeros_like(t)], axis=axis)  # noqa: E731
            self._points, self._delta, self._support = map(grow, (self._points, self._delta, self._support))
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
        self.size += 1

    def keep(self, index: Tensor | np.ndarray) -> None:
        """Keep only the points ``index`` (integer indices)."""
        index = index.cpu().numpy() if isinstance(index, Tensor) else np.asarray(index)
        k = index.shape[0]
        for name in ("_points", "_delta", "_support"):
            t = getattr(self, name)
            t[:k] = t[index]
        for name in ("_inv", "_mask"):
            t = getattr(self, name)
            t[:, :k] = t[:, index]
        self.size = k

    def prune(self) -> int:
        """Drop points whose value the other points' interpolation already reaches; returns the
        number dropped."""
        n = self.size
        if n < 2:
            return 0
        pts = self._points[:n]
        base = pts @ self._c
        vals = self._delta[:n] + base
        keep = np.ones(n, dtype=bool)
        # (n, n): point j's bound at point i, chunked over i to bound the (rows, n, S) temporary
        others = np.empty((n, n), pts.dtype)
        rows = max(1, 4_000_000 // max(1, n * pts.shape[1]))
        for first in range(0, n, rows):
            phi = (pts[first:first + rows].T[:, :, None] * self._inv[:, None, :n] + self._mask[:, None, :n]).min(0)
            others[first:first + rows] = phi * self._delta[None, :n]
        np.fill_diagonal(others, 0.0)
        # point i is redundant when some other point's sawtooth reaches its value
        redundant = (base + others.min(1)) <= vals + 1e-12
        # of two mutually redundant (identical) points keep the first
        nearest = others.argmin(1)
        for i in np.flatnonzero(redundant).tolist():
            j = int(nearest[i])
            if redundant[j] and keep[j] and j > i and bool(np.all(np.abs(pts[i] - pts[j]) <= 1e-8 + 1e-5 * np.abs(pts[j]))):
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
    max_depth : cap on the trial depth
    prune_every : prune both bounds every this many trials (and whenever they grew by 30 %)
    sweeps : before each pruning, back the lower bound up at the last 400 visited beliefs in one
        batch (:meth:`sweep`)
    deadline : a :func:`time.perf_counter` value by which setup must end: the fast informed
        bound's iterations stop there (every iterate is an upper bound), so a time limit counts
        the setup too (:func:`hsvi` passes it)
    """

    def __init__(self, pomdp: TabularPOMDP, zeta: float = 0.5, max_depth: int = 500, prune_every: int = 50,
                 sweeps: bool = True, deadline: float | None = None):
        if not 0.0 < pomdp.discount < 1.0:
            raise ValueError(f"HSVI needs a discount in (0, 1), got {pomdp.discount}")
        if not 0.0 < zeta <= 1.0:
            raise ValueError(f"zeta must lie in (0, 1], got {zeta}")
        self.pomdp = pomdp
        self.model = BeliefMDP.from_pomdp(pomdp)
        self.zeta = zeta
        self.max_depth = int(max_depth)
        self.prune_every = int(prune_every)
        self.sweeps = bool(sweeps)
        self.b0 = live_belief(pomdp, pomdp.initial_belief)
        blind = blind_lower_bound(self.model)
        self.fib = fast_informed_bound(pomdp, self.model, deadline=deadline)
        self.upper = SawtoothUpperBound(self.fib.max(0).values)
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
        self.trials = 0
        self.trace: list[dict] = []
        self.seconds = 0.0
        self._visited = np.zeros((1024, m.num_states), self._b0.dtype)  # the first _n_visited rows
        self._n_visited = 0
        self._pruned_sizes = (0, 0)

    # ---------------------------------------------------------------- bounds
    @property
    def _vectors(self) -> np.ndarray:
        return self._vec[: self._n_vec]

    def _append(self, vectors: np.ndarray, actions: np.ndarray) -> None:
        n, k = self._n_vec, vectors.shape[0]
        self._vec, self._act = _with_room(self._vec, n, k), _with_room(self._act, n, k)
        self._vec[n:n + k], self._act[n:n + k] = vectors, actions
        self._n_vec = n + k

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
        flat = tau.reshape(-1, tau.shape[-1])[live]
        if start == 0:
            out = np.zeros(tau.shape[0] * tau.shape[1], tau.dtype)
            out[live] = self._upper(flat)
        else:
            out = np.full(tau.shape[0] * tau.shape[1], np.inf, tau.dtype)
            out[live] = self.upper.evaluate(flat, start)
        return out.reshape(tau.shape[:2])

    def _update(self, node: dict) -> None:
        """Back up both bounds at a trial node, reusing the child bounds computed on the way
        down and combining them with the vectors and points added since (exact: the lower
        bound is a max over vectors and the upper bound a min over points)."""
        b, tau = node["b"], node["tau"]
        n_a, n_o, n_s = self._shape
        n_old = node["n_vectors"]
        k, low = node["k"], node["low"]
        if self._n_vec > n_old:
            vals = (tau.reshape(-1, n_s) @ self._vec[n_old:self._n_vec].T).reshape(n_a, n_o, -1)  # (A, O, K_new)
            k_new = vals.argmax(-1)
            better = vals.max(-1) > low
            k = np.where(better, k_new + n_old, k)
        up_tau = np.minimum(node["up"], self._sparse_upper(tau, node["live"], start=node["n_points"]))
        # lower bound: point-based alpha backup at b (eq. 2.35-2.37 at one belief)
        chosen = self._vec[k]  # (A, O, S)
        cand = self._reward + self._gamma * self.model.backup_numpy(chosen)  # (A, S)
        vals = cand @ b
        a = int(vals.argmax())
        if vals[a] > float(self._lower(b[None])[0]) + 1e-12:
            self._append(cand[a:a + 1], np.array([a]))
        # upper bound: Bellman backup of the sawtooth at b
        value = float((self._reward @ b + self._gamma * up_tau.sum(-1)).max())
        current = min(node["up_b"], float(self.upper.evaluate(b[None], node["n_points_b"])[0]))
        if value < current - 1e-12:
            self.upper.add(b, value)

    def trial(self, epsilon: float, deadline: float | None = None) -> int:
        """One trial from ``b0`` with precision ``epsilon``; returns its depth. With ``deadline``
        (a :func:`time.perf_counter` value) the descent stops at the first node past it and the
        backups along the path stop there too: every backup only tightens valid bounds, so the
        bounds stay true when some are skipped."""
        gamma = self._gamma
        shape = self._shape
        path = []
        b = self._b0
        threshold = epsilon
        lo, up = self.bounds()
        n_points_b = self.upper.size
        for _ in range(self.max_depth):
            if up - lo <= threshold:
                break
            if deadline is not None and path and time.perf_counter() > deadline:
                break
            tau = self.model.successors_numpy(b)  # (A, O, S) unnormalised successors
            prob = tau.sum(-1)
            n_vec, n_pts = self._n_vec, self.upper.size
            vals = (tau.reshape(-1, shape[2]) @ self._vectors.T).reshape(shape[0], shape[1], -1)
            k = vals.argmax(-1)  # (A, O)
            low = vals.max(-1)
            live = np.flatnonzero(prob.reshape(-1) > 0)  # children that can occur
            up_tau = self._sparse_upper(tau, live)  # (A, O), zero where P(o | b, a) = 0
            q = self._reward @ b + gamma * up_tau.sum(-1)
            a = int(q.argmax())
            path.append({"b": b, "tau": tau, "live": live, "k": k, "low": low, "up": up_tau, "n_vectors": n_vec,
                         "n_points": n_pts, "up_b": up, "n_points_b": n_points_b})
            threshold /= gamma
            pa = prob[a]
            score = (up_tau[a] - low[a]) - pa * threshold  # unnormalised: P(o) * excess
            score = np.where(pa > 0, score, -np.inf)
            o = int(score.argmax())
            if not score[o] > 0:
                break
            p = float(pa[o])
            b = tau[a, o] / p
            lo, up = float(low[a, o]) / p, float(up_tau[a, o]) / p
            n_points_b = n_pts
        for node in reversed(path):
            if deadline is not None and node is not path[0] and time.perf_counter() > deadline:
                continue  # keep b0's backup (the root) so the trial still counts
            self._update(node)
        self._remember([node["b"] for node in path])
        return len(path)

    def _remember(self, beliefs: list[np.ndarray]) -> None:
        """Append ``beliefs`` to the visited beliefs (a buffer that doubles when full)."""
        n, k = self._n_visited, len(beliefs)
        if not k:
            return
        self._visited = _with_room(self._visited, n, k)
        self._visited[n:n + k] = beliefs
        self._n_visited = n + k

    def sweep(self, max_beliefs: int = 400, chunk: int = 4_000_000) -> int:
        """Point-based backups of the lower bound at the most recently visited beliefs, all at
        once (vectorised over beliefs, actions and observations: thesis eq. 2.35-2.37 restricted
        to each belief); keeps the vectors that raise the bound at their belief. Returns how
        many were added. Runs in torch on CPU views of the working arrays."""
        if not self._n_visited:
            return 0
        pts_np = self._visited[max(0, self._n_visited - max_beliefs):self._n_visited]  # (N, S)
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

    def prune(self) -> None:
        """Keep the lower-bound vectors that are best at some visited belief or at ``b0``
        (passive bounded pruning, HSVI2); drop redundant upper points."""
        if self._n_visited:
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
                if not late and (self.prune_every and self.trials % self.prune_every == 0) or \
                        self.upper.size > 1.3 * self._pruned_sizes[0] + 20 or \
                        self._n_vec > 1.3 * self._pruned_sizes[1] + 20:
                    if self.sweeps:
                        self.sweep()
                    self.prune()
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
    bounds) as well as the trials: the fast informed bound's iterations stop at a third of the
    limit (near discount 1 they converge slowly; every iterate is an upper bound), and the
    trials get what is left (at least one trial's root backup is always done).
    ``seconds`` in the result is the whole time. Returns :class:`HSVIResult` (``lower``,
    ``upper``, ``alpha``, ``converged``, ``trace``, ``policy()``); ``trace`` holds the bounds every
    ``log_every`` seconds."""
    start = time.perf_counter()
    # the fast informed bound gets at most a third of the limit (trials tighten the upper bound too)
    deadline = None if time_limit is None else start + time_limit / 3
    solver = HSVI(pomdp, deadline=deadline, **options)
    setup = time.perf_counter() - start
    solver.seconds = setup
    left = None if time_limit is None else max(time_limit - setup, 1e-9)
    return solver.run(gap=gap, time_limit=left, max_trials=max_trials, progress=progress, log_every=log_every)
