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
(:meth:`HSVI.sweep`). Bound evaluations are batched in torch over the ``A x O`` successors of a
belief; the sawtooth only visits the points whose support lies inside the query's (the others
contribute nothing), which is what makes it cheap on the sparse beliefs of navigation problems.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ignota.models import TabularPOMDP

from .alpha_vectors import AlphaVectors
from .belief_mdp import BeliefMDP, live_belief

__all__ = ["HSVI", "HSVIResult", "hsvi", "blind_lower_bound", "fast_informed_bound", "SawtoothUpperBound"]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- initial bounds
def blind_lower_bound(model: BeliefMDP) -> AlphaVectors:
    """The blind-policy vectors ``alpha_a = (I - gamma T_a)^{-1} R_a`` (one per action), each the
    exact value of always taking ``a``; shape ``(A, S)``. Needs ``gamma < 1``."""
    if model.discount >= 1.0:
        raise ValueError("HSVI's blind-policy lower bound needs a discount below 1")
    n_s = model.num_states
    eye = torch.eye(n_s, dtype=model.dtype, device=model.device)
    system = eye.unsqueeze(0) - model.discount * model.live_transition  # (A, S, S)
    vectors = torch.linalg.solve(system, model.reward.unsqueeze(-1)).squeeze(-1)
    return AlphaVectors(vectors, torch.arange(model.num_actions, device=model.device))


def fast_informed_bound(pomdp: TabularPOMDP, model: BeliefMDP, tolerance: float = 1e-9,
                        max_iterations: int = 100_000) -> Tensor:
    """The fast informed bound ``Q[a, s]`` ``(A, S)`` (Hauskrecht 2000):
    ``Q(a, s) = R(a, s) + gamma sum_o max_a' sum_s' T(s, a, s') O(a, s', o) Q(a', s')``.

    Started from the MDP Q-values (an upper bound once raised by their convergence error) and
    iterated; the operator is monotone and maps upper bounds to upper bounds, so every iterate
    is an upper bound on ``V*`` and the result is at least as tight as the MDP bound."""
    from .value_iteration import value_iteration

    vi_eps = 1e-9
    mdp = value_iteration(pomdp, epsilon=vi_eps, max_iterations=max_iterations)
    gamma = model.discount
    margin = vi_eps * gamma / (1 - gamma) if gamma < 1 else 0.0
    q = (mdp.q_values.to(dtype=model.dtype, device=model.device) + margin) * model.live.to(model.dtype)
    for _ in range(max_iterations):
        # future[a, o, s] = max_a' sum_s' dyn[a, o, s, s'] Q[a', s']
        future = torch.einsum("aost,bt->aosb", model.dynamics, q).max(-1).values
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
    preallocated tensors that double when full.
    """

    def __init__(self, corners: Tensor, capacity: int = 256):
        self.corners = corners
        n_s = corners.shape[0]
        self._points = corners.new_zeros(capacity, n_s)
        self._inv = corners.new_zeros(capacity, n_s)  # 1/b_i(s) where positive, else 0
        self._mask = corners.new_zeros(capacity, n_s)  # 0 where b_i(s) > 0, else inf
        self._delta = corners.new_zeros(capacity)  # v_i - c . b_i  (<= 0)
        self._support = corners.new_zeros(capacity, n_s)  # 1 where b_i(s) > 0
        self.size = 0

    @property
    def points(self) -> Tensor:
        return self._points[: self.size]

    @property
    def values_at_points(self) -> Tensor:
        return self._delta[: self.size] + self.points @ self.corners

    def __call__(self, beliefs: Tensor, start: int = 0, chunk: int = 2_000_000) -> Tensor:
        """Upper bound at ``beliefs`` ``batch_shape + (S,)``; returns ``batch_shape``. With
        ``start`` only the points from index ``start`` on are used (the bound from the points
        added since, to combine with an earlier value by ``min``)."""
        shape = beliefs.shape[:-1]
        b = beliefs.reshape(-1, beliefs.shape[-1])
        base = b @ self.corners
        n = self.size
        if n <= start:
            return base.reshape(shape)
        inv, mask, delta = self._inv[start:n], self._mask[start:n], self._delta[start:n]
        if b.shape[0] * (n - start) * b.shape[1] <= 100_000:  # small: one dense pass is cheaper
            phi = torch.addcmul(mask.unsqueeze(0), b.unsqueeze(1), inv.unsqueeze(0)).amin(-1)  # (M, n)
            return (base + (phi * delta).amin(1).clamp(max=0.0)).reshape(shape)
        # phi_i(b) > 0 only where supp(b_i) lies inside supp(b): count the states of supp(b_i)
        # outside supp(b) with one matmul, and interpolate only over the pairs that qualify
        # (beliefs are sparse in the navigation problems, so few do)
        outside = self._support[start:n] @ (b <= 0).to(b.dtype).T  # (n, M)
        pairs = torch.nonzero(outside.T == 0)  # (P, 2): (query m, point i)
        if pairs.shape[0] == 0:
            return base.reshape(shape)
        best = torch.zeros_like(base)
        for first in range(0, pairs.shape[0], max(1, chunk // b.shape[1])):
            m, i = pairs[first:first + chunk // b.shape[1]].unbind(1)
            phi = torch.addcmul(mask[i], b[m], inv[i]).amin(-1)
            best.scatter_reduce_(0, m, phi * delta[i], reduce="amin")
        return (base + best).reshape(shape)

    def add(self, belief: Tensor, value: float) -> None:
        if self.size == self._points.shape[0]:
            grow = lambda t: torch.cat([t, torch.zeros_like(t)])  # noqa: E731
            self._points, self._inv, self._mask, self._delta, self._support = map(
                grow, (self._points, self._inv, self._mask, self._delta, self._support))
        i = self.size
        pos = belief > 0
        self._points[i] = belief
        self._inv[i] = torch.where(pos, 1.0 / torch.where(pos, belief, torch.ones_like(belief)), torch.zeros_like(belief))
        self._mask[i] = torch.where(pos, torch.zeros_like(belief), torch.full_like(belief, float("inf")))
        self._delta[i] = value - float(belief @ self.corners)
        self._support[i] = pos.to(belief.dtype)
        self.size += 1

    def keep(self, index: Tensor) -> None:
        """Keep only the points ``index`` (LongTensor)."""
        k = index.numel()
        for name in ("_points", "_inv", "_mask", "_delta", "_support"):
            t = getattr(self, name)
            t[:k] = t[index].clone()
        self.size = k

    def prune(self) -> int:
        """Drop points whose value the other points' interpolation already reaches; returns the
        number dropped."""
        n = self.size
        if n < 2:
            return 0
        pts = self.points
        vals = self.values_at_points
        keep = torch.ones(n, dtype=torch.bool, device=pts.device)
        base = pts @ self.corners
        phi = torch.addcmul(self._mask[:n].unsqueeze(0), pts.unsqueeze(1), self._inv[:n].unsqueeze(0)).amin(-1)
        others = phi * self._delta[:n].unsqueeze(0)  # (n, n): point j's bound at point i
        others.fill_diagonal_(0.0)
        # point i is redundant when some other point's sawtooth reaches its value
        redundant = (base + others.amin(1)) <= vals + 1e-12
        # of two mutually redundant (identical) points keep the first
        order = torch.arange(n, device=pts.device)
        for i in torch.nonzero(redundant).squeeze(1).tolist():
            j = int(others[i].argmin())
            if redundant[j] and keep[j] and j > i and torch.allclose(pts[i], pts[j]):
                continue
            keep[i] = False
        keep[~redundant] = True
        dropped = int((~keep).sum())
        if dropped:
            self.keep(order[keep])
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

    def policy(self):
        """``belief (S,) -> action``: greedy on the lower bound (usable with ``BeliefAgent``)."""
        return self.alpha.action

    def to_json(self) -> dict:
        return {"lower": self.lower, "upper": self.upper, "converged": self.converged,
                "seconds": self.seconds, "trials": self.trials, "alpha_vectors": len(self.alpha),
                "upper_points": self.upper_points, "trace": self.trace}


# --------------------------------------------------------------------------- the solver
class HSVI:
    """An HSVI solver with anytime access (see the module docstring).

    Parameters
    ----------
    pomdp : TabularPOMDP (discount below 1)
    zeta : trial precision factor (HSVI2): ``eps = max(gap, zeta * width(b0))``
    max_depth : cap on the trial depth
    prune_every : prune both bounds every this many trials (and whenever they grew by 30 %)
    sweeps : before each pruning, back the lower bound up at the last 400 visited beliefs in one
        batch (:meth:`sweep`)
    """

    def __init__(self, pomdp: TabularPOMDP, zeta: float = 0.5, max_depth: int = 500, prune_every: int = 50,
                 sweeps: bool = True):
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
        self._vectors = blind.vectors.clone()
        self._actions = blind.actions.clone()
        self.fib = fast_informed_bound(pomdp, self.model)
        self.upper = SawtoothUpperBound(self.fib.max(0).values)
        self.trials = 0
        self.trace: list[dict] = []
        self.seconds = 0.0
        self._visited: list[Tensor] = []
        self._pruned_sizes = (0, 0)

    # ---------------------------------------------------------------- bounds
    @property
    def alpha(self) -> AlphaVectors:
        return AlphaVectors(self._vectors, self._actions)

    def lower_bound(self, beliefs: Tensor) -> Tensor:
        """``L(b)`` for ``beliefs`` ``batch_shape + (S,)`` (unnormalised allowed)."""
        return (beliefs @ self._vectors.T).max(-1).values

    def upper_bound(self, beliefs: Tensor) -> Tensor:
        """``U(b) = min(FIB(b), sawtooth(b))`` for ``beliefs`` ``batch_shape + (S,)``."""
        fib = (beliefs @ self.fib.T).max(-1).values
        return torch.minimum(fib, self.upper(beliefs))

    def bounds(self) -> tuple[float, float]:
        """``(L(b0), U(b0))``."""
        return float(self.lower_bound(self.b0)), float(self.upper_bound(self.b0))

    def policy(self):
        """The lower-bound policy now: ``belief -> action``."""
        return self.alpha.action

    # ---------------------------------------------------------------- backups
    def _children(self, b: Tensor) -> tuple[Tensor, Tensor]:
        tau = self.model.successors(b)  # (A, O, S)
        return tau, tau.sum(-1)

    def _upper_q(self, b: Tensor, tau: Tensor) -> Tensor:
        return self.model.immediate_reward(b) + self.model.discount * self.upper_bound(tau).sum(-1)

    def _sparse_upper(self, tau: Tensor, live: Tensor, start: int = 0) -> Tensor:
        """Upper bound at the unnormalised successors ``tau`` ``(A, O, S)``, evaluated only at the
        flat indices ``live`` (the others have probability zero, hence value zero)."""
        flat = tau.reshape(-1, tau.shape[-1])[live]
        out = tau.new_zeros(tau.shape[0] * tau.shape[1])
        if start == 0:
            out[live] = self.upper_bound(flat)
        else:
            out[live] = self.upper(flat, start=start)
            out[~torch.isin(torch.arange(out.numel(), device=out.device), live)] = float("inf")
        return out.reshape(tau.shape[:2])

    def _update(self, node: dict) -> None:
        """Back up both bounds at a trial node, reusing the child bounds computed on the way
        down and combining them with the vectors and points added since (exact: the lower
        bound is a max over vectors and the upper bound a min over points)."""
        b, tau = node["b"], node["tau"]
        new_vectors = self._vectors[node["n_vectors"]:]
        k, low = node["k"], node["low"]
        if new_vectors.shape[0]:
            vals = tau @ new_vectors.T  # (A, O, K_new)
            v_new, k_new = vals.max(-1)
            better = v_new > low
            k = torch.where(better, k_new + node["n_vectors"], k)
        up_tau = torch.minimum(node["up"], self._sparse_upper(tau, node["live"], start=node["n_points"]))
        # lower bound: point-based alpha backup at b
        chosen = self._vectors[k]  # (A, O, S)
        cand = self.model.reward + self.model.discount * self.model.backup_chosen(chosen)
        vals = cand @ b
        a = int(vals.argmax())
        if float(vals[a]) > float(self.lower_bound(b)) + 1e-12:
            self._vectors = torch.cat([self._vectors, cand[a : a + 1]])
            self._actions = torch.cat([self._actions, self._actions.new_tensor([a])])
        # upper bound: Bellman backup of the sawtooth at b
        value = float((self.model.immediate_reward(b) + self.model.discount * up_tau.sum(-1)).max())
        current = min(node["up_b"], float(self.upper(b, start=node["n_points_b"])))
        if value < current - 1e-12:
            self.upper.add(b, value)

    def trial(self, epsilon: float) -> int:
        """One trial from ``b0`` with precision ``epsilon``; returns its depth."""
        gamma = self.model.discount
        path = []
        b = self.b0
        threshold = epsilon
        lo, up = self.bounds()
        n_points_b = self.upper.size
        for _ in range(self.max_depth):
            if up - lo <= threshold:
                break
            tau, prob = self._children(b)
            n_vec, n_pts = self._vectors.shape[0], self.upper.size
            vals = tau @ self._vectors.T
            low, k = vals.max(-1)  # (A, O)
            live = torch.nonzero(prob.reshape(-1) > 0).squeeze(1)  # children that can occur
            up_tau = self._sparse_upper(tau, live)  # (A, O), zero where P(o | b, a) = 0
            q = self.model.immediate_reward(b) + gamma * up_tau.sum(-1)
            a = int(q.argmax())
            path.append({"b": b, "tau": tau, "live": live, "k": k, "low": low, "up": up_tau, "n_vectors": n_vec,
                         "n_points": n_pts, "up_b": up, "n_points_b": n_points_b})
            threshold /= gamma
            pa = prob[a]
            score = (up_tau[a] - low[a]) - pa * threshold  # unnormalised: P(o) * excess
            score = torch.where(pa > 0, score, torch.full_like(score, -float("inf")))
            o = int(score.argmax())
            if not float(score[o]) > 0:
                break
            p = float(pa[o])
            b = tau[a, o] / p
            lo, up = float(low[a, o]) / p, float(up_tau[a, o]) / p
            n_points_b = n_pts
        for node in reversed(path):
            self._update(node)
        self._visited.extend(node["b"] for node in path)
        return len(path)

    def sweep(self, max_beliefs: int = 400, chunk: int = 4_000_000) -> int:
        """Point-based backups of the lower bound at the most recently visited beliefs, all at
        once (vectorised over beliefs, actions and observations: thesis eq. 2.35-2.37 restricted
        to each belief); keeps the vectors that raise the bound at their belief. Returns how
        many were added."""
        if not self._visited:
            return 0
        pts = torch.stack(self._visited[-max_beliefs:])  # (N, S)
        n_a, n_o, n_s = self.model.num_actions, self.model.num_observations, self.model.num_states
        tau = self.model.successors(pts)  # (N, A, O, S)
        k_n = self._vectors.shape[0]
        step = max(1, chunk // max(1, n_a * n_o * k_n))
        best = []
        for start in range(0, pts.shape[0], step):
            best.append((tau[start:start + step] @ self._vectors.T).argmax(-1))  # (n, A, O)
        k = torch.cat(best)
        chosen = self._vectors[k]  # (N, A, O, S)
        future = torch.einsum("asx,nax->nas", self.model.backup_matrix, chosen.reshape(pts.shape[0], n_a, n_o * n_s))
        cand = self.model.reward.unsqueeze(0) + self.model.discount * future  # (N, A, S)
        vals = (cand * pts.unsqueeze(1)).sum(-1)  # (N, A)
        a = vals.argmax(1)
        new = cand[torch.arange(pts.shape[0]), a]  # (N, S)
        gain = vals.max(1).values - self.lower_bound(pts)
        keep = gain > 1e-9
        if bool(keep.any()):
            self._vectors = torch.cat([self._vectors, new[keep]])
            self._actions = torch.cat([self._actions, a[keep]])
        return int(keep.sum())

    def prune(self) -> None:
        """Keep the lower-bound vectors that are best at some visited belief or at ``b0``
        (passive bounded pruning, HSVI2); drop redundant upper points."""
        if self._visited:
            pts = torch.stack(self._visited[-20000:] + [self.b0])
            best = torch.unique((pts @ self._vectors.T).argmax(1))
            n_blind = self.model.num_actions
            keep = torch.unique(torch.cat([torch.arange(n_blind, device=best.device), best]))
            self._vectors, self._actions = self._vectors[keep], self._actions[keep]
            if len(self._visited) > 20000:
                self._visited = self._visited[-20000:]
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
        base = self.seconds
        last_log = -float("inf")
        lo, up = self.bounds()
        self._record(base, lo, up)
        converged = up - lo <= gap
        with torch.no_grad():
            while not converged:
                elapsed = time.perf_counter() - start
                if time_limit is not None and elapsed >= time_limit:
                    break
                if max_trials is not None and self.trials >= max_trials:
                    break
                eps = max(gap, self.zeta * (up - lo))
                self.trial(eps)
                self.trials += 1
                if (self.prune_every and self.trials % self.prune_every == 0) or \
                        self.upper.size > 1.3 * self._pruned_sizes[0] + 20 or \
                        self._vectors.shape[0] > 1.3 * self._pruned_sizes[1] + 20:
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
         max_trials: int | None = None, progress: bool = False, **options) -> HSVIResult:
    """Solve ``pomdp`` by HSVI to ``gap`` at ``b0`` or the time limit (see :class:`HSVI`).

    Returns :class:`HSVIResult` (``lower``, ``upper``, ``alpha``, ``converged``, ``trace``,
    ``policy()``)."""
    return HSVI(pomdp, **options).run(gap=gap, time_limit=time_limit, max_trials=max_trials, progress=progress)
