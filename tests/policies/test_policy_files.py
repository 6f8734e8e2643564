"""Policy files (FSC JSON, .pg, .alpha) and the agents :func:`load_policy` builds."""

import json

import numpy as np
import pytest
import torch

from ignota.models import BeliefAgent, RandomAgent, sample_episode
from ignota.models.worlds import tiger
from ignota.policies.alpha_vectors import AlphaVectors
from ignota.policies.fsc import FSC, FSCAgent
from ignota.policies.fsc_evaluation import fsc_value
from ignota.policies.policy_files import load_policy, read_fsc, read_pg, write_fsc

from .test_fsc_evaluation import outcome_world
from .test_rollout import memory_fsc


def test_fsc_file_round_trip_is_exact(tmp_path, generator):
    fsc = FSC.random(3, 2, 2, generator, tau=0.7)
    fsc.initial_state = 2
    path = write_fsc(fsc, tmp_path / "c.json", metadata={"seed": 4})
    doc = json.loads(path.read_text())
    assert doc["format"] == "ignota-fsc" and doc["metadata"] == {"seed": 4}
    back = read_fsc(path)
    assert torch.equal(back.action_weights, fsc.action_weights) and torch.equal(back.transition_weights, fsc.transition_weights)
    assert (back.tau, back.initial_state) == (0.7, 2)


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.update(format="other"), "not an ignota FSC file"),
    (lambda d: d.update(action_weights=[[1.0]]), "action_weights has shape"),
    (lambda d: d.update(tau=0), "tau must be"),
    (lambda d: d.update(initial_state=7), "initial_state"),
])
def test_bad_fsc_files_are_named(tmp_path, generator, edit, match):
    path = write_fsc(FSC.random(2, 2, 2, generator), tmp_path / "c.json")
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match) as info:
        read_fsc(path)
    assert str(path) in str(info.value)
    path.write_text("{oops")
    with pytest.raises(ValueError, match="c.json:1: not valid JSON"):
        read_fsc(path)


def test_policy_graph_round_trip(tmp_path):
    aw = torch.tensor([[5.0, -5.0], [-40.0, 40.0]])
    tw = torch.tensor([[[-40.0, 40.0], [40.0, -40.0]], [[40.0, -40.0], [-40.0, 40.0]]])
    fsc = FSC(aw, tw, initial_state=1)
    with pytest.raises(ValueError, match="not deterministic"):
        fsc.to_pg(tmp_path / "x.pg")
    aw[0] = torch.tensor([40.0, -40.0])
    fsc = FSC(aw, tw, initial_state=1)
    pg = fsc.to_pg(tmp_path / "c.pg")
    back = read_pg(pg, 2, 2)
    # renumbered with m_0 first: back's node 0 is fsc's node 1
    order = [1, 0]
    mu_a, mu_c = fsc()
    ba, bc = back()
    torch.testing.assert_close(ba, mu_a[order].round())
    torch.testing.assert_close(bc, mu_c[order][:, :, order].round())
    assert bool(((ba == 0) | (ba == 1)).all() and ((bc == 0) | (bc == 1)).all())  # exactly, in float64
    (tmp_path / "bad.pg").write_text("0 1 0 0\n1 3 0 0\n")
    with pytest.raises(ValueError, match=r"bad.pg:2: action 3 outside"):
        read_pg(tmp_path / "bad.pg", 2, 2)


def test_fsc_agent_in_sample_episode_has_the_exact_value(generator):
    # 4000 episodes of a stochastic controller: the mean return within 4.5 standard errors of
    # the exact 30-step value (failure rate about 7e-6 were the seed free).
    pomdp = outcome_world()
    fsc = memory_fsc()  # its value depends on the memory moves
    agent = FSCAgent(fsc)
    g = [sample_episode(pomdp, agent, generator, max_steps=30).discounted_return(pomdp.discount) for _ in range(4000)]
    exact = float(fsc_value(pomdp, fsc, horizon=30).detach())
    assert abs(np.mean(g) - exact) < 4.5 * np.std(g) / np.sqrt(len(g)), (np.mean(g), exact)


def test_fsc_agent_in_a_gymnasium_loop(generator):
    from ignota.models.gym_env import make_env

    pomdp = outcome_world()
    env = make_env(pomdp, max_steps=30)
    fsc = memory_fsc()  # its value depends on the memory moves
    agent = FSCAgent(fsc, generator)
    returns = []
    for episode in range(3000):
        obs, _ = env.reset(seed=episode)
        agent.reset(obs)
        g, disc = 0.0, 1.0
        while True:
            a = agent.act()
            obs, r, terminated, truncated, _ = env.step(a)
            g += disc * r
            disc *= pomdp.discount
            if terminated or truncated:
                break
            agent.observe(a, obs, r)
        returns.append(g)
    exact = float(fsc_value(pomdp, fsc, horizon=30).detach())
    assert abs(np.mean(returns) - exact) < 4.5 * np.std(returns) / np.sqrt(len(returns))
    with pytest.raises(ValueError, match="needs a torch.Generator"):
        FSCAgent(fsc).act()


def test_load_policy_forms(tmp_path, generator):
    pomdp = tiger()
    assert isinstance(load_policy("random", pomdp), RandomAgent)
    fsc = FSC.random(2, pomdp.num_actions, pomdp.num_observations, generator)
    assert isinstance(load_policy(str(write_fsc(fsc, tmp_path / "c.json")), pomdp), FSCAgent)
    alpha = AlphaVectors(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([1, 2]))
    alpha.write(tmp_path / "v.alpha")
    agent = load_policy(str(tmp_path / "v.alpha"), pomdp)
    assert isinstance(agent, BeliefAgent)
    agent.reset(0, generator)
    assert agent.act(generator) == alpha.action(agent.belief)
    with pytest.raises(ValueError, match="no such file"):
        load_policy(str(tmp_path / "missing.json"), pomdp)
    with pytest.raises(ValueError, match=r"\(A, O\)"):
        load_policy(str(write_fsc(FSC.random(2, 2, 2, generator), tmp_path / "d.json")), pomdp)
