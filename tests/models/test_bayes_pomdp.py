"""The Bayesian POMDP's Pyro model scored by TraceEnum_ELBO against forward-backward; data and priors."""

from __future__ import annotations

import json
import math

import pytest
import torch

import pyro
from pyro import poutine
from pyro.infer import TraceEnum_ELBO, infer_discrete

from ignota.inference.forward_backward import expected_counts
from ignota.models import RandomAgent, TabularPOMDP, sample_episodes
from ignota.models.bayes_pomdp import (
    DirichletPrior,
    EpisodeBatch,
    FixedParts,
    POMDPParameters,
    bayes_pomdp_model,
    biased_prior,
    mixed_prior,
)


def _batch(seed, A=2, O=3, S=3, episodes=4, steps=5, tied=True):
    g = torch.Generator().manual_seed(seed)
    p = POMDPParameters.random(S, A, O, g, tied=tied)
    world = TabularPOMDP.from_arrays(p.transition, p.observation, torch.randn(A, S, generator=g).round(),
                                     initial_observation=p.observation if tied else p.initial_observation)
    eps = sample_episodes(world, RandomAgent(A), episodes, g, max_steps=steps)
    if episodes > 1:
        eps[1].observations, eps[1].actions, eps[1].rewards = eps[1].observations[:2], eps[1].actions[:1], eps[1].rewards[:1]
    return EpisodeBatch.from_episodes(eps, num_observations=O, num_actions=A), g


def _enum_log_lik(batch, prior, theta, **kw):
    """-TraceEnum_ELBO loss of the model with theta conditioned, minus ln p(theta): ln p(o | theta)."""
    data = theta.tables()
    model = poutine.condition(bayes_pomdp_model, data=data)
    loss = TraceEnum_ELBO(max_plate_nesting=1).loss(model, lambda *a, **k: None, batch, prior, **kw)
    return -loss - prior.log_prob(theta).item()


@pytest.mark.parametrize("tied", [True, False])
def test_model_scores_like_forward_backward(tied):
    batch, g = _batch(0, tied=tied)
    assert batch.lengths.tolist()[1] == 2 and batch.lengths.max() > 2  # padding exercised
    prior = DirichletPrior.uniform(3, 2, 3, count=1.3, tied=tied)
    theta = prior.sample(g)
    fb = expected_counts(theta, batch).log_likelihood.item()
    assert _enum_log_lik(batch, prior, theta) == pytest.approx(fb, abs=1e-9)


def test_model_with_rewards_as_observations():
    batch, g = _batch(1)
    K = len(batch.reward_values())
    prior = DirichletPrior.uniform(3, 2, 3, count=1.0, num_rewards=K)
    theta = prior.sample(g)
    fb = expected_counts(theta, batch).log_likelihood.item()
    assert _enum_log_lik(batch, prior, theta) == pytest.approx(fb, abs=1e-9)


def test_fixed_rows_use_known_values():
    batch, g = _batch(2)
    prior = DirichletPrior.uniform(3, 2, 3)
    known = prior.sample(g)
    theta = prior.sample(g)
    fixed = FixedParts(transition=True)
    fb = expected_counts(known.map(lambda k, v, th: v if k == "transition" else th, theta), batch).log_likelihood.item()
    assert _enum_log_lik(batch, prior, theta, known=known, fixed=fixed) == pytest.approx(fb, abs=1e-9)


def test_infer_discrete_decodes_the_viterbi_path():
    """MAP decoding by infer_discrete (temperature 0) against brute force over state paths."""
    import itertools

    batch, g = _batch(3, episodes=1, steps=5)
    prior = DirichletPrior.uniform(3, 2, 3)
    theta = prior.sample(g)
    model = poutine.condition(bayes_pomdp_model, data=theta.tables())
    decoder = infer_discrete(model, first_available_dim=-2, temperature=0)
    trace = poutine.trace(decoder).get_trace(batch, prior)
    T = batch.max_length
    path = [int(trace.nodes[f"s_{t}"]["value"].item()) for t in range(T)]
    o, a = batch.observations[0].tolist(), batch.actions[0].tolist()

    def logp(seq):
        v = math.log(theta.initial[seq[0]]) + math.log(theta.observation[seq[0], o[0]])
        for t in range(1, T):
            v += math.log(theta.transition[a[t - 1], seq[t - 1], seq[t]]) + math.log(theta.observation[seq[t], o[t]])
        return v

    best = max(itertools.product(range(3), repeat=T), key=logp)
    assert path == list(best)


def test_episode_batch_from_jsonl(tmp_path):
    f = tmp_path / "e.jsonl"
    f.write_text(json.dumps({"observations": [0, 1, 2], "actions": [1, 0], "rewards": [1.0, -1.0], "states": [0, 0, 1]})
                 + "\n\n" + json.dumps({"observations": [2], "actions": [], "rewards": [], "states": [1]}) + "\n")
    b = EpisodeBatch.from_jsonl(f, with_states=True)
    assert b.observations.tolist() == [[0, 1, 2], [2, 0, 0]]
    assert b.actions.tolist() == [[1, 0], [0, 0]] and b.lengths.tolist() == [3, 1]
    assert b.num_actions == 2 and b.num_observations == 3
    assert b.reward_values().tolist() == [-1.0, 1.0] and b.reward_symbols().tolist() == [[1, 0], [0, 0]]
    hmm_only = tmp_path / "h.jsonl"
    hmm_only.write_text('{"observations": [0, 1]}\n{"observations": [1, 1, 0]}\n')
    h = EpisodeBatch.from_jsonl(hmm_only)
    assert h.num_actions == 1 and h.rewards is None and h.actions.shape == (2, 2)
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"observations": [0, 1], "actions": [0, 1]}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl: episode 1: 2 observations need 1 actions, got 2"):
        EpisodeBatch.from_jsonl(bad)
    bad.write_text('{"observations": [0]}\nnot json\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:2: not valid JSON"):
        EpisodeBatch.from_jsonl(bad)


def test_prior_helpers_match_the_thesis():
    v = torch.tensor([0.0, 1.0, 0.0, 0.0])
    torch.testing.assert_close(biased_prior(v, 1, 0.5), torch.tensor([1 / 4.5, 1.5 / 4.5, 1 / 4.5, 1 / 4.5]))  # eq. 6.54
    torch.testing.assert_close(biased_prior(v, 5, 20), torch.tensor([5 / 24, 25 / 24, 5 / 24, 5 / 24]))  # eq. 6.55
    T = torch.eye(11)[None]
    p = mixed_prior(T, 0.2, 10)
    torch.testing.assert_close(p.sum(-1), torch.full((1, 11), 5.0))  # n / 2 pseudo-counts per row
    torch.testing.assert_close(p[0, 0, 0], torch.tensor(5 * (0.2 + 0.8 / 11)))
    with pytest.raises(ValueError, match="mixing proportion"):
        mixed_prior(T, 1.5, 10)
    with pytest.raises(ValueError, match="zero entries"):
        biased_prior(v, 0, 1)


def test_point_models_and_sampling(generator):
    prior = DirichletPrior(torch.tensor([2.0, 1.0]), torch.tensor([[[3.0, 1.0], [2.0, 0.5]]]), torch.tensor([[4.0, 2.0], [0.5, 0.5]]))
    torch.testing.assert_close(prior.mean().transition, torch.tensor([[[0.75, 0.25], [0.8, 0.2]]]))
    mode = prior.mode()
    torch.testing.assert_close(mode.transition[0, 0], torch.tensor([1.0, 0.0]))  # (3-1, 1-1)/2
    torch.testing.assert_close(mode.transition[0, 1], torch.tensor([1.0, 0.0]))  # alpha_2 < 1: face
    torch.testing.assert_close(mode.observation[1], torch.tensor([0.5, 0.5]))  # all <= 1: the mean
    pomdp = mode.to_pomdp(reward=torch.tensor([[1.0, 0.0]]), discount=0.9)
    assert pomdp.num_states == 2 and pomdp.discount == 0.9
    draws = torch.stack([prior.sample(generator).transition[0, 0, 0] for _ in range(4000)])
    # Beta(3, 1): mean 0.75, sd 0.19; the mean of 4000 draws is within 4 sd (failure rate ~6e-5)
    assert abs(draws.mean().item() - 0.75) < 4 * 0.1936 / math.sqrt(4000)
    kl = prior.kl(prior)
    assert abs(kl.item()) < 1e-12


def test_batch_indexing_and_single_step_episodes(generator):
    from ignota.inference.vbem import vbem

    batch, _ = _batch(4)
    sub = batch[torch.tensor([1])]
    assert sub.max_length == 2 and sub.observations.shape == (1, 2) and sub.num_actions == batch.num_actions
    ones = EpisodeBatch.from_lists([[0], [1], [1]], num_observations=2)
    assert ones.actions.shape == (3, 0)
    res = vbem(ones, DirichletPrior.uniform(2, 1, 2), generator=generator, iterations=5)
    assert math.isfinite(res.final_bound) and res.counts.transition.sum().item() == 0
    assert res.counts.initial.sum().item() == pytest.approx(3.0)
