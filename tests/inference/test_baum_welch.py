"""Baum-Welch against hmmlearn's CategoricalHMM on single-action data, and its own invariants."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ignota.inference.baum_welch import BoundDecreasedError, ConvergenceMonitor, baum_welch
from ignota.models import TabularPOMDP, RandomAgent, sample_episodes
from ignota.models.bayes_pomdp import EpisodeBatch, FixedParts, POMDPParameters

from .hmm_data import sample_hmm_batch, start_params, t

hmm = pytest.importorskip("hmmlearn.hmm")


@pytest.mark.parametrize("implementation", ["scaling", "log"])
def test_matches_hmmlearn_categorical(implementation):
    batch, _, X, lengths = sample_hmm_batch(0)
    S, O = 3, 4
    pi, T, Z = start_params(0, S, O)
    n_iter = 15
    ref = hmm.CategoricalHMM(n_components=S, n_features=O, init_params="", params="ste", n_iter=n_iter,
                             tol=-np.inf, implementation=implementation)
    ref.startprob_, ref.transmat_, ref.emissionprob_ = pi, T, Z
    ref.fit(X, lengths)
    ours = baum_welch(batch, S, init=POMDPParameters(t(pi), t(T)[None], t(Z)), iterations=n_iter, tolerance=-np.inf)
    np.testing.assert_allclose(ours.trace, list(ref.monitor_.history), rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours.params.initial.numpy(), ref.startprob_, atol=1e-6)
    np.testing.assert_allclose(ours.params.transition[0].numpy(), ref.transmat_, atol=1e-6)
    np.testing.assert_allclose(ours.params.observation.numpy(), ref.emissionprob_, atol=1e-6)
    assert ours.log_likelihood == pytest.approx(ref.score(X, lengths), abs=1e-6)
    # posteriors of the fitted model
    from ignota.inference.forward_backward import expected_counts
    from ignota.models.bayes_pomdp import EpisodeBatch as _EB  # noqa: F401
    post = expected_counts(ours.params, batch, keep_posterior=True).posterior
    flat = torch.cat([post[b, :n] for b, n in enumerate(batch.lengths.tolist())]).numpy()
    np.testing.assert_allclose(flat, ref.predict_proba(X, lengths), atol=1e-6)


def test_monotone_with_actions_and_restarts(generator):
    """Multi-action data: every iteration's log-likelihood at least the last (the monitor would
    raise otherwise), and the best of several seeded starts is kept; same seed, same result."""
    g = torch.Generator().manual_seed(3)
    world = TabularPOMDP.from_arrays(
        transition=POMDPParameters.random(4, 2, 3, g).transition,
        observation=POMDPParameters.random(4, 2, 3, g).observation,
        reward=torch.zeros(2, 4),
    )
    episodes = sample_episodes(world, RandomAgent(2), 20, g, max_steps=25)
    batch = EpisodeBatch.from_episodes(episodes, num_observations=3, num_actions=2)
    res = baum_welch(batch, 4, restarts=3, generator=torch.Generator().manual_seed(1), iterations=60)
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(res.trace, res.trace[1:]))
    assert len(res.restarts) == 3 and res.log_likelihood == pytest.approx(max(res.restarts))
    again = baum_welch(batch, 4, restarts=3, generator=torch.Generator().manual_seed(1), iterations=60)
    assert again.trace == res.trace
    torch.testing.assert_close(again.params.transition, res.params.transition, rtol=0, atol=0)


def test_fixed_rows_stay_known(generator):
    batch, true, _, _ = sample_hmm_batch(1)
    known = POMDPParameters(t(true["initial"]), t(true["transition"])[None], t(true["observation"]))
    res = baum_welch(batch, 3, generator=generator, iterations=20, fixed=FixedParts.learn_only("observation"), known=known)
    torch.testing.assert_close(res.params.transition, known.transition, rtol=0, atol=0)
    torch.testing.assert_close(res.params.initial, known.initial, rtol=0, atol=0)
    assert not torch.allclose(res.params.observation, known.observation)


def test_rewards_as_observation_and_by_occupancy(generator):
    """A deterministic reward per state: both treatments recover it when states are identifiable."""
    T = torch.tensor([[[0.9, 0.1], [0.1, 0.9]]])
    Z = torch.tensor([[0.95, 0.05], [0.05, 0.95]])
    world = TabularPOMDP.from_arrays(T, Z, torch.tensor([[-1.0, 5.0]]))
    episodes = sample_episodes(world, RandomAgent(1), 30, torch.Generator().manual_seed(5), max_steps=40)
    batch = EpisodeBatch.from_episodes(episodes, num_observations=2)
    init = POMDPParameters(torch.tensor([0.5, 0.5]), torch.tensor([[[0.8, 0.2], [0.2, 0.8]]]), torch.tensor([[0.7, 0.3], [0.3, 0.7]]))
    occ = baum_welch(batch, 2, init=init, rewards="occupancy", iterations=50)
    # the occupancy treatment is the gamma-weighted mean reward: recompute it from the posterior
    from ignota.inference.forward_backward import expected_counts
    post = expected_counts(occ.params, batch, keep_posterior=True).posterior[:, :-1]  # (B, T-1, S)
    r = batch.rewards.unsqueeze(-1)
    torch.testing.assert_close(occ.reward_function[0], (post * r).sum((0, 1)) / post.sum((0, 1)))
    assert occ.reward_function[0, 0] < 0 < 2 < occ.reward_function[0, 1]
    # with a noiseless sensor the states are observed and the estimate is exact
    exact = EpisodeBatch.from_episodes(sample_episodes(world.replace(observation=torch.eye(2)[None],
                                                                     initial_observation=torch.eye(2)),
                                                       RandomAgent(1), 10, torch.Generator().manual_seed(6), 20),
                                       num_observations=2)
    occ_exact = baum_welch(exact, 2, init=POMDPParameters(init.initial, init.transition, torch.eye(2)),
                           rewards="occupancy", iterations=5)
    torch.testing.assert_close(occ_exact.reward_function, torch.tensor([[-1.0, 5.0]]), atol=1e-12, rtol=0)
    init_r = POMDPParameters(init.initial, init.transition, init.observation, reward=torch.tensor([[[0.6, 0.4], [0.4, 0.6]]]))
    obs = baum_welch(batch, 2, init=init_r, rewards="observation", iterations=50)
    torch.testing.assert_close(obs.reward_values, torch.tensor([-1.0, 5.0]))
    torch.testing.assert_close(obs.reward_function, torch.tensor([[-1.0, 5.0]]), atol=1e-3, rtol=0)
    assert obs.log_likelihood < occ.log_likelihood  # the reward symbols add their own (log) probability


def test_monitor_raises_on_decrease():
    m = ConvergenceMonitor(tolerance=1e-6)
    m.report(-10.0)
    m.report(-10.0 - 1e-12)  # round-off is allowed
    with pytest.raises(BoundDecreasedError, match="decreased at iteration 3"):
        m.report(-10.1)


def test_errors(generator):
    batch, _, _, _ = sample_hmm_batch(0)
    with pytest.raises(ValueError, match="needs a generator"):
        baum_welch(batch, 3)
    with pytest.raises(ValueError, match="iterations must be"):
        baum_welch(batch, 3, generator=generator, iterations=0)
    with pytest.raises(ValueError, match="needs episodes with rewards"):
        baum_welch(batch, 3, generator=generator, rewards="occupancy")
    with pytest.raises(ValueError, match="rewards must be one of"):
        baum_welch(batch, 3, generator=generator, rewards="bogus")
