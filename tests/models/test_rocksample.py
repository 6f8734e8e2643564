"""The hand-written RockSample simulator (models/worlds/rocksample.py) against SARSOP's
RockSample_7_8.pomdpx read as a table: same next state, reward and observation law for every
action at sampled states, and its draws follow that law."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ignota.models.pomdpx import read_pomdpx
from ignota.models.worlds.rocksample import RockSample
from ignota.policies.pomcp import POMCP, GenerativeModel
from tests.conftest import POMDP_DIR, require_shared


@pytest.fixture(scope="module")
def table():
    return read_pomdpx(require_shared(POMDP_DIR / "RockSample_7_8.pomdpx"))


@pytest.mark.slow  # reading the 12,800-state file takes ~7 s
def test_simulator_equals_the_pomdpx_file_at_sampled_states(table):
    sim = RockSample()
    assert isinstance(sim, GenerativeModel)
    assert (sim.num_states, sim.num_actions, sim.num_observations) == (table.num_states, table.num_actions, 2)
    assert sim.discount == pytest.approx(table.discount)
    ptr, cols, vals = (x.numpy() for x in table.transition_rows())
    reward = table.expected_reward.numpy()  # (A, S); rewards here depend on (a, s) only
    rng = np.random.default_rng(0)
    k = len(sim.rocks)
    rock_cells = [c[0] * 7 + c[1] for c in sim.rocks]  # states on a rock, at the border, at the exit
    robots = np.concatenate([rng.integers(50, size=150), rock_cells, [0, 6, 42, 48, 49]])
    states = robots * 2**k + rng.integers(2**k, size=robots.size)
    checked = 0
    for s in states.tolist():
        for a in range(sim.num_actions):
            row = slice(ptr[a * table.num_states + s], ptr[a * table.num_states + s + 1])
            nxt, p = cols[row][vals[row] > 0], vals[row][vals[row] > 0]
            assert nxt.size == 1 and p[0] == pytest.approx(1.0), (s, a)  # deterministic moves
            s2, o, r, terminal = sim.step(s, a, rng)
            assert s2 == int(nxt[0]), (sim.decode(s), sim.action_names[a], sim.decode(int(nxt[0])))
            assert r == pytest.approx(float(reward[a, s])), (sim.decode(s), sim.action_names[a])
            assert sim.observation_probability(a, s2) == pytest.approx(float(table.observation[a, s2, 0]), abs=1e-6)
            assert terminal == (s2 // 2**k == sim.exit)
            checked += 1
    assert checked == states.size * 13
    assert float(table.initial_belief[sim.initial_state(rng)]) == pytest.approx(1 / 256)


def test_check_draws_follow_the_sensor_law():
    sim = RockSample()
    rng = np.random.default_rng(1)
    s = sim.encode((0, 3), (True,) * 8)
    p_good = sim.observation_probability(4 + 3, s)  # rock 3 at (6, 3), distance 6
    assert p_good == pytest.approx(0.5 * (1 + 2 ** (-6 / 20)))
    draws = np.array([sim.step(s, 4 + 3, rng)[1] for _ in range(20000)])
    assert abs(np.mean(draws == 0) - p_good) < 4 * np.sqrt(0.25 / 20000)
    assert sim.decode(sim.encode((2, 5), (False, True) * 4)) == ((2, 5), (False, True) * 4)
    with pytest.raises(ValueError, match="outside"):
        RockSample(rocks=((7, 0),))


def test_pomcp_plans_in_the_simulator():
    from ignota.policies.pomcp import POMCP

    agent = POMCP(RockSample(), simulations=200, max_depth=20, exploration=110.0)
    agent.reset(None, torch.Generator().manual_seed(0))
    action = agent.act()
    assert 0 <= action < 13 and agent.stats.simulations == 200


def test_greedy_rollout_policy_walks_to_good_rocks_then_exits():
    sim = RockSample()
    policy = sim.greedy_rollout_policy()
    assert policy.shape == (sim.num_states,)
    assert policy[sim.encode((0, 3), (False,) * 8)] == 1  # nothing good: east, to the exit
    assert policy[sim.encode((0, 1), (False, True) + (False,) * 6)] == 12  # on good rock 1: sample
    assert policy[sim.encode((0, 3), (False, True) + (False,) * 6)] == 2  # rock 1 at (0, 1): south
    rng = np.random.default_rng(0)
    s, total = sim.encode((0, 3), (True,) * 8), 0.0
    for _ in range(200):  # following it samples all eight good rocks and leaves by the east
        s, _, r, terminal = sim.step(s, int(policy[s]), rng)
        total += r
        if terminal:
            break
    assert terminal and total == 90.0


def test_pomcp_takes_the_greedy_rollout_policy_on_the_compiled_path():
    from ignota.models.worlds import tiger
    from ignota.policies.pomcp import POMCP

    p = tiger()
    with pytest.raises(ValueError, match="rollout policy"):
        POMCP(p, rollout=np.zeros(5, np.int64))
    with pytest.raises(ValueError, match="compiled"):
        POMCP(RockSample(), rollout=RockSample().greedy_rollout_policy())
    agent = POMCP(p, simulations=100, max_depth=5, rollout=np.zeros(2, np.int64))  # listen for ever
    agent.reset(0, torch.Generator().manual_seed(0))
    assert agent.act() == 0


def test_legal_actions_are_those_without_the_variant_penalty():
    """Legal = every action whose reward is not -100 (the variant's punishment), checked on
    every state against the simulator itself; POMCP's rollouts take the mask."""
    sim = RockSample()
    legal = sim.legal_actions()
    rng = np.random.default_rng(0)
    for s in range(0, sim.num_states, 37):
        for a in range(sim.num_actions):
            if sim.decode(s)[0] is not None:
                assert legal[s, a] == (sim.step(s, a, rng)[2] != -100.0), (sim.decode(s), a)
    from ignota.models.worlds import tiger
    from ignota.policies.pomcp import POMCP

    with pytest.raises(ValueError, match="allows no action"):
        POMCP(tiger(), rollout=np.zeros((2, 3), np.bool_))
    only_listen = np.zeros((2, 3), np.bool_)
    only_listen[:, 0] = True
    agent = POMCP(tiger(), simulations=3, max_depth=2, rollout=only_listen)
    for seed in range(10):  # each action once, then one rollout step: always listening, -1
        agent.reset(0, torch.Generator().manual_seed(seed))
        agent.search()
        assert agent.root.counts == [1, 1, 1] and agent.root.values[0] == pytest.approx(-1.95)


def test_preferred_actions_follow_the_papers_rules():
    """The history rollout of Silver and Veness: at the start it picks among the moves towards
    rocks (north, east, south: no rock lies west of x = 0) and the checks of all eight rocks;
    a check from the rock's own cell settles it, so it is not checked again; on a rock believed
    good it samples; once every rock is sampled or believed bad it moves east; the tree prior
    gives the variant's -100 actions their exact value."""
    sim = RockSample()
    pa = sim.preferred_actions(tree=True, prior_count=10, prior_value=5.0)
    k = len(sim.rocks)
    memory = pa.initial_memory.copy()
    chosen = {int(pa.choose(memory, u)) for u in np.linspace(0, 0.999, 200)}
    assert chosen == {0, 1, 2, *range(4, 4 + k)}
    counts, values = np.zeros(sim.num_actions, np.int64), np.zeros(sim.num_actions)
    pa.prior(memory, counts, values)
    assert counts[3] == 100 and values[3] == -100.0  # west at x = 0
    assert counts[4 + k] == 100 and values[4 + k] == -100.0  # sampling where no rock is
    assert counts[0] == 10 and values[0] == 5.0 and counts[4] == 10  # preferred: north, check-0
    for action in (2, 2, 2, 1, 1):  # from (0, 3) south three times, east twice: rock 0 at (2, 0)
        pa.update(memory, action, 0)
    assert tuple(memory[:2]) == (2, 0)
    assert all(int(pa.choose(memory, u)) != 4 + k for u in np.linspace(0, 0.999, 50))  # unknown: no sample
    bad = memory.copy()
    pa.update(bad, 4 + 0, 1)  # checked from its own cell: bad for certain, so never checked again
    assert all(int(pa.choose(bad, u)) not in (4, 4 + k) for u in np.linspace(0, 0.999, 50))
    pa.update(memory, 4 + 0, 0)  # checked from its own cell: good for certain
    assert int(pa.choose(memory, 0.5)) == 4 + k  # sample it
    assert all(int(pa.choose(memory, u)) != 4 for u in np.linspace(0, 0.999, 50))
    pa.update(memory, 4 + k, 0)  # sampled
    for rock in range(1, k):  # every other rock reported bad twice
        pa.update(memory, 4 + rock, 1)
        pa.update(memory, 4 + rock, 1)
    assert {int(pa.choose(memory, u)) for u in np.linspace(0, 0.999, 50)} == {1}
    with pytest.raises(TypeError):  # unknown keyword
        sim.preferred_actions(bogus=1)


def test_pomcp_plans_with_the_preferred_actions_in_the_simulator():
    """The history rollout and its tree prior on POMCP's Python path (the hand-written
    simulator of a small RockSample[3, 2]; the compiled path is held to the Python path in
    tests/policies/test_pomcp.py): the root starts west at its exact -100, the search acts,
    and the agent's memory follows the real moves."""
    sim = RockSample(size=3, rocks=((0, 0), (2, 1)), start=(0, 1))
    pa = sim.preferred_actions(tree=True)
    agent = POMCP(sim, simulations=200, max_depth=20, rollout=pa)
    agent.reset(None, torch.Generator().manual_seed(0))
    a = agent.act()
    assert 0 <= a < sim.num_actions and agent.root.counts[3] >= 100  # west is known to be -100
    agent.observe(1, 0, 0.0)
    assert tuple(agent._memory[:2]) == (1, 1)
