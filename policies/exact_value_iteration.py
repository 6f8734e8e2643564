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
is below ``epsilon``. The residual is bounded without linear programs as pomdp-solve's "weak"
criterion does: every vector of one set lies within ``d`` (max norm) of some vector of the other,
in both directions, so ``|V_t - V_{t-1}| <= d`` everywhere. Then ``V_t`` is within
``epsilon * gamma / (1 - gamma)`` of ``V*``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ignota.models import TabularPOMDP

from .alpha_vectors import AlphaVectors, pointwise_dominated, prune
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
    """

    alpha: AlphaVectors
    epochs: int
    residual: float
    converged: bool
    seconds: float
    sizes: list[int] = field(default_factory=list)

    def value(self, belief) -> float:
        return float(self.alpha.values(belief))

    def action(self, belief) -> int:
        """The greedy action of the last epoch's value function at one belief ``(S,)``."""
        return self.alpha.action(belief)


def _cross_sum(x: Tensor, y: Tensor) -> Tensor:
    """``{a + b : a in x, b in y}`` for ``x`` ``(K, S)`` and ``y`` ``(L, S)``, shape ``(K L, S)``."""
    return (x.unsqueeze(1) + y.unsqueeze(0)).reshape(-1, x.shape[1])


class _Pruner:
    """Prunes with a pool of witness beliefs carried across calls and epochs (the regions of
    the vectors move little from one epoch to the next, so most survivors are found at a pool
    point without a linear program)."""

    def __init__(self, tolerance: float, beliefs: Tensor | None, capacity: int = 2048):
        self.tolerance = tolerance
        self.pool = beliefs
        self.capacity = capacity
        self.found: list[Tensor] = []

    def __call__(self, vectors: Tensor) -> Tensor:
        keep, witnesses = prune(vectors, self.tolerance, self.pool, return_witnesses=True)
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
                acc = _cross_sum(acc, sets[o])
                acc = acc[prune_(acc)]
        else:
            # Monahan: the full cross sum, pruned once below; pointwise-dominated vectors of
            # each Gamma^{a,o} cannot contribute and are dropped first to bound memory.
            sets = [g[~pointwise_dominated(g)] for g in gamma_ao[a]]
            acc = sets[0]
            for o in range(1, n_o):
                acc = _cross_sum(acc, sets[o])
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
) -> ExactResult:
    """Exact value iteration from ``initial`` (default ``V_0 = 0``) (thesis 2.6.3).

    Parameters
    ----------
    pomdp : TabularPOMDP
    horizon : int, optional; run exactly this many epochs (the ``horizon``-step value function)
    epsilon : float, stop when the weak Bellman residual is below it (ignored with ``horizon``)
    method : ``"incremental"`` (incremental pruning) or ``"enumeration"`` (Monahan)
    initial : AlphaVectors ``(K, S)``, optional starting value function
    time_limit : seconds, optional; stop after the epoch that crosses it (``converged`` False)
    tolerance : pruning tolerance (a vector must beat the rest by this much somewhere)
    """
    if horizon is not None and (int(horizon) != horizon or horizon < 0):
        raise ValueError(f"horizon must be a non-negative integer, got {horizon}")
    if epsilon <= 0:
        raise ValueError(f"epsilon must be positive, got {epsilon}")
    if horizon is None and pomdp.discount >= 1.0:
        raise ValueError("an undiscounted POMDP (discount 1) needs a finite horizon")
    model = BeliefMDP.from_pomdp(pomdp)
    if initial is None:
        initial = AlphaVectors(torch.zeros(1, pomdp.num_states, dtype=pomdp.dtype, device=pomdp.device),
                               torch.zeros(1, dtype=torch.long, device=pomdp.device))
    elif initial.num_states != pomdp.num_states:
        raise ValueError(f"initial alpha vectors have {initial.num_states} states, the POMDP {pomdp.num_states}")
    start = time.perf_counter()
    alpha = initial
    sizes: list[int] = []
    residual = float("inf")
    epochs = 0
    limit = horizon if horizon is not None else max_epochs
    converged = horizon == 0
    pool: Tensor | None = None
    while epochs < limit:
        pruner = _Pruner(tolerance, pool)
        new = exact_backup(model, alpha, method=method, tolerance=tolerance, pruner=pruner)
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
        elif residual < epsilon:
            converged = True
            break
        if time_limit is not None and time.perf_counter() - start > time_limit:
            break
    return ExactResult(alpha, epochs, residual, converged, time.perf_counter() - start, sizes)
