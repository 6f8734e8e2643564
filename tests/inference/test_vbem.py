"""VBEM against hmmlearn's VariationalCategoricalHMM, its bound against Pyro's ELBO, and invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ignota.inference.baum_welch import BoundDecreasedError
from ignota.inference.vbem import lower_bound, vb_e_step, vbem
from ignota.models import RandomAgent, TabularPOMDP, sample_episodes
from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch, FixedParts, POMDPParameters

from .hmm_data import sample_hmm_batch, start_params, t

hmm = pytest.importorskip("hmmlearn.vhmm")


def hmmlearn_vb(X, lengths, S, O, priors, posteriors, n_iter):
    ref = hmm.VariationalCategoricalHMM(n_components=S, n_features=O, init_params="", params="ste",
                                        n_iter=n_iter, tol=-np.inf, implementation="scaling")
    ref.startprob_prior_, ref.transmat_prior_, ref.emissionprob_prior_ = priors
    ref.startprob_posterior_, ref.transmat_posterior_, ref.emissionprob_posterior_ = posteriors
    ref.fit(X, lengths)
    return ref


@pytest.mark.parametrize("prior_count", [1.0 / 3, 2.0])
def test_matches_hmmlearn_variational(prior_count):
    batch, _, X, lengths = sample_hmm_batch(2)
    S, O = 3, 4
    rng = np.random.default_rng(7)
    priors = (np.full(S, prior_count), np.full((S, S), prior_count), rng.uniform(0.5, 2.0, (S, O)))
    pi, T, Z = start_params(2, S, O)
    n = X.shape[0]
    posteriors = (pi * len(lengths), T * n / S, Z * n / S)  # hmmlearn's own style of start
    n_iter = 12
    ref = hmmlearn_vb(X, lengths, S, O, priors, posteriors, n_iter)
    prior = DirichletPrior(t(priors[0]), t(priors[1])[None], t(priors[2]))
    init = DirichletPrior(t(posteriors[0]), t(posteriors[1])[None], t(posteriors[2]))
    ours = vbem(batch, prior, init=init, iterations=n_iter, tolerance=-math.inf)
    np.testing.assert_allclose(ours.trace, list(ref.monitor_.history), rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours.posterior.initial.numpy(), ref.startprob_posterior_, rtol=1e-8, atol=1e-6)
    np.testing.assert_allclose(ours.posterior.transition[0].numpy(), ref.transmat_posterior_, rtol=1e-8, atol=1e-6)
    np.testing.assert_allclose(ours.posterior.observation.numpy(), ref.emissionprob_posterior_, rtol=1e-8, atol=1e-6)
    # the posterior-mean model is hmmlearn's startprob_/transmat_/emissionprob_
    mean = ours.posterior_mean()
    np.testing.assert_allclose(mean.transition[0].numpy(), ref.transmat_, atol=1e-9)
    np.testing.assert_allclose(mean.observation.numpy(), ref.emissionprob_, atol=1e-9)
    # state posteriors under that model, and its log-likelihood
    from ignota.inference.forward_backward import expected_counts
    counts = expected_counts(mean, batch, keep_posterior=True)
    flat = torch.cat([counts.posterior[b, :n] for b, n in enumerate(batch.lengths.tolist())]).numpy()
    np.testing.assert_allclose(flat, ref.predict_proba(X, lengths), atol=1e-6)
    assert counts.log_likelihood.item() == pytest.approx(ref.score(X, lengths), abs=1e-6)


def _multi_action_data(seed=0, episodes=15, steps=12):
    g = torch.Generator().manual_seed(seed)
    p = POMDPParameters.random(3, 2, 3, g, tied=True)
    world = TabularPOMDP.from_arrays(p.transition, p.observation, torch.zeros(2, 3))
    eps = sample_episodes(world, RandomAgent(2), episodes, g, max_steps=steps)
    return EpisodeBatch.from_episodes(eps, num_observations=3, num_actions=2), world


def test_bound_never_decreases_and_is_below_evidence(generator):
    batch, _ = _multi_action_data()
    prior = DirichletPrior.uniform(3, 2, 3, count=1.0)
    res = vbem(batch, prior, generator=generator, iterations=200, tolerance=1e-10)
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(res.trace, res.trace[1:]))
    assert res.final_bound >= res.trace[-1] - 1e-9
    # same seed, same numbers
    again = vbem(batch, prior, generator=torch.Generator().manual_seed(20091213), iterations=200, tolerance=1e-10)
    assert again.trace == res.trace


def _log_evidence_by_enumeration(batch, prior):
    """ln p(o) = ln sum_s prod Dirichlet-multinomial(counts(s)): exact, by enumerating state paths."""
    import itertools
    from ignota.inference.fully_observable import observed_counts
    from ignota.models.bayes_pomdp import _dirichlet_log_norm

    B, T = batch.observations.shape
    S = prior.num_states
    terms = []
    for path in itertools.product(range(S), repeat=B * T):
        states = torch.tensor(path).view(B, T)
        sub = EpisodeBatch(batch.observations, batch.actions, batch.lengths, states=states,
                           num_observations=batch.num_observations, num_actions=batch.num_actions)
        n = observed_counts(sub, S)
        post = prior.update(n)
        terms.append(sum((_dirichlet_log_norm(getattr(post, k)) - _dirichlet_log_norm(a)).sum()
                         for k, a in prior.tables().items()))
    return torch.logsumexp(torch.stack(terms), 0).item()


def test_bound_is_below_exact_evidence(generator):
    """F <= ln p(o) with ln p(o) by exhaustive enumeration (2 episodes of 3 steps, 2 states)."""
    batch = EpisodeBatch.from_lists([[0, 1, 1], [1, 0, 1]], [[0, 1], [1, 1]], num_observations=2, num_actions=2)
    prior = DirichletPrior.uniform(2, 2, 2, count=0.7)
    res = vbem(batch, prior, generator=generator, iterations=100, tolerance=1e-12)
    evidence = _log_evidence_by_enumeration(batch, prior)
    assert res.final_bound <= evidence + 1e-9
    # mean-field q(theta) q(s) on 6 observations is loose (label symmetry alone costs up to ln 2)
    assert res.final_bound > evidence - 3.0


def test_fixed_rows_and_action_dependent_observation(generator):
    """Tiger-style: learn only O[listen]; the fixed rows keep their values and add no KL."""
    from ignota.models.worlds import tiger

    world = tiger(discount=0.75, accuracy=0.85, episodic=False)
    g = torch.Generator().manual_seed(11)
    eps = sample_episodes(world, RandomAgent(3), 20, g, max_steps=10)
    batch = EpisodeBatch.from_episodes(eps, num_observations=2, num_actions=3)
    known = POMDPParameters.from_pomdp(world)
    prior = DirichletPrior.uniform(2, 3, 2, count=1.0, tied=False)
    obs_prior = prior.observation.clone()
    obs_prior[0] = torch.tensor([[5.0, 3.0], [3.0, 5.0]])
    prior = DirichletPrior(prior.initial, prior.transition, obs_prior, prior.initial_observation)
    fixed_obs = torch.ones(3, 2, dtype=torch.bool)
    fixed_obs[0] = False
    fixed = FixedParts(initial=True, transition=True, observation=fixed_obs, initial_observation=True)
    res = vbem(batch, prior, init=prior, iterations=100, tolerance=1e-10, fixed=fixed, known=known)
    mean = res.posterior_mean()
    torch.testing.assert_close(mean.transition, known.transition, rtol=0, atol=0)
    torch.testing.assert_close(mean.observation[1:], known.observation[1:], rtol=0, atol=0)
    torch.testing.assert_close(res.posterior.observation[1:], prior.observation[1:], rtol=0, atol=0)
    # with known states (transitions identity under listen) the listen counts are near-exact:
    # the posterior moved from the prior's 0.625 towards the true 0.85
    acc = mean.observation[0, 0, 0].item()
    assert 0.65 < acc < 0.99
    counts = res.counts
    assert counts.observation[0].sum().item() == pytest.approx(float((batch.actions[batch.action_mask] == 0).sum()), abs=1e-9)
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(res.trace, res.trace[1:]))
    pomdp = res.map_model().to_pomdp(template=world)
    assert pomdp.discount == 0.75 and pomdp.num_actions == 3


def test_init_from_baum_welch_and_rewards(generator):
    batch, _ = _multi_action_data(1)
    prior = DirichletPrior.uniform(3, 2, 3, count=1.0)
    res = vbem(batch, prior, generator=generator, init_baum_welch=True, iterations=50, rewards=None)
    assert res.iterations >= 1 and math.isfinite(res.final_bound)
    rb = EpisodeBatch(batch.observations, batch.actions, batch.lengths,
                      rewards=(batch.observations[:, :-1] == 1).to(torch.float64) * 2.0 - 1.0,
                      num_observations=3, num_actions=2)
    occ = vbem(rb, prior, generator=generator, iterations=30, rewards="occupancy")
    assert occ.reward_function.shape == (2, 3)
    k = len(rb.reward_values())
    prior_r = DirichletPrior.uniform(3, 2, 3, count=1.0, num_rewards=k)
    ro = vbem(rb, prior_r, generator=generator, iterations=30, rewards="observation")
    assert ro.reward_function.shape == (2, 3)
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(ro.trace, ro.trace[1:]))
    with pytest.raises(ValueError, match="needs a prior reward table"):
        vbem(rb, prior, generator=generator, rewards="observation")


def test_errors(generator):
    batch, _ = _multi_action_data()
    with pytest.raises(ValueError, match="the data has 2 actions, the prior 1"):
        vbem(batch, DirichletPrior.uniform(3, 1, 3), generator=generator)
    with pytest.raises(ValueError, match="needs a generator"):
        vbem(batch, DirichletPrior.uniform(3, 2, 3))
    with pytest.raises(ValueError, match="positive"):
        DirichletPrior.uniform(3, 2, 3, count=0.0)


def _elbo_samples(model, guide, n, seed):
    import pyro
    from pyro.infer import TraceEnum_ELBO

    pyro.set_rng_seed(seed)
    # with q(s) in the guide nothing is left to enumerate: TraceEnum_ELBO then is Trace_ELBO
    elbo = TraceEnum_ELBO(max_plate_nesting=1, strict_enumeration_warning=False)
    return torch.tensor([-elbo.loss(model, guide) for _ in range(n)])


def _guide_problem():
    batch = EpisodeBatch.from_lists([[0, 1, 1, 2], [1, 0], [2, 2, 1]], [[0, 1, 1], [1], [0, 0]],
                                    num_observations=3, num_actions=2)
    prior = DirichletPrior.uniform(2, 2, 3, count=1.0)
    res = vbem(batch, prior, generator=torch.Generator().manual_seed(0), iterations=200, tolerance=1e-12)
    return batch, prior, res


def test_guide_elbo_matches_analytic_bound():
    """The guide with q(s) is the mean-field family of eq. 6.38, so Pyro's Monte Carlo ELBO is an
    unbiased estimate of the analytic F: |mean - F| < 4 standard errors (failure rate about 6e-5
    under the CLT; seeds fixed)."""
    from ignota.inference.vbem import model_and_guide

    batch, prior, res = _guide_problem()
    n = 300
    model, guide = model_and_guide(res, batch, hidden_states=True)
    mf = _elbo_samples(model, guide, n, 1)
    se = mf.std().item() / math.sqrt(n)
    assert abs(mf.mean().item() - res.final_bound) < 4 * se, (mf.mean().item(), res.final_bound, se)


@pytest.mark.slow
def test_collapsed_guide_elbo():
    """Without q(s), TraceEnum_ELBO enumerates the states and estimates the collapsed bound
    E_q[ln p(o | theta)] - KL >= F; our own sampler of q(theta) with forward-backward estimates
    the same expectation independently: |difference| < 4 combined standard errors (failure rate
    about 6e-5), and the estimate is above F - 4 SE. (Slow: Pyro's enumeration costs ~0.14 s a call.)"""
    from ignota.inference.forward_backward import expected_counts
    from ignota.inference.vbem import model_and_guide

    batch, prior, res = _guide_problem()
    F = res.final_bound
    n = 200
    model, guide = model_and_guide(res, batch, hidden_states=False)
    col = _elbo_samples(model, guide, n, 2)
    g = torch.Generator().manual_seed(3)
    kl = res.posterior.kl(prior).item()
    own = torch.tensor([expected_counts(res.posterior.sample(g), batch).log_likelihood.item() - kl for _ in range(2000)])
    se2 = math.sqrt(col.var().item() / n + own.var().item() / 2000)
    assert abs(col.mean().item() - own.mean().item()) < 4 * se2
    assert own.mean().item() > F - 4 * own.std().item() / math.sqrt(2000)


def test_guide_trains_with_svi():
    """The same model and a learnable guide under SVI + TraceEnum_ELBO: the loss is finite and
    the concentrations move (the 'swap the inference method' use)."""
    import pyro
    from pyro.infer import SVI, TraceEnum_ELBO
    from pyro.optim import Adam

    from ignota.inference.vbem import VariationalPosterior
    from ignota.models.bayes_pomdp import bayes_pomdp_model

    pyro.clear_param_store()
    pyro.set_rng_seed(0)
    batch, _ = _multi_action_data(2, episodes=5, steps=6)
    prior = DirichletPrior.uniform(3, 2, 3, count=1.0)
    start = prior.map(lambda k, a: a + 1.0)
    guide = VariationalPosterior(start, prior, learnable=True)
    # the collapsed model sums the states in its likelihood: nothing is left to enumerate
    svi = SVI(lambda: bayes_pomdp_model(batch, prior), lambda: guide(batch), Adam({"lr": 0.05}),
              TraceEnum_ELBO(max_plate_nesting=1, strict_enumeration_warning=False))
    losses = [svi.step() for _ in range(8)]
    assert all(math.isfinite(x) for x in losses)
    assert not torch.allclose(pyro.param("q_transition").detach(), start.transition)
    pyro.clear_param_store()


# ------------------------------------------------------------------ VBEM on the user's Pyro model
def _tiger_batch(seed=11, episodes=20, steps=10):
    from ignota.models.worlds import tiger

    world = tiger(discount=0.75, accuracy=0.85, episodic=False)
    g = torch.Generator().manual_seed(seed)
    eps = sample_episodes(world, RandomAgent(3), episodes, g, max_steps=steps)
    return world, EpisodeBatch.from_episodes(eps, num_observations=2, num_actions=3)


@pytest.mark.parametrize("fixed_rows", [False, True])
def test_model_vbem_matches_the_table_vbem(generator, fixed_rows):
    """On the default model, VBEM read from the trace is the closed-form VBEM of vbem() (a
    second implementation), with and without fixed rows: F at every iteration and q to 1e-8."""
    from ignota.inference.vbem import DirichletGuide, vbem_model
    from ignota.models.bayes_pomdp import bayes_pomdp_model

    world, batch = _tiger_batch()
    known = POMDPParameters.from_pomdp(world)
    prior = DirichletPrior.uniform(2, 3, 2, count=1.5, tied=False)
    q0 = prior.map(lambda k, a: a + 3.0 * torch.rand(a.shape, generator=generator))
    fixed = None
    if fixed_rows:
        obs = torch.ones(3, 2, dtype=torch.bool)
        obs[0] = False
        fixed = FixedParts(transition=True, observation=obs)
    ref = vbem(batch, prior, init=q0, iterations=15, tolerance=-1.0, fixed=fixed, known=known)
    start = {}
    for k, a in q0.tables().items():
        m = fixed.mask(k, a) if fixed is not None else torch.zeros(a.shape[:-1], dtype=torch.bool)
        if not bool(m.all()):
            start[k] = a if not bool(m.any()) else a.reshape(-1, a.shape[-1])[~m.reshape(-1)]
    res = vbem_model(bayes_pomdp_model, batch, prior, known, fixed, guide=DirichletGuide(start), iterations=15,
                     tolerance=-1.0)
    np.testing.assert_allclose(res.trace, ref.trace, rtol=0, atol=1e-8)
    assert res.final_bound == pytest.approx(ref.final_bound, abs=1e-8)
    mean, want = res.posterior_mean(), ref.posterior_mean()
    for k, v in want.tables().items():
        torch.testing.assert_close(getattr(mean, k), v, atol=1e-8, rtol=0)


def _edited_model(batch, prior, known_listen_obs):
    """A notebook user's edit of the Tiger model: the transition rows of all three actions tied
    to one Dirichlet per state, the observation rows of the two open actions fixed to known
    values, the listen observation learned, a per-action observation model."""
    import pyro
    import pyro.distributions as dist

    from ignota.models.action_hmm import episode_likelihood

    I = pyro.sample("initial", dist.Dirichlet(prior["initial"]))
    T1 = pyro.sample("shared_transition", dist.Dirichlet(prior["transition"]).to_event(1))  # (S, S)
    T = T1.expand(T1.shape[:-2] + (3, 2, 2))
    Z_listen = pyro.sample("listen", dist.Dirichlet(prior["listen"]).to_event(1))  # (S, O)
    fixed = known_listen_obs.expand(Z_listen.shape[:-2] + (2, 2, 2))
    Z = torch.cat([Z_listen.unsqueeze(-3), fixed], -3)
    Z0 = pyro.sample("initial_observation", dist.Dirichlet(prior["initial_observation"]).to_event(1))
    with pyro.plate("episodes", batch.num_episodes, dim=-1):
        pyro.sample("observations", episode_likelihood(I, T, Z, batch.actions, batch.lengths, tied=False,
                                                       initial_observation=Z0), obs=batch.observations)


def _hand_vbem(batch, prior, known_open, q, iterations):
    """VBEM derived by hand for _edited_model's structure: tied transition rows pool the counts
    of all actions; the fixed rows have no q and no KL."""
    from ignota.inference.forward_backward import expected_counts
    from ignota.models.bayes_pomdp import _dirichlet_log_norm

    def elog(a):
        return (torch.digamma(a) - torch.digamma(a.sum(-1, keepdim=True))).exp()

    def kl(a, b):
        return (_dirichlet_log_norm(b) - _dirichlet_log_norm(a)
                + ((a - b) * (torch.digamma(a) - torch.digamma(a.sum(-1, keepdim=True)))).sum(-1)).sum()

    trace = []
    for _ in range(iterations):
        params = POMDPParameters(elog(q["initial"]), elog(q["shared_transition"]).expand(3, 2, 2).clone(),
                                 torch.cat([elog(q["listen"]).unsqueeze(0), known_open]),
                                 elog(q["initial_observation"]))
        c = expected_counts(params, batch)
        trace.append(float(c.log_likelihood - sum(kl(q[k], prior[k]) for k in q)))
        q = {"initial": prior["initial"] + c.initial,
             "shared_transition": prior["shared_transition"] + c.transition.sum(0),
             "listen": prior["listen"] + c.observation[0],
             "initial_observation": prior["initial_observation"] + c.initial_observation}
    return trace, q


def test_model_vbem_follows_a_structural_edit_to_1e8(generator):
    from ignota.inference.vbem import DirichletGuide, vbem_model

    world, batch = _tiger_batch()
    known_open = world.observation[1:]
    prior = {"initial": torch.tensor([1.0, 1.0]), "transition": torch.tensor([[3.0, 1.0], [1.0, 3.0]]),
             "listen": torch.tensor([[5.0, 3.0], [3.0, 5.0]]), "initial_observation": torch.ones(2, 2)}
    site_prior = {"initial": prior["initial"], "shared_transition": prior["transition"], "listen": prior["listen"],
                  "initial_observation": prior["initial_observation"]}
    q0 = {k: v + 2.0 * torch.rand(v.shape, generator=generator) for k, v in site_prior.items()}
    guide = DirichletGuide(q0)
    res = vbem_model(_edited_model, batch, prior, known_open, guide=guide, iterations=25, tolerance=-1.0)
    want_trace, want_q = _hand_vbem(batch, site_prior, known_open, q0, 25)
    np.testing.assert_allclose(res.trace, want_trace, rtol=0, atol=1e-8)
    for k, v in want_q.items():
        torch.testing.assert_close(guide.concentrations[k], v, atol=1e-8, rtol=0)
    # the structure as read: 6 transition rows from 2 site rows, 4 fixed observation rows
    t = res.structure.tables["transition"]
    assert t.row.tolist() == [0, 1] * 3 and len(set(t.site.tolist())) == 1
    assert (res.structure.tables["observation"].site < 0).sum().item() == 4
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(res.trace, res.trace[1:]))
    # the edited model's mean carries the fixed rows exactly and ties the transitions
    mean = res.posterior_mean()
    torch.testing.assert_close(mean.observation[1:], known_open, atol=0, rtol=0)
    torch.testing.assert_close(mean.transition[0], mean.transition[2], atol=0, rtol=0)


def test_model_vbem_refuses_non_conjugate_models_by_name():
    import pyro
    import pyro.distributions as dist
    from pyro.infer import SVI, Trace_ELBO
    from pyro.infer.autoguide import AutoNormal
    from pyro.optim import Adam

    from ignota.inference.conjugate import NonConjugateError
    from ignota.inference.vbem import vbem_model
    from ignota.models.action_hmm import episode_likelihood

    _, batch = _tiger_batch(episodes=4, steps=5)

    def logits_model(batch):
        I = pyro.sample("initial", dist.Dirichlet(torch.ones(2)))
        logits = pyro.sample("transition_logits", dist.Normal(torch.zeros(3, 2, 2), 1.0).to_event(3))
        Z = pyro.sample("observation", dist.Dirichlet(torch.ones(2, 2)).to_event(1))
        with pyro.plate("episodes", batch.num_episodes, dim=-1):
            pyro.sample("observations", episode_likelihood(I, logits.softmax(-1), Z, batch.actions, batch.lengths,
                                                           tied=True), obs=batch.observations)

    with pytest.raises(NonConjugateError, match="'transition_logits' is Normal, not a Dirichlet"):
        vbem_model(logits_model, batch, generator=torch.Generator().manual_seed(0))

    def mixture_model(batch):
        I = pyro.sample("initial", dist.Dirichlet(torch.ones(2)))
        T1 = pyro.sample("t1", dist.Dirichlet(torch.ones(2, 2)).to_event(1))
        T2 = pyro.sample("t2", dist.Dirichlet(torch.ones(2, 2)).to_event(1))
        T = torch.stack([T1, T2, 0.5 * (T1 + T2)], -3)
        Z = pyro.sample("observation", dist.Dirichlet(torch.ones(2, 2)).to_event(1))
        with pyro.plate("episodes", batch.num_episodes, dim=-1):
            pyro.sample("observations", episode_likelihood(I, T, Z, batch.actions, batch.lengths, tied=True),
                        obs=batch.observations)

    with pytest.raises(NonConjugateError, match=r"row transition\[2, 0\] .* sites 't1', 't2'"):
        vbem_model(mixture_model, batch, generator=torch.Generator().manual_seed(0))
    # the same models still run under SVI
    pyro.clear_param_store()
    pyro.set_rng_seed(0)
    for m in (logits_model, mixture_model):
        svi = SVI(m, AutoNormal(m), Adam({"lr": 0.05}), Trace_ELBO())
        assert math.isfinite(svi.step(batch))
    pyro.clear_param_store()


def test_model_vbem_restarts_keep_the_best(generator):
    from ignota.inference.vbem import vbem_model
    from ignota.models.bayes_pomdp import bayes_pomdp_model

    _, batch = _tiger_batch(episodes=10)
    prior = DirichletPrior.uniform(2, 3, 2, count=1.0, tied=False)
    res = vbem_model(bayes_pomdp_model, batch, prior, generator=generator, restarts=3, iterations=30)
    assert len(res.restarts) == 3 and res.final_bound == max(res.restarts)


def test_vbem_restarts_in_the_library():
    _, batch = _tiger_batch(episodes=10)
    prior = DirichletPrior.uniform(2, 3, 2, count=1.0, tied=False)
    res = vbem(batch, prior, generator=torch.Generator().manual_seed(4), restarts=3, iterations=30)
    g = torch.Generator().manual_seed(4)
    singles = [vbem(batch, prior, generator=g, iterations=30).final_bound for _ in range(3)]
    assert res.restarts == pytest.approx(singles, abs=1e-12)
    assert res.final_bound == max(singles)
    with pytest.raises(ValueError, match="restarts must be at least 1"):
        vbem(batch, prior, generator=g, restarts=0)


def test_guide_backward_sampling_draws_the_smoothed_chain(generator):
    """The guide's q(s) draws (forward filtering, backward sampling) against the exact path
    distribution of the VB chain, on asymmetric parameters (not a symmetric fixed point): every
    path's frequency within 4.5 binomial standard errors (16 paths: failure rate about 1e-4).
    Independent draws from the filtered marginals (a plausible bug) miss by far more."""
    import itertools

    import pyro
    from pyro import poutine

    from ignota.inference.vbem import VariationalPosterior, _vb_parameters

    q = DirichletPrior.uniform(2, 2, 3, count=1.0).map(lambda k, a: a + 6.0 * torch.rand(a.shape, generator=generator))
    obs, acts = [0, 2, 1, 1], [1, 0, 1]
    n = 6000
    batch = EpisodeBatch.from_lists([obs] * n, [acts] * n, num_observations=3, num_actions=2)
    guide = VariationalPosterior(q, q, hidden_states=True)
    pyro.set_rng_seed(0)
    tr = poutine.trace(guide).get_trace(batch)
    paths = torch.stack([tr.nodes[f"s_{t}"]["value"] for t in range(4)], 1)  # (n, 4)
    p = _vb_parameters(q, None, None)
    weights = {}
    for seq in itertools.product(range(2), repeat=4):
        w = p.initial[seq[0]] * p.observation[seq[0], obs[0]]
        for t in range(1, 4):
            w = w * p.transition[acts[t - 1], seq[t - 1], seq[t]] * p.observation[seq[t], obs[t]]
        weights[seq] = w.item()
    total = sum(weights.values())
    assert max(weights.values()) / total > 0.15  # a peaked, asymmetric posterior over paths
    for seq, w in weights.items():
        prob = w / total
        freq = (paths == torch.tensor(seq)).all(1).double().mean().item()
        assert abs(freq - prob) < 4.5 * math.sqrt(prob * (1 - prob) / n) + 1e-12, (seq, freq, prob)


@pytest.mark.slow
def test_nuts_on_an_edited_model_agrees_with_the_exact_posterior():
    """NUTS on a structurally edited Tiger model (O[listen, tiger-left] fixed at its true value,
    breaking the label symmetry; O[listen, tiger-right] learned under Beta(3, 5)) against the
    exact Bayes-adaptive hyperbelief: the posterior mean of P(hear-right | tiger-right) within 4
    Monte Carlo standard errors (effective sample size; failure rate about 6e-5 under the CLT,
    seeds fixed). VBEM on the same model is reported beside, with its mean-field bias."""
    import pyro
    import pyro.distributions as dist
    from pyro.infer import MCMC, NUTS
    from pyro.ops.stats import effective_sample_size

    from ignota.inference.bapomdp import BayesAdaptivePOMDP
    from ignota.inference.vbem import DirichletGuide, vbem_model
    from ignota.models.action_hmm import episode_likelihood

    world, batch = _tiger_batch(seed=3, episodes=8, steps=10)
    listen = world.action_names.index("listen")

    def edited(batch):
        right = pyro.sample("listen_right", dist.Dirichlet(torch.tensor([3.0, 5.0])))
        Z = world.observation.expand(right.shape[:-1] + world.observation.shape).clone()
        Z[..., listen, 1, :] = right
        with pyro.plate("episodes", batch.num_episodes, dim=-1):
            pyro.sample("observations", episode_likelihood(world.initial_belief, world.transition, Z, batch.actions,
                                                           batch.lengths, tied=False,
                                                           initial_observation=world.initial_observation),
                        obs=batch.observations)

    op = torch.zeros(3, 2, 2)
    op[listen, 1] = torch.tensor([3.0, 5.0])
    bap = BayesAdaptivePOMDP(world, observation_prior=op, max_hyperstates=None, condition_on_reward=False)
    hb = None
    for b in range(batch.num_episodes):
        n = int(batch.lengths[b])
        o, a = batch.observations[b, :n].tolist(), batch.actions[b, :n - 1].tolist()
        hb = bap.initial_belief(o[0]) if hb is None else bap.restart(hb, o[0])
        for act, obs in zip(a, o[1:]):
            hb = bap.update(hb, act, obs)
    phi = bap.alpha + hb.counts[0].to(bap.alpha.dtype)
    exact = ((hb.weights[0] * phi[:, 1] / phi.sum(1)).sum() / hb.weights[0].sum()).item()

    pyro.set_rng_seed(0)
    mcmc = MCMC(NUTS(edited), num_samples=800, warmup_steps=300, disable_progbar=True)
    mcmc.run(batch)
    x = mcmc.get_samples()["listen_right"][:, 1]
    ess = effective_sample_size(x.reshape(1, -1, 1), chain_dim=0, sample_dim=1).item()
    se = x.std().item() / math.sqrt(ess)
    vb = vbem_model(edited, batch, guide=DirichletGuide.from_model(edited, batch), iterations=300, tolerance=1e-10)
    a = vb.guide.concentrations["listen_right"]
    print(f"exact {exact:.4f}, NUTS {x.mean().item():.4f} +- {se:.4f} (ESS {ess:.0f}), VBEM {(a[1] / a.sum()).item():.4f}")
    assert abs(x.mean().item() - exact) < 4 * se
