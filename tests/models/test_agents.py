"""The agent protocol: the belief an agent tracks against a forward filter written out with loops,
every planner acting through ``as_agent`` by its ``action(belief)``, and one agent driven both by
``sample_episode`` and through the gymnasium view."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from ignota.models import Agent, BeliefAgent, RandomAgent, TabularPOMDP, as_agent, sample_episode, sample_episodes
from ignota.models.gym_env import make_env, run_episode
from ignota.models.worlds import tiger
from ignota.policies.alpha_vectors import AlphaVectors
from ignota.policies.exact_value_iteration import exact_value_iteration
from ignota.policies.hsvi import HSVI, hsvi
from ignota.policies.lookahead import LookaheadPolicy
from ignota.policies.value_iteration import QMDPPolicy, value_iteration


def random_pomdp(seed: int, S=4, A=3, O=3) -> TabularPOMDP:
    rng = np.random.default_rng(seed)

    def stochastic(shape):
        x = rng.random(shape) + 0.05  # every observation possible, so no belief is undefined
        return x / x.sum(-1, keepdims=True)
    return TabularPOMDP.from_arrays(
        stochastic((A, S, S)), stochastic((A, S, O)), rng.normal(size=(A, S)),
        initial_belief=stochastic((S,)), discount=0.9,
        initial_observation=torch.as_tensor(stochastic((S, O))))


def filtered(pomdp: TabularPOMDP, observations, actions) -> np.ndarray:
    """P(s_t | o_1, a_1, ..., o_t) by the forward recursion, summed state by state."""
    T, Z = pomdp.transition.numpy(), pomdp.observation.numpy()
    b0, Z1 = pomdp.initial_belief.numpy(), pomdp.initial_observation.numpy()
    S = len(b0)
    alpha = [b0[s] * Z1[s, observations[0]] for s in range(S)]
    for a, o in zip(actions, observations[1:]):
        alpha = [sum(alpha[s] * T[a, s, t] for s in range(S)) * Z[a, t, o] for t in range(S)]
    alpha = np.array(alpha)
    return alpha / alpha.sum()


class Recorder:
    """A belief policy that acts at random and records the beliefs it was asked about."""

    def __init__(self, num_actions, seed):
        self.rng = np.random.default_rng(seed)
        self.num_actions = num_actions
        self.seen = []

    def action(self, belief):
        self.seen.append(belief.clone())
        return int(self.rng.integers(self.num_actions))


def test_belief_agent_tracks_the_filtered_belief():
    p = random_pomdp(0)
    policy = Recorder(p.num_actions, 1)
    ep = sample_episode(p, BeliefAgent(p, policy), torch.Generator().manual_seed(2), max_steps=12)
    assert len(policy.seen) == len(ep.actions) == 12
    for t, belief in enumerate(policy.seen):
        expected = filtered(p, ep.observations[: t + 1], ep.actions[:t])
        np.testing.assert_allclose(belief.numpy(), expected, rtol=1e-10, atol=1e-12)


def planners(p: TabularPOMDP) -> dict:
    solver = HSVI(p)
    solver.run(max_trials=3)
    vi = value_iteration(p)
    return {
        "QMDPPolicy": QMDPPolicy(p, vi),
        "ValueIterationResult": vi,
        "LookaheadPolicy": LookaheadPolicy(p, 2),
        "HSVIResult": hsvi(p, max_trials=5),
        "HSVI": solver,
        "ExactResult": exact_value_iteration(p, horizon=3),
        "AlphaVectors": exact_value_iteration(p, horizon=2).alpha,
    }


@pytest.mark.parametrize("name", ["QMDPPolicy", "ValueIterationResult", "LookaheadPolicy", "HSVIResult",
                                  "HSVI", "ExactResult", "AlphaVectors"])
def test_every_planner_acts_through_the_one_protocol(name):
    """Each planner's agent chooses ``planner.action`` at the filtered belief, at every step."""
    p = random_pomdp(3)
    planner = planners(p)[name]
    agent = as_agent(planner, p)
    assert isinstance(agent, Agent) and isinstance(agent, BeliefAgent)
    g = torch.Generator().manual_seed(4)
    for _ in range(3):
        ep = sample_episode(p, agent, g, max_steps=8)
        for t, action in enumerate(ep.actions):
            belief = torch.as_tensor(filtered(p, ep.observations[: t + 1], ep.actions[:t]))
            assert action == planner.action(belief)
    if hasattr(planner, "pomdp"):  # the planner knows its model: as_agent needs no second argument
        assert as_agent(planner).pomdp is p


def test_an_agent_is_returned_as_it_is_and_bad_input_is_named():
    agent = RandomAgent(3)
    assert as_agent(agent) is agent
    with pytest.raises(ValueError, match="pass as_agent"):
        as_agent(AlphaVectors(torch.zeros(1, 2), torch.zeros(1)))
    with pytest.raises(TypeError, match="action"):
        BeliefAgent(tiger(), 3)


def test_alpha_vectors_act_by_action_not_by_their_values():
    """``AlphaVectors(b)`` is ``V(b)``: the agent must use ``action``."""
    alpha = AlphaVectors(torch.tensor([[5.0, 0.0], [0.0, 7.0]]), torch.tensor([1, 0]))
    agent = BeliefAgent(tiger(), alpha)
    agent.belief = torch.tensor([0.9, 0.1])
    assert agent.act(torch.Generator()) == 1


def test_the_same_agent_in_the_gymnasium_view_earns_what_sample_episode_gives():
    """QMDP on Tiger: discounted returns through ``run_episode`` and through ``sample_episode``
    come from one distribution (Welch, failure rate 1e-3), and both beat acting at random."""
    p = tiger()
    agent = as_agent(QMDPPolicy(p))
    n = 300
    direct = [e.discounted_return(p.discount) for e in sample_episodes(p, agent, n, torch.Generator().manual_seed(5), 30)]
    env = make_env("tiger", max_steps=30)
    g = torch.Generator().manual_seed(6)
    viewed = [run_episode(env, agent, g, seed=1000 + i).discounted_return(p.discount) for i in range(n)]
    assert stats.ttest_ind(direct, viewed, equal_var=False).pvalue > 1e-3
    rand = [e.discounted_return(p.discount) for e in
            sample_episodes(p, RandomAgent(3), n, torch.Generator().manual_seed(7), 30)]
    assert np.mean(viewed) > np.mean(rand) + 10


def test_run_episode_records_the_environment_and_stops_where_it_says():
    env = make_env("tiger", max_steps=4)
    ep = run_episode(env, RandomAgent(3), torch.Generator().manual_seed(0), seed=3)
    assert len(ep.observations) == len(ep.actions) + 1 == len(ep.states)
    assert ep.terminated or ep.truncated
    ep = run_episode(make_env("tiger"), RandomAgent(3), torch.Generator().manual_seed(0), seed=3, max_steps=2)
    assert len(ep.actions) <= 2


def test_the_fsc_agent_is_an_agent_of_the_same_protocol():
    """A controller with its own memory implements the protocol itself: ``as_agent`` keeps it, and
    both drivers run it (a one-node controller that always listens earns -1 a step on Tiger)."""
    from ignota.policies.fsc import FSC, FSCAgent

    fsc = FSC(torch.tensor([[50.0, 0.0, 0.0]]), torch.ones(1, 2, 1))  # listen, with probability ~1
    agent = FSCAgent(fsc)
    assert isinstance(agent, Agent) and as_agent(agent) is agent
    ep = sample_episode(tiger(), agent, torch.Generator().manual_seed(0), max_steps=5)
    assert ep.actions == [0] * 5 and ep.rewards == [-1.0] * 5
    ep = run_episode(make_env("tiger", max_steps=5), agent, torch.Generator().manual_seed(0), seed=0)
    assert ep.actions == [0] * 5 and ep.truncated
