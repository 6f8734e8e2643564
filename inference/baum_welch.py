"""Baum-Welch for POMDPs (thesis 6.3.2, eq. 6.24-6.34): maximum-likelihood EM with actions.

Split as E-step (:func:`e_step`, the forward-backward of :mod:`.forward_backward`, returning typed
:class:`~ignota.models.bayes_pomdp.ExpectedCounts`), M-step (:func:`m_step`, eq. 6.29-6.31) and
bound (the log-likelihood of the parameters entering the iteration), with a
:class:`ConvergenceMonitor` that raises if the bound ever decreases beyond round-off.

Rewards (thesis 6.3.3, "Incorporating Rewards"): ``rewards="observation"`` models each reward as
a symbol emitted by (s_t, a_t) with its own table (learned like the observations);
``rewards="occupancy"`` leaves the likelihood alone and distributes each r_t over the states in
proportion to the state occupancy gamma_t; ``rewards=None`` ignores them. Either way the result
carries a learned reward function R[a, s].
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

from ignota.models.bayes_pomdp import EpisodeBatch, ExpectedCounts, FixedParts, POMDPParameters

# the E-step, the reward treatments and the monitor are shared with VBEM (.estep); re-exported here
from .estep import (
    REWARD_TREATMENTS,
    BoundDecreasedError,
    ConvergenceMonitor,
    e_step,
    learned_reward,
    prepare_rewards,
    with_known,
)

__all__ = [
    "BoundDecreasedError",
    "ConvergenceMonitor",
    "EMResult",
    "e_step",
    "m_step",
    "baum_welch",
    "REWARD_TREATMENTS",
    "prepare_rewards",
    "with_known",
]

@dataclass
class EMResult:
    """What :func:`baum_welch` returns.

    Attributes
    ----------
    params : POMDPParameters, the final point model (after the last M-step)
    trace : list of float, the log-likelihood of the parameters entering each iteration
    iterations : int
    converged : bool
    counts : ExpectedCounts, of the last E-step
    reward_function : Tensor ``(A, S)`` or None, the learned R[a, s]
    reward_values : Tensor ``(K,)`` or None, the reward symbols' values ("observation" treatment)
    log_likelihood : float, of the data under ``params``
    restarts : list of float, the final log-likelihood of each initialisation
    seconds : float
    """

    params: POMDPParameters
    trace: list[float]
    iterations: int
    converged: bool
    counts: ExpectedCounts
    reward_function: Tensor | None = None
    reward_values: Tensor | None = None
    log_likelihood: float = float("nan")
    restarts: list[float] = field(default_factory=list)
    seconds: float = 0.0


def m_step(counts: ExpectedCounts, previous: POMDPParameters, prior_count: float = 0.0,
           fixed: FixedParts | None = None, known: POMDPParameters | None = None) -> POMDPParameters:
    """Eq. 6.29-6.31: each row of counts normalised. With ``prior_count`` c > 0, the MAP estimate
    under a symmetric Dirichlet(1 + c) prior ((n + c) / (sum n + K c), add-c smoothing).
    A row with no counts (a state-action never reached) keeps its previous value, since
    eq. 6.30 is 0/0 there."""
    def norm(k, n, prev):
        n = n + prior_count
        s = n.sum(-1, keepdim=True)
        return torch.where(s > 0, n / s.clamp_min(1e-300), prev)

    return with_known(counts.map(norm, previous, cls=POMDPParameters), known, fixed)


def baum_welch(
    batch: EpisodeBatch,
    num_states: int,
    *,
    init: POMDPParameters | None = None,
    restarts: int = 1,
    generator: torch.Generator | None = None,
    iterations: int = 100,
    tolerance: float = 1e-6,
    prior_count: float = 0.0,
    tied: bool = True,
    fixed: FixedParts | None = None,
    known: POMDPParameters | None = None,
    rewards: str | None = None,
    monitor_round_off: float = 1e-9,
    progress: Callable[[int, int, float], object] | None = None,
) -> EMResult:
    """Maximum-likelihood EM for a POMDP with actions (thesis 6.3.2).

    Parameters
    ----------
    batch : EpisodeBatch of B episodes
    num_states : int, S
    init : POMDPParameters, optional; the start (otherwise ``restarts`` random starts drawn with
        ``generator``, rows uniform on the simplex, the best final log-likelihood kept)
    iterations, tolerance : the iteration limit and the convergence threshold on the increase
    prior_count : add-c smoothing in the M-step (0: maximum likelihood)
    tied : the thesis' action-free Z[s, o] (True) or O[a, s', o] with an initial_observation
    fixed, known : rows held at known values (:class:`FixedParts`)
    rewards : None, "observation" or "occupancy" (module docstring)
    progress : optional callable ``(restart, iteration, value)`` for log lines

    Raises
    ------
    BoundDecreasedError if the log-likelihood decreases by more than round-off.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be at least 1, got {iterations}")
    if restarts < 1:
        raise ValueError(f"restarts must be at least 1, got {restarts}")
    if num_states < 1:
        raise ValueError(f"num_states must be at least 1, got {num_states}")
    values, symbols = prepare_rewards(batch, rewards)
    occupancy = rewards == "occupancy"
    start = time.perf_counter()
    best: EMResult | None = None
    finals: list[float] = []
    for r in range(restarts if init is None else 1):
        if init is None:
            if generator is None:
                raise ValueError("random initialisation needs a generator (torch.Generator) for reproducibility")
            params = POMDPParameters.random(num_states, batch.num_actions, batch.num_observations, generator,
                                            tied=tied, num_rewards=0 if values is None else len(values),
                                            device=batch.device)
        else:
            params = init.to(device=batch.device)
        params = with_known(params, known, fixed)
        monitor = ConvergenceMonitor(tolerance, monitor_round_off)
        for it in range(iterations):
            counts = e_step(params, batch, symbols, occupancy)
            monitor.report(float(counts.log_likelihood))
            if progress is not None:
                progress(r, it, monitor.history[-1])
            params = m_step(counts, params, prior_count, fixed, known)
            if monitor.converged:
                break
        final = e_step(params, batch, symbols, occupancy)
        ll = float(final.log_likelihood)
        finals.append(ll)
        result = EMResult(params, list(monitor.history), len(monitor.history), monitor.converged, final,
                          learned_reward(final, params, rewards, values), values, ll)
        if best is None or ll > best.log_likelihood:
            best = result
    best.restarts = finals
    best.seconds = time.perf_counter() - start
    return best
