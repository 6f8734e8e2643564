"""Exact value iteration that checkpoints after every epoch and resumes from its checkpoint.

:func:`resumable_exact_value_iteration` runs :func:`~ignota.policies.exact_value_iteration.
exact_value_iteration` one epoch at a time (``initial`` = the last epoch's vectors) and writes the
value function, the epoch count, the residual and the sizes to ``checkpoint`` (atomically, the
pickle-free ``.npz`` of :mod:`ignota.models.serialize`) after each. A run that stops (a time limit,
an interrupt, a crash) and is started again with the same model and settings continues from the
last complete epoch, and ends with the same vectors, epochs and bounds as a run that was never
stopped: each epoch depends only on the previous epoch's vectors.

(Run epoch by epoch, the pruner's pool of witness beliefs starts empty each epoch; the pool only
speeds the search, so the value function is the same as :func:`exact_value_iteration`'s, up to the
order of the vectors and ties within the pruning tolerance.)
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from pathlib import Path

import torch

from ignota.models.pomdp import TabularPOMDP
from ignota.models.serialize import load_tree, save_tree

from .alpha_vectors import AlphaVectors
from .exact_value_iteration import ExactResult, exact_value_iteration

__all__ = ["resumable_exact_value_iteration", "model_fingerprint"]

_KIND = "exact-vi-checkpoint"


def model_fingerprint(pomdp: TabularPOMDP) -> str:
    """A SHA-256 of the model's tables and discount (a checkpoint of another model is refused)."""
    h = hashlib.sha256()
    cpu = pomdp.to("cpu", torch.float64)
    for t in (cpu.transition, cpu.observation, cpu.reward, cpu.initial_belief, cpu.terminal.to(torch.float64)):
        h.update(str(tuple(t.shape)).encode())
        h.update(t.contiguous().numpy().tobytes())
    h.update(repr(float(pomdp.discount)).encode())
    return h.hexdigest()


def resumable_exact_value_iteration(pomdp: TabularPOMDP, checkpoint: str | os.PathLike, *, horizon: int | None = None,
                                    epsilon: float = 1e-6, time_limit: float | None = None, tolerance: float = 1e-9,
                                    method: str = "incremental", max_epochs: int = 100_000) -> ExactResult:
    """Exact value iteration as :func:`exact_value_iteration` (same arguments), checkpointed to
    ``checkpoint`` after every epoch and resumed from it when it exists. Raises ``ValueError``
    when the checkpoint belongs to another model or other settings (``horizon``, ``epsilon``,
    ``tolerance``, ``method``); ``time_limit`` counts this call only, and ``max_epochs`` is the
    total (with a horizon too: a run stopped there continues on the next call)."""
    path = Path(checkpoint)
    settings = {"model": model_fingerprint(pomdp), "horizon": horizon, "epsilon": float(epsilon),
                "tolerance": float(tolerance), "method": method}
    start = time.perf_counter()
    deadline = None if time_limit is None else start + time_limit
    alpha, epochs, residual, sizes = None, 0, math.inf, []
    converged, stopped_by = horizon == 0, "horizon" if horizon == 0 else "max epochs"
    if path.exists():
        state = load_tree(path, _KIND)
        if not isinstance(state, dict) or state.get("settings") != settings:
            raise ValueError(f"{path}: a checkpoint of another model or other settings (horizon, epsilon, tolerance, "
                             f"method); remove it or give another file")
        alpha = AlphaVectors(state["vectors"].to(pomdp.dtype), state["actions"])
        epochs, residual, sizes = state["epochs"], state["residual"], list(state["sizes"])
        converged, stopped_by = state["converged"], state["stopped_by"]
    limit = max_epochs if horizon is None else min(horizon, max_epochs)
    interrupted = False
    error = 2 * pomdp.num_observations * tolerance
    while epochs < limit and not (converged and horizon is None):
        left = None if deadline is None else deadline - time.perf_counter()
        if left is not None and left <= 0:
            stopped_by = "time limit"
            break
        step = exact_value_iteration(pomdp, horizon=1, epsilon=epsilon, method=method, initial=alpha,
                                     time_limit=left, tolerance=tolerance)
        error = step.backup_error
        if step.interrupted:
            interrupted, stopped_by = True, step.stopped_by
            break
        residual = step.residual
        alpha = step.alpha
        epochs += 1
        sizes.append(len(alpha))
        if horizon is not None:
            converged, stopped_by = epochs == horizon, "horizon"
        elif residual < max(epsilon, error):
            converged, stopped_by = True, "converged"
        save_tree(path, {"settings": settings, "vectors": alpha.vectors, "actions": alpha.actions, "epochs": epochs,
                         "residual": residual, "sizes": sizes, "converged": converged, "stopped_by": stopped_by},
                  _KIND)
    if alpha is None:  # no epoch finished: V_0 = 0, as exact_value_iteration returns it
        alpha = AlphaVectors(torch.zeros(1, pomdp.num_states, dtype=pomdp.dtype, device=pomdp.device),
                             torch.zeros(1, dtype=torch.long, device=pomdp.device))
    return ExactResult(alpha, epochs, residual, converged, time.perf_counter() - start, sizes, interrupted=interrupted,
                       backup_error=error, discount=float(pomdp.discount), horizon=horizon, stopped_by=stopped_by)
