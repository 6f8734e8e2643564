"""GAPS: batch finite-horizon policy gradient for finite state controllers (thesis 4.4.1;
Meuleau, Peshkin, Kim and Kaelbling 1999).

Each reward ``gamma^t r_t`` weights the score terms of every choice made before it (eq. 4.12):
the actions ``a_0..a_t`` and the memory moves ``m_0 -> m_1 .. m_{t-1} -> m_t``. With Boltzmann
weights the score of choosing ``j`` from a row is ``d log mu_j / d w_i = (1[i = j] - mu_i) / tau``,
so the estimate for an action weight is

``Delta w_a[m, a'] = sum_t gamma^t r_t (N^{m,a'}(t) - mu_a[m, a'] N^m(t)) / tau``

and likewise for transition weights with ``N^{m,o,m'}(t)`` and ``N^{m,o}(t)`` (eq. 4.14-4.15).
The thesis prints only the chosen entry's term ``(1 - mu)/tau`` and drops ``-mu_i/tau`` for the
entries not chosen; the full score is used here (see ``docs/deviations.md``), and the tests
check the averaged estimate against the autograd gradient of the exact value
(:func:`ignota.policies.fsc_evaluation.fsc_value`). The update is eq. 4.16-4.17,
``w <- w + alpha Delta w``, applied once per batch of episodes (the average over the batch).

The counts are accumulated inside the rollout kernel (:func:`ignota.policies.rollout.rollout`
with ``gradient=True``) by a backward pass over each episode's choices.

**With torch optimisers.** :func:`gaps_backward` writes ``-Delta w`` (the gradient of the loss
``-E[return]``) into each parameter's ``.grad``, in the parameter's own dtype and device and
accumulating as ``backward()`` does, so ``torch.optim.SGD(fsc.parameters(), lr=alpha)`` takes
exactly the step of eq. 4.16-4.17 in place and ``Adam`` or any other optimiser can replace it.
:func:`gaps_surrogate` is the same as a scalar loss whose ``backward()`` gives that gradient.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import torch
from torch import Tensor

from .fsc import FSC, FSCPopulation
from .rollout import _as_population, _as_world, rollout

if TYPE_CHECKING:
    import gymnasium

    from ignota.models import TabularPOMDP

    from .rollout import WorldTables

__all__ = ["GAPSEstimate", "gaps_gradient", "gaps_step", "gaps_backward", "gaps_surrogate", "gaps"]


@dataclass
class GAPSEstimate:
    """The averaged GAPS estimate for each member.

    action_gradient : shape ``(P, N_max, A)``; transition_gradient : ``(P, N_max, O, N_max)``;
    mean_return : ``(P,)``; env_steps : all steps simulated."""

    action_gradient: Tensor
    transition_gradient: Tensor
    mean_return: Tensor
    env_steps: int


def gaps_gradient(world: TabularPOMDP | WorldTables | gymnasium.Env | gymnasium.vector.VectorEnv, policy: FSC | FSCPopulation, episodes: int, generator: torch.Generator, max_steps: int = 1000,
                  engine: str = "auto") -> GAPSEstimate:
    """Estimate ``d E[sum_t gamma^t r_t] / d weights`` from ``episodes`` episodes per member
    (thesis eq. 4.12, 4.14-4.15, with the full softmax score). ``world`` and ``engine`` as in
    :func:`ignota.policies.rollout.rollout` (a gymnasium environment works too)."""
    pop = _as_population(policy)
    res = rollout(world, pop, episodes, generator, max_steps=max_steps, gradient=True, engine=engine)
    return GAPSEstimate(res.action_gradient, res.transition_gradient, res.mean_returns(pop.population), res.env_steps)


def gaps_step(policy: FSC | FSCPopulation, estimate: GAPSEstimate, step_size: float) -> FSC | FSCPopulation:
    """Eq. 4.16-4.17: weights plus ``step_size`` times the estimate (a new FSC or population)."""
    if isinstance(policy, FSC):
        n = policy.num_states
        aw = policy.action_weights.detach() + step_size * estimate.action_gradient[0, :n].to(policy.action_weights)
        tw = policy.transition_weights.detach() + step_size * estimate.transition_gradient[0, :n, :, :n].to(policy.transition_weights)
        return FSC(aw, tw, policy.tau, policy.initial_state)
    pop = _as_population(policy)
    mask = pop.state_mask()
    ga = estimate.action_gradient.to(pop.action_weights) * mask[:, :, None]
    gc = estimate.transition_gradient.to(pop.action_weights) * (mask[:, :, None, None] & mask[:, None, None, :])
    return FSCPopulation(pop.action_weights + step_size * ga, pop.transition_weights + step_size * gc,
                         pop.sizes.clone(), pop.tau, pop.initial_states.clone())


def _ascent(policy, estimate: GAPSEstimate) -> list[tuple[Tensor, Tensor]]:
    """(parameter, Delta w in the parameter's dtype and device, zero on padding) pairs."""
    if isinstance(policy, FSC):
        n = policy.num_states
        ga = estimate.action_gradient[0, :n]
        gc = estimate.transition_gradient[0, :n, :, :n]
    elif isinstance(policy, FSCPopulation):
        mask = policy.state_mask().to("cpu")
        ga = estimate.action_gradient * mask[:, :, None]
        gc = estimate.transition_gradient * (mask[:, :, None, None] & mask[:, None, None, :])
    else:
        raise TypeError(f"expected an FSC or FSCPopulation, got {type(policy).__name__}")
    pairs = []
    for param, g in ((policy.action_weights, ga), (policy.transition_weights, gc)):
        if tuple(g.shape) != tuple(param.shape):
            raise ValueError(f"estimate of shape {tuple(g.shape)} does not fit parameter {tuple(param.shape)}")
        pairs.append((param, g.to(dtype=param.dtype, device=param.device)))
    return pairs


def gaps_surrogate(policy: FSC | FSCPopulation, estimate: GAPSEstimate) -> Tensor:
    """A scalar loss whose gradient in the policy's weights is ``-Delta w`` (the GAPS estimate,
    negated for minimisation): ``-(sum w * Delta w)`` with ``Delta w`` held constant. Its value
    means nothing; ``surrogate.backward()`` followed by an optimiser step is a GAPS step."""
    return -sum((param * g).sum() for param, g in _ascent(policy, estimate))


def gaps_backward(world: TabularPOMDP | WorldTables | gymnasium.Env | gymnasium.vector.VectorEnv, policy: FSC | FSCPopulation, episodes: int, generator: torch.Generator, max_steps: int = 1000,
                  engine: str = "auto") -> GAPSEstimate:
    """Estimate the GAPS gradient from ``episodes`` episodes and add ``-Delta w`` into the
    ``.grad`` of ``policy``'s weights (each in its own dtype and device; ``.grad`` is created
    when None, accumulated otherwise, as ``backward()`` does). Returns the estimate.

    ``policy`` is an FSC or an FSCPopulation (padded entries get zero gradient)."""
    estimate = gaps_gradient(world, policy, episodes, generator, max_steps, engine)
    for param, g in _ascent(policy, estimate):
        if param.grad is None:
            param.grad = -g
        else:
            param.grad.sub_(g)
    return estimate


def gaps(world: TabularPOMDP | WorldTables | gymnasium.Env | gymnasium.vector.VectorEnv, policy: FSC | FSCPopulation, iterations: int, episodes: int, step_size: float, generator: torch.Generator,
         max_steps: int = 1000, callback: Callable[[int, GAPSEstimate], object] | None = None, optimizer: torch.optim.Optimizer | None = None,
         engine: str = "auto") -> tuple[FSC | FSCPopulation, list[float | list[float]]]:
    """Plain GAPS: ``iterations`` batches of ``episodes`` episodes, one step after each.

    Without ``optimizer`` the step is eq. 4.16-4.17 with ``step_size`` and a new policy is
    returned each time; with ``optimizer`` (over ``policy.parameters()``; ``step_size`` is then
    unused) the policy is stepped in place by :func:`gaps_backward` and ``optimizer.step()``.
    Returns ``(policy, history)`` with ``history`` the mean return of each batch (one row per
    member)."""
    if iterations < 0 or episodes < 1:
        raise ValueError(f"need iterations >= 0 and episodes >= 1, got {iterations}, {episodes}")
    tables = _as_world(world, engine)
    engine = "auto" if engine == "fast" else engine
    history = []
    for it in range(iterations):
        if optimizer is None:
            est = gaps_gradient(tables, policy, episodes, generator, max_steps, engine)
            policy = gaps_step(policy, est, step_size)
        else:
            optimizer.zero_grad(set_to_none=True)
            est = gaps_backward(tables, policy, episodes, generator, max_steps, engine)
            optimizer.step()
        history.append(est.mean_return.tolist())
        if callback is not None:
            callback(it, est)
    return policy, history
