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


def _site_values(prior, theta, fixed=None):
    """theta as the model's Dirichlet site values: the learned rows only (sample_tables)."""
    out = {}
    for k, a in prior.tables().items():
        mask = fixed.mask(k, a) if fixed is not None else torch.zeros(a.shape[:-1], dtype=torch.bool)
        if bool(mask.all()):
            continue
        v = getattr(theta, k)
        out[k] = v if not bool(mask.any()) else v.reshape(-1, v.shape[-1])[~mask.reshape(-1)]
    return out


def _elbo(hidden, **kw):
    """TraceEnum_ELBO; the collapsed model has no site left to enumerate (its scan sums the
    states), which Pyro would warn about."""
    return TraceEnum_ELBO(max_plate_nesting=1, strict_enumeration_warning=hidden != "collapsed", **kw)


def _enum_log_lik(batch, prior, theta, hidden="collapsed", **kw):
    """-TraceEnum_ELBO loss of the model with theta conditioned, minus ln p(theta): ln p(o | theta)."""
    data = _site_values(prior, theta, kw.get("fixed"))
    model = poutine.condition(bayes_pomdp_model, data=data)
    loss = _elbo(hidden).loss(model, lambda *a, **k: None, batch, prior, hidden=hidden, **kw)
    trace = poutine.trace(model).get_trace(batch, prior, hidden=hidden, **kw)
    log_prior = sum(trace.nodes[k]["fn"].log_prob(v).sum().item() for k, v in data.items())
    return -loss - log_prior


def _particle_log_lik(batch, prior, theta, hidden="collapsed", particles=4, **kw):
    """The same through a point-mass guide with vectorised particles: the site values carry the
    particle dimension, so the model must be batch-shape aware."""
    import pyro.distributions as dist

    data = _site_values(prior, theta, kw.get("fixed"))

    def guide(*args, **kwargs):
        for k, v in data.items():
            pyro.sample(k, dist.Delta(v, event_dim=v.dim()))

    elbo = _elbo(hidden, num_particles=particles, vectorize_particles=True)
    loss = elbo.loss(bayes_pomdp_model, guide, batch, prior, hidden=hidden, **kw)
    trace = poutine.trace(poutine.condition(bayes_pomdp_model, data=data)).get_trace(batch, prior, hidden=hidden, **kw)
    return -loss - sum(trace.nodes[k]["fn"].log_prob(v).sum().item() for k, v in data.items())


HIDDEN = ["collapsed", "enumerate"]


@pytest.mark.parametrize("hidden", HIDDEN)
@pytest.mark.parametrize("tied", [True, False])
def test_model_scores_like_forward_backward(tied, hidden):
    batch, g = _batch(0, tied=tied)
    assert batch.lengths.tolist()[1] == 2 and batch.lengths.max() > 2  # padding exercised
    prior = DirichletPrior.uniform(3, 2, 3, count=1.3, tied=tied)
    theta = prior.sample(g)
    fb = expected_counts(theta, batch).log_likelihood.item()
    assert _enum_log_lik(batch, prior, theta, hidden) == pytest.approx(fb, abs=1e-9)
    assert _particle_log_lik(batch, prior, theta, hidden) == pytest.approx(fb, abs=1e-9)


@pytest.mark.parametrize("hidden", HIDDEN)
def test_model_with_rewards_as_observations(hidden):
    batch, g = _batch(1)
    K = len(batch.reward_values())
    prior = DirichletPrior.uniform(3, 2, 3, count=1.0, num_rewards=K)
    theta = prior.sample(g)
    fb = expected_counts(theta, batch).log_likelihood.item()
    assert _enum_log_lik(batch, prior, theta, hidden) == pytest.approx(fb, abs=1e-9)
    assert _particle_log_lik(batch, prior, theta, hidden) == pytest.approx(fb, abs=1e-9)


@pytest.mark.parametrize("hidden", HIDDEN)
def test_fixed_rows_use_known_values_and_are_not_latent(hidden):
    batch, g = _batch(2, tied=False)
    prior = DirichletPrior.uniform(3, 2, 3, tied=False)
    known = prior.sample(g)
    theta = prior.sample(g)
    obs_rows = torch.zeros(2, 3, dtype=torch.bool)
    obs_rows[1] = True  # the observation rows of action 1 are known
    fixed = FixedParts(transition=True, observation=obs_rows)
    mix = POMDPParameters(theta.initial, known.transition,
                          torch.where(obs_rows.unsqueeze(-1), known.observation, theta.observation),
                          theta.initial_observation)
    fb = expected_counts(mix, batch).log_likelihood.item()
    assert _enum_log_lik(batch, prior, theta, hidden, known=known, fixed=fixed) == pytest.approx(fb, abs=1e-9)
    assert _particle_log_lik(batch, prior, theta, hidden, known=known, fixed=fixed) == pytest.approx(fb, abs=1e-9)
    trace = poutine.trace(bayes_pomdp_model).get_trace(batch, prior, known, fixed, hidden=hidden)
    assert "transition" not in trace.nodes  # a fixed table is no site
    assert trace.nodes["observation"]["value"].shape == (3, 3)  # only the three learned rows
    with pytest.raises(ValueError, match="fixed rows of transition need their values"):
        bayes_pomdp_model(batch, prior, None, fixed)


def test_svi_step_is_fast_on_100_by_300():
    """One SVI step with TraceEnum_ELBO on 100 episodes x 300 steps, 11 states (the issue's
    target is under 0.2 s on an idle machine; asserted at 1 s here because the test machine is shared)."""
    import time

    from pyro.infer import SVI
    from pyro.infer.autoguide import AutoDelta
    from pyro.optim import Adam

    g = torch.Generator().manual_seed(0)
    B, T, S, A, O = 100, 300, 11, 3, 10
    batch = EpisodeBatch(torch.randint(O, (B, T), generator=g), torch.randint(A, (B, T - 1), generator=g),
                         torch.full((B,), T), num_observations=O, num_actions=A)
    prior = DirichletPrior.uniform(S, A, O, tied=False)
    pyro.clear_param_store()
    model = lambda: bayes_pomdp_model(batch, prior)  # noqa: E731
    svi = SVI(model, AutoDelta(model), Adam({"lr": 0.01}), _elbo("collapsed"))
    svi.step()
    start = time.perf_counter()
    loss = svi.step()
    seconds = time.perf_counter() - start
    pyro.clear_param_store()
    assert math.isfinite(loss)
    assert seconds < 1.0, seconds


def test_infer_discrete_decodes_the_viterbi_path():
    """MAP decoding by infer_discrete (temperature 0) against brute force over state paths."""
    import itertools

    batch, g = _batch(3, episodes=1, steps=5)
    prior = DirichletPrior.uniform(3, 2, 3)
    theta = prior.sample(g)
    model = poutine.condition(bayes_pomdp_model, data=theta.tables())
    decoder = infer_discrete(model, first_available_dim=-2, temperature=0)
    trace = poutine.trace(decoder).get_trace(batch, prior, hidden="enumerate")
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
    with pytest.raises(ValueError, match=r"bad.jsonl:1: episode 1: 2 observations need 1 actions, got 2"):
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


def test_compiled_and_scan_likelihoods_agree_with_gradients(generator):
    """The model's two likelihood paths: the compiled kernel (Fisher-identity gradients) and the
    log-space scan (autograd), values and gradients, with a batch of parameters (particles)."""
    from ignota.models.action_hmm import compiled_log_likelihood, scan_log_likelihood

    P, B, T, S, A = 2, 4, 6, 3, 2
    init = torch.distributions.Dirichlet(torch.ones(P, 1, S)).sample()
    trans = torch.distributions.Dirichlet(torch.ones(P, 1, A, S, S)).sample()
    lik = torch.rand(P, B, T, S, generator=generator) + 0.05
    acts = torch.randint(A, (B, T - 1), generator=generator)
    lengths = torch.tensor([6, 2, 1, 5])
    xs = [x.clone().requires_grad_(True) for x in (init, trans, lik)]
    ys = [x.clone().requires_grad_(True) for x in (init, trans, lik)]
    w = torch.rand(P, B, generator=generator)  # unequal upstream gradients exercise the reweighted pass
    a = compiled_log_likelihood(*xs, acts, lengths)
    b = scan_log_likelihood(*(y.log() for y in ys), acts, lengths)
    torch.testing.assert_close(a, b, atol=1e-10, rtol=0)
    ga = torch.autograd.grad((a * w).sum(), xs)
    gb = torch.autograd.grad((b * w).sum(), ys)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, atol=1e-9, rtol=0)
    f = lambda i, t, l: compiled_log_likelihood(i, t, l, acts, lengths)  # noqa: E731
    assert torch.autograd.gradcheck(f, [x.detach()[:1].clone().requires_grad_(True) for x in (init, trans, lik)],
                                    eps=1e-6, atol=1e-7)


@pytest.mark.gpu
def test_model_likelihood_on_cuda_matches_cpu(generator):
    """On CUDA the model's likelihood takes the log-space scan; its value and gradients match the
    CPU's compiled path (needs a CUDA device)."""
    if not torch.cuda.is_available():
        pytest.fail("the gpu tier needs a CUDA device")
    from ignota.models.action_hmm import episode_likelihood

    batch, g = _batch(4, tied=False, episodes=6, steps=40)
    theta = DirichletPrior.uniform(3, 2, 3, tied=False).sample(g)

    def score(device):
        t = {k: v.to(device).requires_grad_(True) for k, v in theta.tables().items()}
        d = episode_likelihood(t["initial"], t["transition"], t["observation"], batch.actions.to(device),
                               batch.lengths.to(device), tied=False, initial_observation=t["initial_observation"])
        lp = d.log_prob(batch.observations.to(device)).sum()
        grads = torch.autograd.grad(lp, list(t.values()))
        return lp.item(), [x.cpu() for x in grads]

    (a, ga), (b, gb) = score("cpu"), score("cuda")
    assert a == pytest.approx(b, abs=1e-9)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, atol=1e-9, rtol=0)
