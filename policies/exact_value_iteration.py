"""Exact POMDP value iteration over alpha vectors (thesis 2.6.3, eq. 2.26-2.37).

One epoch maps the alpha vectors ``Gamma_{t-1}`` of the (t-1)-step value function to those of
the t-step one:

- ``Gamma^{a,o} = { R_a / |O| + gamma sum_{s'} T[a, ., s'] O[a, s', o] alpha(s') : alpha in
  Gamma_{t-1} }`` (eq. 2.35 as it must read: the thesis writes ``rho_a + gamma Z_o (b' . alpha)``,
  which adds the reward once per observation and leaves out the transition; see
  docs/deviations.md);
- ``Gamma^a = (+)_o Gamma^{a,o}`` (cross sum, eq. 2.36), ``Gamma_t = prune(U_a Gamma^a)``
  (eq. 2.37).

``method="enumeration"`` is Monahan's algorithm: the whole cross sum is built and pruned once.
``method="incremental"`` is incremental pruning (Cassandra, Littman and Zhang 1997):
``Gamma^a = prune(... prune(prune(Gamma^{a,1} (+) Gamma^{a,2}) (+) Gamma^{a,3}) ...)``.
Both give the same value function (the pruned set is unique up to ties). Two-state problems
(Tiger) are pruned without linear programs by the exact upper envelope of lines
(:func:`ignota.policies.alpha_vectors.prune`); tiger.95 converges in about a second.

Stopping: after ``horizon`` epochs, or when the Bellman residual ``max_b |V_t(b) - V_{t-1}(b)|``
is below ``epsilon``, or at ``time_limit`` (checked inside an epoch, before each pruning linear
program and between the stages of the cross sums: an interrupted epoch is dropped and the
last complete one returned). The residual ``r`` is bounded without linear programs as
pomdp-solve's "weak" criterion does: every vector of one set lies within ``d`` (max norm) of
some vector of the other, in both directions, so ``|V_t - V_{t-1}| <= d`` everywhere.

Bounds on ``V*`` (:meth:`ExactResult.bounds`), true whether or not the run converged: pruning
with tolerance ``delta`` drops only vectors that beat the kept ones by at most ``delta``, so an
epoch computes ``H V_{t-1} - e <= V_t <= H V_{t-1}`` with ``e = 2 |O| delta`` (``|O|`` prunes of
the ``Gamma^{a,o}``, ``|O| - 1`` of the partial cross sums, one of the union). Then
``||V* - V_t|| <= (gamma r + e) / (1 - gamma)`` (from ``V* - V_t = (H V* - H V_t) + (H V_t -
H V_{t-1}) + (H V_{t-1} - V_t)``). With a horizon ``H`` (``H`` is monotone), ``V_H <= V*_H <=
V_H + e sum_{k<H} gamma^k``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ignota.models import TabularPOMDP

from .alpha_vectors import AlphaVectors, PruneInterrupted, pointwise_dominated, prune
from .belief_mdp import BeliefMDP

__all__ = ["ExactResult", "exact_value_iteration", "exact_backup"]

log = logging.getLogger(__name__)


@dataclass
class ExactResult:
    """What :func:`exact_value_iteration` returns.

    Attributes
    ----------
    alpha : AlphaVectors, the last epoch's value function
    epochs : int, epochs run
    residual : float, the weak bound on ``max_b |V_t(b) - V_{t-1}(b)|`` at the last epoch
    converged : bool, residual below epsilon (or the horizon reached)
    seconds : float
    sizes : list of int, the number of vectors after each epoch
    interrupted : bool, the time limit (or the memory cap) stopped an epoch, which was dropped
    backup_error : float, ``e``: how far below the exact backup one epoch may be (pruning)
    discount : float
    horizon : int or None, the horizon asked for
    initial_is_lower : bool, the run started from a lower bound on ``V*`` (e.g. the blind
        policies' values): then every ``V_t`` is one too (``V_t <= H V_{t-1} <= H V* = V*``,
        pruning only drops vectors) and :meth:`bounds` takes ``V_t(b)`` itself as the lower end
    stopped_by : str, ``"converged"``, ``"horizon"``, ``"time limit"``, ``"max epochs"`` or
        ``"memory"`` (a cross sum above ``max_vectors``)
    """

    alpha: AlphaVectors
    epochs: int
    residual: float
    converged: bool
    seconds: float
    sizes: list[int] = field(default_factory=list)
    interrupted: bool = False
    backup_error: float = 0.0
    discount: float = 1.0
    horizon: int | None = None
    stopped_by: str = "converged"
    initial_is_lower: bool = False

    def value(self, belief: Tensor) -> float:
        return float(self.alpha.values(belief))

    def bounds(self, belief: Tensor) -> tuple[float, float]:
        """``(lower, upper)`` on ``V*(belief)`` (on the ``horizon``-step value with a horizon)
        from the last complete epoch, its residual and the pruning error (module docstring);
        ``(-inf, inf)`` when no epoch finished (an infinite-horizon run stopped in its first).
        True whether the run converged or not."""
        value = self.value(belief)
        gamma, e = self.discount, self.backup_error
        if self.horizon is not None:
            if self.epochs < self.horizon:  # stopped early: V_t says little about V*_H
                return -math.inf, math.inf
            loss = e * sum(gamma**k for k in range(self.epochs))
            return value, value + loss  # pruning only drops vectors: V_H <= V*_H
        if not (gamma < 1.0 and math.isfinite(self.residual)):
            return -math.inf, math.inf
        if self.initial_is_lower and self.horizon is None:  # V_t <= V* (see the attribute)
            if not (gamma < 1.0 and math.isfinite(self.residual)):
                return value, math.inf
            return value, value + (gamma * self.residual + e) / (1.0 - gamma)
        if not (gamma < 1.0 and math.isfinite(self.residual)):
            return -math.inf, math.inf
        slack = (gamma * self.residual + e) / (1.0 - gamma)
        return value - slack, value + slack

    def action(self, belief: Tensor) -> int:
        """The greedy action of the last epoch's value function at one belief ``(S,)``."""
        return self.alpha.action(belief)


class _TooLarge(Exception):
    """A cross sum would hold more than the cap on vectors."""


def _cross_sum(x: Tensor, y: Tensor, max_vectors: int | None = None) -> Tensor:
    """``{a + b : a in x, b in y}`` for ``x`` ``(K, S)`` and ``y`` ``(L, S)``, shape ``(K L, S)``;
    raises :class:`_TooLarge` before allocating more than ``max_vectors`` rows."""
    if max_vectors is not None and x.shape[0] * y.shape[0] > max_vectors:
        raise _TooLarge(f"a cross sum of {x.shape[0]} x {y.shape[0]} vectors")
    return (x.unsqueeze(1) + y.unsqueeze(0)).reshape(-1, x.shape[1])


class _Pruner:
    """Prunes with a pool of witness beliefs carried across calls and epochs (the regions of
    the vectors move little from one epoch to the next, so most survivors are found at a pool
    point without a linear program)."""

    def __init__(self, tolerance: float, beliefs: Tensor | None, capacity: int = 2048,
                 deadline: float | None = None):
        self.tolerance = tolerance
        self.pool = beliefs
        self.capacity = capacity
        self.deadline = deadline
        self.found: list[Tensor] = []

    def __call__(self, vectors: Tensor) -> Tensor:
        if self.deadline is not None and time.perf_counter() > self.deadline:
            raise PruneInterrupted("the epoch reached its deadline")
        keep, witnesses = prune(vectors, self.tolerance, self.pool, return_witnesses=True,
                                deadline=self.deadline)
        self.found.append(witnesses)
        return keep

    def witnesses(self) -> Tensor | None:
        if not self.found:
            return self.pool
        w = torch.cat(self.found)
        w = torch.unique(torch.round(w * 1e12) / 1e12, dim=0)
        return w[: self.capacity]


def exact_backup(
    model: BeliefMDP,
    alpha: AlphaVectors,
    method: str = "incremental",
    tolerance: float = 1e-9,
    beliefs: Tensor | None = None,
    pruner: "_Pruner | None" = None,
    max_vectors: int | None = None,
) -> AlphaVectors:
    """One exact epoch ``Gamma_{t-1} -> Gamma_t`` (eq. 2.35-2.37); see the module docstring.

    ``beliefs`` ``(N, S)`` are extra sample points for the pruning filter (witnesses of the
    previous epoch make most vectors cheap to keep)."""
    if method not in ("incremental", "enumeration"):
        raise ValueError(f"method must be 'incremental' or 'enumeration', got {method!r}")
    n_o = model.num_observations
    prune_ = pruner if pruner is not None else _Pruner(tolerance, beliefs)
    future = model.backup_vectors(alpha.vectors)  # (A, O, K, S)
    gamma_ao = model.reward[:, None, None, :] / n_o + model.discount * future
    vectors, actions = [], []
    for a in range(model.num_actions):
        if method == "incremental":
            sets = [gamma_ao[a, o][prune_(gamma_ao[a, o])] for o in range(n_o)]
            acc = sets[0]
            for o in range(1, n_o):
                acc = _cross_sum(acc, sets[o], max_vectors)
                acc = acc[prune_(acc)]
        else:
            # Monahan: the full cross sum, pruned once below; pointwise-dominated vectors of
            # each Gamma^{a,o} cannot contribute and are dropped first to bound memory.
            sets = [g[~pointwise_dominated(g)] for g in gamma_ao[a]]
            acc = sets[0]
            for o in range(1, n_o):
                acc = _cross_sum(acc, sets[o], max_vectors)
        vectors.append(acc)
        actions.append(torch.full((acc.shape[0],), a, dtype=torch.long, device=acc.device))
    union = torch.cat(vectors)
    union_actions = torch.cat(actions)
    keep = prune_(union)
    return AlphaVectors(union[keep], union_actions[keep])


def _weak_residual(new: Tensor, old: Tensor) -> float:
    d = (new.unsqueeze(1) - old.unsqueeze(0)).abs().amax(-1)  # (K_new, K_old)
    return float(max(d.min(1).values.max(), d.min(0).values.max()))


def exact_value_iteration(
    pomdp: TabularPOMDP,
    horizon: int | None = None,
    epsilon: float = 1e-6,
    method: str = "incremental",
    initial: AlphaVectors | None = None,
    time_limit: float | None = None,
    tolerance: float = 1e-9,
    max_epochs: int = 100_000,
    max_vectors: int | None = 2_000_000,
    initial_is_lower: bool = False,
) -> ExactResult:
    """Exact value iteration from ``initial`` (default ``V_0 = 0``) (thesis 2.6.3).

    Parameters
    ----------
    pomdp : TabularPOMDP
    horizon : int, optional; run exactly this many epochs (the ``horizon``-step value function)
    epsilon : float, stop when the weak Bellman residual is below ``max(epsilon, e)``, ``e``
        the pruning error below (ignored with ``horizon``)
    method : ``"incremental"`` (incremental pruning) or ``"enumeration"`` (Monahan)
    initial : AlphaVectors ``(K, S)``, optional starting value function
    time_limit : seconds, optional; checked inside an epoch (before each linear program), which
        is then dropped: the result is the last complete epoch (``interrupted`` True)
    tolerance : pruning tolerance (a vector must beat the rest by this much somewhere); larger
        values (pomdp-solve's epsilon pruning) keep fewer vectors, at a cost of at most
        ``2 |O| tolerance`` per epoch that :meth:`ExactResult.bounds` accounts for
    max_vectors : cap on the vectors of one cross sum (memory: ``max_vectors * S * 8`` bytes);
        an epoch that would exceed it is dropped as at the time limit
    initial_is_lower : ``initial`` is a lower bound on ``V*`` (e.g. the blind policies' vectors,
        :func:`ignota.policies.hsvi.blind_lower_bound`): the bounds then keep ``V_t(b)`` as the
        lower end, with no residual slack (:attr:`ExactResult.initial_is_lower`); infinite
        horizon only. Claiming it for an initial that is not a lower bound makes the bounds false.
    """
    if horizon is not None and (int(horizon) != horizon or horizon < 0):
        raise ValueError(f"horizon must be a non-negative integer, got {horizon}")
    if epsilon <= 0:
        raise ValueError(f"epsilon must be positive, got {epsilon}")
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be non-negative, got {tolerance}")
    if horizon is None and pomdp.discount >= 1.0:
        raise ValueError("an undiscounted POMDP (discount 1) needs a finite horizon")
    start = time.perf_counter()
    deadline = None if time_limit is None else start + time_limit
    model = BeliefMDP.from_pomdp(pomdp)
    lower_start = bool(initial_is_lower and initial is not None and horizon is None)
    if initial is None:
        initial = AlphaVectors(torch.zeros(1, pomdp.num_states, dtype=pomdp.dtype, device=pomdp.device),
                               torch.zeros(1, dtype=torch.long, device=pomdp.device))
    elif initial.num_states != pomdp.num_states:
        raise ValueError(f"initial alpha vectors have {initial.num_states} states, the POMDP {pomdp.num_states}")
    alpha = initial
    error = 2 * model.num_observations * tolerance  # what one epoch's pruning may lose
    sizes: list[int] = []
    residual = float("inf")
    epochs = 0
    limit = horizon if horizon is not None else max_epochs
    converged = horizon == 0
    stopped_by = "horizon" if horizon == 0 else "max epochs"
    interrupted = False
    pool: Tensor | None = None
    while epochs < limit:
        pruner = _Pruner(tolerance, pool, deadline=deadline)
        try:
            new = exact_backup(model, alpha, method=method, tolerance=tolerance, pruner=pruner,
                               max_vectors=max_vectors)
        except PruneInterrupted:
            interrupted, stopped_by = True, "time limit"
            break
        except _TooLarge as error:
            log.info("exact VI epoch %d dropped: %s", epochs + 1, error)
            interrupted, stopped_by = True, "memory"
            break
        pool = pruner.witnesses()
        residual = _weak_residual(new.vectors, alpha.vectors)
        alpha = new
        epochs += 1
        sizes.append(len(alpha))
        if epochs % 50 == 0:
            log.info("exact VI epoch %d: %d vectors, residual %.3g, %.2f s", epochs, len(alpha),
                     residual, time.perf_counter() - start)
        if horizon is not None:
            converged = epochs == horizon
            stopped_by = "horizon"
        elif residual < max(epsilon, error):  # pruning jitters V_t by up to e: no lower residual is owed
            converged, stopped_by = True, "converged"
            break
        if deadline is not None and time.perf_counter() > deadline:
            stopped_by = "time limit"
            break
    return ExactResult(alpha, epochs, residual, converged, time.perf_counter() - start, sizes,
                       interrupted=interrupted, backup_error=error,
                       discount=float(pomdp.discount), horizon=horizon, stopped_by=stopped_by,
                       initial_is_lower=lower_start)
