"""Learning when the states are observed (thesis 3.3.1): counts, ML, add-one, Bayes-adaptive MDP.

The counts come from the same code as the hidden case: the posterior over states is a one-hot
vector, so the expected transition counts are :func:`~ignota.inference.forward_backward.transition_counts`
of one-hot rows (n^a_{ij} of eq. 3.25), and the observation counts are the same index-add as
:func:`~ignota.inference.forward_backward.expected_counts`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch, ExpectedCounts, POMDPParameters

from .forward_backward import transition_counts

__all__ = ["observed_counts", "maximum_likelihood", "add_one", "dirichlet_posterior"]


def observed_counts(batch: EpisodeBatch, num_states: int, tied: bool = True) -> ExpectedCounts:
    """Counts n of initial states, transitions n^a_{ij} (A, S, S) and observations, from
    ``batch.states`` (shape ``(B, T)``), as :class:`ExpectedCounts`."""
    if batch.states is None:
        raise ValueError("the batch has no states: the fully observable case needs batch.states")
    states = batch.states
    if states.numel() and (int(states.max()) >= num_states or int(states.min()) < 0):
        raise ValueError(f"states must lie in 0..{num_states - 1}, got {int(states.min())}..{int(states.max())}")
    dtype = torch.float64
    onehot = torch.nn.functional.one_hot(states, num_states).to(dtype) * batch.mask.unsqueeze(-1)  # (B, T, S)
    A, O, S = batch.num_actions, batch.num_observations, num_states
    acts = torch.where(batch.action_mask, batch.actions, torch.full_like(batch.actions, A))  # A: padding, dropped
    trans = transition_counts(onehot[:, :-1].reshape(-1, S), onehot[:, 1:].reshape(-1, S), acts.reshape(-1), A)
    obs = batch.observations
    if tied:
        obs_counts = onehot.new_zeros(O, S).index_add_(0, obs.reshape(-1), onehot.reshape(-1, S)).T.contiguous()
        init_obs = None
    else:
        e = torch.cat([torch.zeros_like(obs[:, :1]), batch.actions + 1], 1)
        full = onehot.new_zeros((A + 1) * O, S).index_add_(0, (e * O + obs).reshape(-1), onehot.reshape(-1, S))
        full = full.view(A + 1, O, S).transpose(1, 2)
        init_obs, obs_counts = full[0].contiguous(), full[1:].contiguous()
    return ExpectedCounts(onehot[:, 0].sum(0), trans, obs_counts, init_obs)


def maximum_likelihood(counts: ExpectedCounts) -> POMDPParameters:
    """Eq. 3.25: n_{ij} / sum_j' n_{ij'}; a row never visited gets the uniform distribution
    (eq. 3.25 is 0/0 there)."""
    def ml(k, n):
        s = n.sum(-1, keepdim=True)
        return torch.where(s > 0, n / s.clamp_min(1e-300), torch.full_like(n, 1.0 / n.shape[-1]))
    return counts.map(ml, cls=POMDPParameters)


def add_one(counts: ExpectedCounts) -> POMDPParameters:
    """Eq. 3.26: (n_{ij} + 1) / (|row| + sum_j' n_{ij'}) (|S| for transitions)."""
    return counts.map(lambda k, n: (n + 1) / (n.shape[-1] + n.sum(-1, keepdim=True)), cls=POMDPParameters)


def dirichlet_posterior(prior: DirichletPrior, counts: ExpectedCounts) -> DirichletPrior:
    """Eq. 3.29: Dirichlet(alpha + n), the Bayes-adaptive MDP's posterior."""
    return prior.update(counts)
