"""POMCP: the tabular generative model samples the model's distributions, a user's own
simulator plugs in, the agent runs in sample_episode and gymnasium loops with seeded draws, and
on Tiger its mean discounted return reaches the exact optimum (slow tier)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ignota.models import TabularPOMDP, sample_episode
from ignota.models.gym_env import make_env, run_episode
from ignota.models.worlds import tiger
from ignota.policies.pomcp import POMCP, GenerativeModel, TabularGenerative

TIGER_95 = 19.371368  # pomdp-solve (../shared/reference/values.md)


def random_pomdp(seed, s=3, a=2, o=3):
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(a, s, s, generator=g) ** 2
    z = torch.rand(a, s, o, generator=g) ** 2
    r = torch.randn(a, s, s, o, generator=g)
    return TabularPOMDP.from_arrays(t / t.sum(-1, keepdim=True), z / z.sum(-1, keepdim=True), r, discount=0.9)


def test_tabular_generative_model_samples_t_o_and_the_full_reward():
    p = random_pomdp(0)
    model = TabularGenerative(p)
    assert isinstance(model, GenerativeModel)
    rng = np.random.default_rng(0)
    n = 8000
    counts = np.zeros((3, 3))
    reward = 0.0
    for _ in range(n):
        s2, o, r, terminal = model.step(1, 0, rng)
        counts[s2, o] += 1
        reward += r
        assert not terminal
    joint = (p.transition[0, 1][:, None] * p.observation[0]).numpy()  # P(s', o | s=1, a=0)
    assert np.abs(counts / n - joint).max() < 4 * math.sqrt(0.25 / n)
    assert reward / n == pytest.approx(float(p.expected_reward[0, 1]), abs=0.08)
    b0 = np.bincount([model.initial_state(rng) for _ in range(4000)], minlength=3) / 4000
    assert np.abs(b0 - p.initial_belief.numpy()).max() < 0.04


class HandTiger:
    """Tiger written as a plain simulator (states are strings): a user's own generative model."""

    discount = 0.95
    num_actions = 3  # listen, open-left, open-right

    def initial_state(self, rng, observation=None):
        return "left" if rng.random() < 0.5 else "right"

    def step(self, state, action, rng):
        if action == 0:
            correct = rng.random() < 0.85
            heard = state if correct else ("right" if state == "left" else "left")
            return state, 0 if heard == "left" else 1, -1.0, False
        opened = "left" if action == 1 else "right"
        return self.initial_state(rng), int(rng.random() < 0.5), -100.0 if opened == state else 10.0, False


def test_a_users_simulator_plugs_in_and_listens_first():
    agent = POMCP(HandTiger(), simulations=2000, max_depth=10, exploration=110.0)
    agent.reset(None, torch.Generator().manual_seed(0))
    assert agent.act() == 0  # at the uniform belief only listening is sensible
    agent.observe(0, 0, -1.0)
    assert len(agent.root.particles) >= agent.min_particles
    assert all(s in ("left", "right") for s in agent.root.particles)
    # after hearing the tiger on the left twice more, the right door is opened or it listens on
    assert agent.stats.simulations == 2000


def test_same_seed_same_episode_in_sample_episode_and_gymnasium():
    p = tiger()
    runs = []
    for _ in range(2):
        agent = POMCP(p, simulations=200, max_depth=8)
        runs.append(sample_episode(p, agent, torch.Generator().manual_seed(3), max_steps=15).actions)
    assert runs[0] == runs[1]
    env = make_env("tiger", max_steps=10)
    episode = run_episode(env, POMCP(p, simulations=100, max_depth=6), torch.Generator().manual_seed(1), seed=5)
    assert len(episode.actions) == 10 and episode.truncated
    assert all(0 <= a < 3 for a in episode.actions)


def test_reinvigoration_by_rejection_when_the_child_was_never_simulated():
    p = tiger()
    agent = POMCP(p, simulations=1, max_depth=2, min_particles=50)
    agent.reset(0, torch.Generator().manual_seed(0))
    agent.search()
    agent.observe(0, 1, -1.0)  # at most one child exists after one simulation
    assert len(agent.root.particles) >= 50 and agent.stats.reinvigorated >= 49


def test_errors():
    with pytest.raises(TypeError, match="generative model"):
        POMCP(object())
    with pytest.raises(ValueError, match="simulations"):
        POMCP(tiger(), simulations=0)


def test_compiled_path_matches_the_python_path_on_tiger():
    """The numba kernel and the general Python search are the same algorithm: at the uniform
    belief (depth 3, 20,000 simulations each) their root Q-values agree within Monte-Carlo
    error and both choose to listen; after two 'hear-left' the compiled belief is on the left."""
    p = tiger()
    values = {}
    for compiled in (True, False):
        agent = POMCP(p, simulations=20000, max_depth=3, compiled=compiled)
        agent.reset(0, torch.Generator().manual_seed(0))
        agent.search()
        assert agent.best_action() == 0
        values[compiled] = agent.root.values
    assert values[True][0] == pytest.approx(values[False][0], abs=1.5)
    agent = POMCP(p, simulations=2000, max_depth=3)
    agent.reset(0, torch.Generator().manual_seed(0))
    agent.observe(0, 0, -1.0)
    agent.observe(0, 0, -1.0)
    assert float(np.mean(agent._particles == 0)) > 0.9  # exact: 0.85^2 / (0.85^2 + 0.15^2) = 0.97


def expected_discounted_return(p: TabularPOMDP, episode, discount: float) -> float:
    """``sum_t discount^t E[r_t | h_t, a_t]``, the exact belief ``b_t`` of the history weighting
    ``R[a_t, s]``: the same expectation as the episode's discounted return (the agent's choice
    depends on the history only), without the noise of which door hid the tiger."""
    b = p.initial_belief.numpy().copy()
    t_, o_, r_ = p.transition.numpy(), p.observation.numpy(), p.expected_reward.numpy()
    total = 0.0
    for t, (a, o) in enumerate(zip(episode.actions, episode.observations[1:])):
        total += discount**t * float(b @ r_[a])
        b = (b @ t_[a]) * o_[a, :, o]
        b /= b.sum()
    return total


@pytest.mark.slow  # ~10-20 s
def test_tiger_discounted_return_reaches_the_exact_optimum():
    """Mean over 60 episodes of 100 steps (seed 11) within three standard errors of
    V*(b0) = 19.371 less the tail beyond step 100 (gamma^100 V* = 0.11), with 3 SE below the gap
    to the next best policy (open after a margin of three, 16.259), so that policy would fail.
    Settings: depth 1, 2000 simulations, 10,000 particles: the greedy one-step choice (listen
    until the belief puts 97% on one side, then open the other door) is the optimal policy of
    Tiger, so this holds the particle belief (re-initialised by rejection after each door, and
    enough particles that resampling drift does not open a door at 85%) and the agent loop;
    deeper searches are measured in docs/deviations.md ("POMCP"). Statistical failure rate if
    POMCP plays the optimal policy: P(|z| > 3) = 0.3%; with the fixed seed the run is
    deterministic."""
    p = tiger(discount=0.95)
    agent = POMCP(p, simulations=2000, max_depth=1, num_particles=10_000)
    g = torch.Generator().manual_seed(11)
    episodes = [sample_episode(p, agent, g, max_steps=100) for _ in range(60)]
    values = np.array([expected_discounted_return(p, e, 0.95) for e in episodes])
    mean, se = values.mean(), values.std(ddof=1) / math.sqrt(values.size)
    target = TIGER_95 - 0.95**100 * TIGER_95
    assert abs(mean - target) < 3 * se, (mean, se)
    assert 3 * se < target - 16.259, se
    plain = np.array([e.discounted_return(0.95) for e in episodes])  # same mean, noisier
    assert abs(plain.mean() - target) < 3 * plain.std(ddof=1) / math.sqrt(plain.size)


def test_cli_simulate_with_pomcp(capsys):
    import json

    from tests.cli._run import assert_user_error, in_process

    result = in_process(capsys, "simulate", "tiger", "--policy", "pomcp", "--simulations", "100",
                        "--episodes", "2", "--max-steps", "5", "--out", "-")
    assert result.returncode == 0, result.stderr
    episodes = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(episodes) == 2 and all(len(e["actions"]) == 5 for e in episodes)
    assert_user_error(in_process(capsys, "simulate", "tiger", "--simulations", "5", "--episodes", "1", "--out", "-"),
                      "--simulations applies to --policy pomcp")
    assert_user_error(in_process(capsys, "simulate", "tiger", "--policy", "pomcp", "--simulations", "0",
                                 "--episodes", "1", "--out", "-"), "--simulations must be at least 1")


@pytest.mark.parametrize("compiled", [True, False])
def test_sparse_model_searches_exactly_as_the_dense_one(compiled):
    """The samplers read T and O row by row (CSR), so a sparse TabularPOMDP gives the very same
    draws, hence the same root statistics, as its dense form under one seed."""
    p = random_pomdp(4, s=5, a=3, o=2)
    stats = []
    for model in (p, p.to_sparse()):
        agent = POMCP(model, simulations=300, max_depth=6, compiled=compiled)
        agent.reset(0, torch.Generator().manual_seed(2))
        agent.search()
        stats.append((agent.root.counts, agent.root.values))
    assert stats[0][0] == stats[1][0]
    assert stats[0][1] == pytest.approx(stats[1][1], abs=1e-12)


@pytest.mark.slow  # reading the 12,800-state file takes ~7 s
def test_cli_simulate_with_pomcp_on_rocksample():
    """``ignota simulate RockSample_7_8.pomdpx --policy pomcp``: the sparse model from the
    POMDPX reader, the compiled search, a subprocess (tests/cli/_run.py)."""
    import json

    from tests.cli._run import ignota
    from tests.conftest import POMDP_DIR, require_shared

    source = require_shared(POMDP_DIR / "RockSample_7_8.pomdpx")
    result = ignota("simulate", str(source), "--policy", "pomcp", "--simulations", "200", "--episodes", "1",
                     "--max-steps", "8", "--out", "-")
    assert result.returncode == 0, result.stderr
    episode = json.loads(result.stdout.splitlines()[0])
    assert len(episode["actions"]) == 8 and all(0 <= a < 13 for a in episode["actions"])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_root_values_reach_the_exact_lookahead_where_the_search_goes(seed):
    """Depth-3 POMCP at b0 of a random 3-state POMDP (full rewards R(a, s, s', o), discount 0.9),
    100,000 simulations: its most-visited root action is the exact 3-step lookahead's argmax
    (:func:`ignota.policies.lookahead.lookahead`), and that action's running mean is within 0.05
    of ``Q_3(b0, a)`` (the measured error is 0.01-0.03; the other action, visited 1-2% of the
    time, keeps its exploration cost and stays below its Q_3). Holds the discount in the
    backups and rollouts, the depth cut-off and the reward draws to the exact values."""
    from ignota.policies.belief_mdp import BeliefMDP
    from ignota.policies.lookahead import lookahead

    p = random_pomdp(seed, s=3, a=2, o=2)
    exact = lookahead(BeliefMDP.from_pomdp(p), p.initial_belief, 3).numpy()
    agent = POMCP(p, simulations=100_000, max_depth=3, num_particles=10_000)
    agent.reset(None, torch.Generator().manual_seed(seed))
    agent.search()
    best = int(np.argmax(agent.root.counts))
    assert best == int(np.argmax(exact))
    assert agent.root.values[best] == pytest.approx(exact[best], abs=0.05)


class ListenTwice:
    """A history rollout for Tiger written by a user: listen until two more 'hear-left' than
    'hear-right' (or the reverse), then open the other door; memory = [count]."""

    initial_memory = np.zeros(1)
    prior = None

    @staticmethod
    def update(memory, action, observation):
        if action == 0:
            memory[0] += 1.0 if observation == 0 else -1.0
        else:
            memory[0] = 0.0

    @staticmethod
    def choose(memory, u):
        return 2 if memory[0] >= 2 else (1 if memory[0] <= -2 else 0)


def test_history_rollout_on_both_paths():
    """A :class:`HistoryRollout` (ListenTwice, plain Python on the Python path, the same
    functions jitted on the compiled path) replaces random rollouts: with three simulations
    per fresh tree (each root action once), the root's listen value is -1 plus one discounted
    rollout of that policy, 8 steps in all; over 400 trees both paths agree, far above what
    random rollouts give (which open a door two steps in three); the agent folds the real
    steps into its memory."""
    from numba import njit

    from ignota.policies.pomcp import HistoryRollout

    jitted = type("Jitted", (), {"initial_memory": np.zeros(1), "prior": None,
                                 "update": staticmethod(njit(ListenTwice.update)),
                                 "choose": staticmethod(njit(ListenTwice.choose))})
    assert isinstance(ListenTwice(), HistoryRollout)
    p = tiger()
    means = {}
    for compiled, rollout in ((False, ListenTwice()), (True, jitted())):
        agent = POMCP(HandTiger() if not compiled else p, simulations=3, max_depth=8, rollout=rollout,
                      compiled=compiled, reuse_tree=False)
        agent.reset(0, torch.Generator().manual_seed(1))
        values = []
        for _ in range(400):
            agent.search()
            values.append(agent.root.values[0])  # listen first, then the rollout
            agent.reset(0)
        means[compiled] = np.mean(values)
        agent.observe(0, 0, -1.0)
        agent.observe(0, 0, -1.0)
        assert agent._memory[0] == 2.0
    assert min(means.values()) > 0  # random rollouts: about -150
    assert means[True] == pytest.approx(means[False], abs=1.5)
    with pytest.raises(TypeError, match="numba.njit"):
        POMCP(p, rollout=ListenTwice())


@pytest.mark.slow  # ~2 minutes
def test_episodic_tiger_at_depth_ten_reaches_the_exact_optimum():
    """Depth 10 (> 1): on the thesis' episodic Tiger (6.4.1: opening a door ends the episode)
    the search converges to the exact optimum at enough simulations.

    - At the one close belief (two net 'hear-left': listen 7.205, open 6.678 by the exact
      10-step lookahead) 10^6 simulations from a fresh tree listen, and the running mean of
      listening is within 0.5 below its exact value (it carries its subtree's exploration:
      5.6 at 10^5 simulations, when the search still opens).
    - The mean expected discounted return of 60 episodes at 300,000 simulations per step
      (tree reuse) is within three standard errors of V*(b0) = 3.7702 (exact lookahead to depth
      60). Measured: 3.769 +- 0.199 over 100 episodes. At this count 3 SE (about 0.75) does
      not exclude the next best policy (open after a margin of two, 3.299); the decision check
      above does. The continuing Tiger (tiger.95) at depth > 1 does not get there: see
      docs/deviations.md ("POMCP")."""
    from ignota.policies.belief_mdp import BeliefMDP
    from ignota.policies.lookahead import lookahead

    p = tiger(episodic=True)
    model = BeliefMDP.from_pomdp(p)
    v_star = float(lookahead(model, p.initial_belief, 60)[0])
    assert v_star == pytest.approx(3.7702, abs=1e-4)
    left = 0.85**2 / (0.85**2 + 0.15**2)
    exact = lookahead(model, torch.tensor([left, 1 - left, 0.0], dtype=torch.float64), 10).numpy()
    for seed in range(2):
        agent = POMCP(p, simulations=1_000_000, max_depth=10, num_particles=10_000)
        agent.reset(0, torch.Generator().manual_seed(seed))
        k = round(left * 10_000)
        agent._particles = np.array([0] * k + [1] * (10_000 - k), np.int64)
        agent.search()
        assert agent.best_action() == 0
        assert exact[0] - 0.5 < agent.root.values[0] <= exact[0] + 0.05
    agent = POMCP(p, simulations=300_000, max_depth=10, num_particles=10_000)
    g = torch.Generator().manual_seed(11)
    episodes = [sample_episode(p, agent, g, max_steps=100) for _ in range(60)]
    values = np.array([expected_discounted_return(p, e, 0.95) for e in episodes])
    mean, se = values.mean(), values.std(ddof=1) / math.sqrt(values.size)
    assert abs(mean - v_star) < 3 * se, (mean, se)
