"""The fully observable case (thesis 3.3.1) against plain loops and against the hidden-state code."""

from __future__ import annotations

import torch

from ignota.inference.forward_backward import expected_counts
from ignota.inference.fully_observable import add_one, dirichlet_posterior, maximum_likelihood, observed_counts
from ignota.models import RandomAgent, TabularPOMDP, sample_episodes
from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch, POMDPParameters


def _data(seed=0):
    g = torch.Generator().manual_seed(seed)
    p = POMDPParameters.random(4, 2, 3, g, tied=False)
    world = TabularPOMDP.from_arrays(p.transition, p.observation, torch.zeros(2, 4), initial_observation=p.initial_observation)
    eps = sample_episodes(world, RandomAgent(2), 12, g, max_steps=9)
    return eps, EpisodeBatch.from_episodes(eps, num_observations=3, num_actions=2, with_states=True)


def test_counts_ml_add_one_posterior():
    eps, batch = _data()
    n = torch.zeros(2, 4, 4)
    z = torch.zeros(2, 4, 3)
    for e in eps:
        for t, a in enumerate(e.actions):
            n[a, e.states[t], e.states[t + 1]] += 1
            z[a, e.states[t + 1], e.observations[t + 1]] += 1
    c = observed_counts(batch, 4, tied=False)
    torch.testing.assert_close(c.transition, n, rtol=0, atol=0)
    torch.testing.assert_close(c.observation, z, rtol=0, atol=0)
    assert c.initial.sum().item() == len(eps)
    ml = maximum_likelihood(c).transition
    rows = n.sum(-1, keepdim=True)
    torch.testing.assert_close(ml, torch.where(rows > 0, n / rows.clamp_min(1), torch.full_like(n, 0.25)))
    torch.testing.assert_close(add_one(c).transition, (n + 1) / (4 + rows))  # eq. 3.26
    prior = DirichletPrior.uniform(4, 2, 3, count=0.25, tied=False)
    torch.testing.assert_close(dirichlet_posterior(prior, c).transition, n + 0.25)  # eq. 3.29


def test_same_as_hidden_code_with_a_noiseless_sensor():
    """Observing the state through an identity sensor: forward-backward's expected counts are
    the observed counts."""
    eps, batch = _data(1)
    sensed = EpisodeBatch(batch.states, batch.actions, batch.lengths, num_observations=4, num_actions=2)
    p = POMDPParameters.random(4, 2, 4, torch.Generator().manual_seed(2), tied=True)
    p = POMDPParameters(p.initial, p.transition, torch.eye(4))
    hidden = expected_counts(p, sensed)
    seen = observed_counts(batch, 4, tied=True)
    torch.testing.assert_close(hidden.transition, seen.transition, atol=1e-12, rtol=0)
    torch.testing.assert_close(hidden.initial, seen.initial, atol=1e-12, rtol=0)
