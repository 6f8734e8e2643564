"""The batched rollout engine against exact values and two independent implementations.

Statistical checks use fixed seeds and a 4.5 standard-error band (failure rate about 7e-6 each
were the seed free)."""

import numpy as np
import pytest
import torch

from ignota.models import TabularPOMDP
from ignota.models.worlds import tiger
from ignota.policies.fsc import FSC, FSCPopulation
from ignota.policies.fsc_evaluation import fsc_value
from ignota.policies.rollout import rollout, rollout_python, rollout_torch, set_threads, world_tables

from .test_fsc_evaluation import outcome_world

Z = 4.5


def _check(mean, sd, n, exact):
    se = sd / np.sqrt(n)
    assert abs(mean - exact) < Z * se, f"MC {mean:.4f} +- {se:.4f}, exact {exact:.4f}"


def step_count_world(pomdp: TabularPOMDP) -> TabularPOMDP:
    """The same world with reward 1 per step: its value is the expected episode length."""
    return pomdp.replace(reward=torch.ones(1, 1, 1, 1), discount=1.0)


@pytest.mark.parametrize("world", ["outcome", "tiger"])
def test_engine_matches_exact_value_and_length(world, generator):
    pomdp = outcome_world() if world == "outcome" else tiger(episodic=True, discount=0.95)
    fsc = FSC.random(3, pomdp.num_actions, pomdp.num_observations, generator)
    horizon = 30
    n = 40000
    res = rollout(pomdp, fsc, n, generator, max_steps=horizon)
    exact = fsc_value(pomdp, fsc, horizon=horizon).item()
    _check(res.returns.mean().item(), res.returns.std().item(), n, exact)
    length = fsc_value(step_count_world(pomdp), fsc, horizon=horizon).item()
    lengths = res.lengths.double()
    _check(lengths.mean().item(), lengths.std().item(), n, length)
    assert res.env_steps == int(res.lengths.sum())
    assert bool(res.terminated[res.lengths < horizon].all())


def test_reference_implementations_agree_with_exact_value(generator):
    pomdp = outcome_world()
    fsc = FSC.random(2, 2, 2, generator)
    exact = fsc_value(pomdp, fsc, horizon=25).item()
    r, lengths = rollout_python(pomdp, fsc, 20000, np.random.default_rng(5), max_steps=25)
    _check(r.mean(), r.std(), len(r), exact)
    r, lengths = rollout_torch(pomdp, fsc, 20000, generator, max_steps=25)
    _check(r.mean().item(), r.std().item(), len(r), exact)


def test_population_members_are_simulated_with_their_own_size(generator):
    pomdp = outcome_world()
    fscs = [FSC.random(k, 2, 2, generator) for k in (1, 2, 4)]
    pop = FSCPopulation.from_fscs(fscs, max_states=5)
    pop.transition_weights[0, :, :, 1:] = 30.0  # padding of member 0: must be ignored
    res = rollout(pomdp, pop, 30000, generator, max_steps=40)
    means = res.mean_returns(3)
    for i, f in enumerate(fscs):
        sel = res.policy == i
        _check(means[i].item(), res.returns[sel].std().item(), int(sel.sum()), fsc_value(pomdp, f, horizon=40).item())


def test_same_seed_same_numbers_whatever_the_threads(generator):
    pomdp = tiger(episodic=True)
    fsc = FSC.random(2, 3, 2, generator)
    tables = world_tables(pomdp)
    set_threads(1)
    a = rollout(tables, fsc, 5000, torch.Generator().manual_seed(11))
    set_threads(2)
    b = rollout(tables, fsc, 5000, torch.Generator().manual_seed(11))
    c = rollout(tables, fsc, 5000, torch.Generator().manual_seed(12))
    assert torch.equal(a.returns, b.returns) and torch.equal(a.lengths, b.lengths)
    assert not torch.equal(a.returns, c.returns)
    ga = rollout(tables, fsc, 500, torch.Generator().manual_seed(3), gradient=True)
    gb = rollout(tables, fsc, 500, torch.Generator().manual_seed(3), gradient=True)
    assert torch.equal(ga.action_gradient, gb.action_gradient)


def test_step_limit_and_bad_input(generator):
    pomdp = tiger(episodic=True)
    listen = FSC(torch.tensor([[0.0, -1e3, -1e3]]), torch.zeros(1, 2, 1))
    res = rollout(pomdp, listen, 10, generator, max_steps=7)
    assert res.lengths.tolist() == [7] * 10 and not bool(res.terminated.any())
    assert res.returns.tolist() == [-7.0 * 0.95 ** 0 * 0 + sum(-1.0 * 0.95**t for t in range(7))] * 10
    with pytest.raises(ValueError, match="episodes"):
        rollout(pomdp, listen, 0, generator)
    with pytest.raises(ValueError, match=r"\(A, O\)"):
        rollout(pomdp, FSC.uniform(1, 2, 2), 5, generator)
    with pytest.raises(TypeError, match="FSC"):
        rollout(pomdp, "policy", 5, generator)


def test_dense_rows_use_alias_tables_exactly(generator):
    # 18 outcomes (s', o) per row: the alias path of the kernel; rewards depend on (a, s, s', o)
    T = torch.rand(2, 6, 6, generator=generator) + 0.05
    T[:, :, 5] *= 0.3  # state 5 is terminal
    O = torch.rand(2, 6, 3, generator=generator) + 0.05
    R = torch.randn(2, 6, 6, 3, generator=generator)
    terminal = torch.tensor([False] * 5 + [True])
    b0 = torch.tensor([0.2] * 5 + [0.0])
    pomdp = TabularPOMDP(T / T.sum(-1, keepdim=True), O / O.sum(-1, keepdim=True), R, b0, 0.97, terminal=terminal)
    tables = world_tables(pomdp)
    assert (np.diff(tables.start) > 8).all() and (tables.alias_prob < 1).any()
    # the alias tables reproduce each row's distribution exactly
    for row in range(len(tables.start) - 1):
        lo, hi = tables.start[row], tables.start[row + 1]
        n = hi - lo
        implied = np.zeros(n)
        implied += tables.alias_prob[lo:hi] / n
        np.add.at(implied, tables.alias_index[lo:hi], (1 - tables.alias_prob[lo:hi]) / n)
        np.testing.assert_allclose(implied, np.diff(np.concatenate([[0.0], tables.cum[lo:hi]])), atol=1e-12)
    fsc = FSC.random(3, 2, 3, generator)
    n = 40000
    res = rollout(tables, fsc, n, generator, max_steps=60)
    _check(res.returns.mean().item(), res.returns.std().item(), n, fsc_value(pomdp, fsc, horizon=60).item())
