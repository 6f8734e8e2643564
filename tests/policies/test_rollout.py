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
    with torch.no_grad():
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


# --------------------------------------------------------------------------- the general path
def memory_fsc() -> FSC:
    """Two states that remember the last observation (probability 1 - 2.5e-3) and act on it:
    in outcome_world its 12-step value is -1.17, and -0.43 if the memory ignored observations."""
    tw = torch.full((2, 2, 2), -3.0)
    tw[:, 0, 0] = tw[:, 1, 1] = 3.0
    return FSC(torch.tensor([[3.0, -3.0], [-3.0, 3.0]]), tw)


def _vector(pomdp, mode, n=4, max_steps=30):
    import gymnasium

    from ignota.models.gym_env import make_env

    return gymnasium.vector.SyncVectorEnv([lambda: make_env(pomdp, max_steps=max_steps)] * n,
                                          autoreset_mode=gymnasium.vector.AutoresetMode(mode))


@pytest.mark.parametrize("mode", ["single", "NextStep", "SameStep", "Disabled"])
def test_general_path_has_the_fast_paths_distribution(mode, generator):
    # Same world, same controller: the general path (gymnasium env stepped from Python) and the
    # compiled engine give the same distribution of returns. Two-sample Kolmogorov-Smirnov at
    # level 1e-4 (a false failure has probability below 1e-4 per case were the seed free; at 1e-3
    # the default seed gave p = 7e-4 in one case, while 6 x 20000 episodes per mode gave p-values
    # 0.07..0.97), and a step limit shorter than the env's is honoured.
    from scipy.stats import ks_2samp

    from ignota.models.gym_env import make_env

    pomdp = outcome_world()
    fsc = memory_fsc()
    env = make_env(pomdp, max_steps=30) if mode == "single" else _vector(pomdp, mode)
    fast = rollout(env, fsc, 3000, generator, max_steps=12)  # auto: the env exposes its model
    general = rollout(env, fsc, 3000, generator, max_steps=12, engine="general")
    assert int(fast.lengths.max()) == int(general.lengths.max()) == 12
    assert ks_2samp(fast.returns.numpy(), general.returns.numpy()).pvalue > 1e-4
    exact = fsc_value(pomdp, fsc, horizon=12).item()
    _check(general.returns.mean().item(), general.returns.std().item(), 3000, exact)
    assert general.policy.tolist() == fast.policy.tolist()
    same = rollout(env, fsc, 300, torch.Generator().manual_seed(1), max_steps=12, engine="general")
    again = rollout(env, fsc, 300, torch.Generator().manual_seed(1), max_steps=12, engine="general")
    assert torch.equal(same.returns, again.returns)  # same seed, same episodes


def test_general_path_gaps_gradient_matches_the_exact_gradient(generator):
    from ignota.models.gym_env import make_env

    pomdp = outcome_world()
    fsc = FSC.random(2, 2, 2, generator)
    fsc_value(pomdp, fsc, horizon=15).backward()
    exact = torch.cat([fsc.action_weights.grad.flatten(), fsc.transition_weights.grad.flatten()])
    batches = []
    for _ in range(6):
        res = rollout(_vector(pomdp, "NextStep"), fsc, 1000, generator, max_steps=15, gradient=True, engine="general")
        batches.append(torch.cat([res.action_gradient[0].flatten(), res.transition_gradient[0].flatten()]))
    b = torch.stack(batches)
    mean, se = b.mean(0), b.std(0) / np.sqrt(b.shape[0])
    assert (mean - exact).abs().le(4.5 * se + 1e-12).all(), (mean, exact, se)
    with pytest.raises(ValueError, match="engine='general' needs"):
        rollout(pomdp, fsc, 1, generator, engine="general")
    with pytest.raises(ValueError, match="Discrete"):
        import gymnasium

        rollout(gymnasium.make("CartPole-v1"), fsc, 1, generator)
    assert make_env(pomdp).observation_space.n == 2


def test_any_gymnasium_env_with_discrete_spaces(generator):
    import gymnasium

    # FrozenLake 4x4 without slipping: the controller 'down, down, right, right, down, right' is
    # not expressible memorylessly, but a one-state controller choosing right then down at
    # random reaches the goal sometimes; returns are 0 or 1 and episodes end at the holes.
    env = gymnasium.make("FrozenLake-v1", is_slippery=False)
    fsc = FSC.uniform(1, 4, 16)
    res = rollout(env, fsc, 200, generator, max_steps=100)
    assert set(res.returns.unique().tolist()) <= {0.0, 1.0} and bool(res.terminated.any())
    assert int(res.lengths.max()) <= 100
