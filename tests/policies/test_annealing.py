"""Population simulated annealing (thesis 5.3, Algorithm 5.1) and its operators (Table 5.1)."""

import numpy as np
import pytest
import torch

from ignota.models import TabularPOMDP
from ignota.models.worlds import tiger
from ignota.policies.annealing import AnnealingConfig, cloning_weights, population_annealing
from ignota.policies.fsc_evaluation import population_values
from ignota.policies.rollout import set_threads, world_tables

from .test_fsc_evaluation import outcome_world


def one_step(world, generator, **overrides):
    """One iteration with one proposal per member at a huge temperature (everything accepted)."""
    cfg = AnnealingConfig(population=overrides.pop("population", 40), proposals=1, episodes=2,
                          initial_temperature=1e12, max_iterations=1, **overrides)
    return population_annealing(world, cfg, generator)


def test_thesis_defaults():
    cfg = AnnealingConfig()
    assert (cfg.population, cfg.proposals, cfg.episodes, cfg.min_states, cfg.max_states) == (10, 1000, 10, 1, 5)
    assert (cfg.initial_temperature, cfg.final_temperature, cfg.cooling) == (100.0, 0.001, 0.9)
    assert (cfg.cloning, cfg.jumping, cfg.gaps, cfg.initial_states, cfg.initial_weight) == (0.10, 0.05, 0.0, 1, 1.0)
    assert cfg.max_steps == 1000 and cfg.schedule_length() == 110


@pytest.mark.parametrize("bad, match", [
    (dict(cloning=0.7, jumping=0.5), "exceeds 1"),
    (dict(cooling=1.0), "cooling"),
    (dict(max_states=0), "min_states"),
    (dict(acceptance="boltzmann"), "acceptance"),
])
def test_bad_config_is_named(bad, match, generator):
    with pytest.raises(ValueError, match=match):
        population_annealing(outcome_world(), AnnealingConfig(**bad), generator)


def test_cloning_weights_increase_with_return():
    w = cloning_weights(np.array([-10.0, -4.0, -7.0, -4.0]))
    assert w.sum() == pytest.approx(1.0)
    assert w[1] == w[3] > w[2] > w[0] > 0
    assert cloning_weights(np.array([-3.0, -3.0])).tolist() == [0.5, 0.5]
    np.testing.assert_allclose(cloning_weights(np.array([1.0, 2.0, 5.0])), cloning_weights(np.array([1.0, 2.0, 5.0]) - 100))


def test_perturbation_changes_one_weight_within_half(generator):
    res = one_step(outcome_world(), generator, cloning=0.0, jumping=0.0, initial_states=2)
    pop = res.population
    before_a = torch.zeros_like(pop.action_weights)
    before_a[:, :2] = 1.0
    before_t = torch.zeros_like(pop.transition_weights)
    before_t[:, :2, :, :2] = 1.0
    changed = (pop.action_weights != before_a).flatten(1).sum(1) + (pop.transition_weights != before_t).flatten(1).sum(1)
    assert changed.tolist() == [1] * 40  # every proposal accepted at this temperature
    new = torch.cat([pop.action_weights.flatten(), pop.transition_weights.flatten()])
    new = new[(new != 0) & (new != 1)]
    assert bool(((new >= 0.5) & (new <= 1.5)).all())
    a_changed = int(((pop.action_weights != before_a).flatten(1).sum(1) > 0).sum())
    assert 8 <= a_changed <= 32  # action or transition matrix, one half each (binomial(40, 1/2))


def test_jumping_moves_one_size_within_bounds(generator):
    res = one_step(outcome_world(), generator, cloning=0.0, jumping=1.0, initial_states=3, max_states=3)
    assert res.population.sizes.tolist() == [2] * 40
    res = one_step(outcome_world(), generator, cloning=0.0, jumping=1.0, initial_states=2, max_states=4)
    sizes = res.population.sizes
    assert set(sizes.tolist()) <= {1, 3} and 8 <= int((sizes == 3).sum()) <= 32
    pop = res.population
    for i in range(40):
        n = int(sizes[i])
        w = torch.cat([pop.action_weights[i, :n].flatten(), pop.transition_weights[i, :n, :, :n].flatten()])
        assert bool(((w >= 0.1) & (w <= 2.0)).all())
        assert float(pop.action_weights[i, n:].abs().sum() + pop.transition_weights[i, :, :, n:].abs().sum()) == 0.0


def test_operator_frequencies_follow_the_probabilities(generator):
    cfg = AnnealingConfig(population=4, proposals=2000, episodes=1, cloning=0.2, jumping=0.1, gaps=0.3,
                          max_iterations=1)
    res = population_annealing(outcome_world(), cfg, generator)
    tries = res.history[0]["operator_tries"]
    n = 8000
    for name, p in [("cloning", 0.2), ("jumping", 0.1), ("gaps", 0.3), ("perturbation", 0.4)]:
        assert abs(tries[name] - n * p) < 4.5 * np.sqrt(n * p * (1 - p)), (name, tries)


def test_low_temperature_accepts_only_improvements_of_a_deterministic_world(generator):
    # at temperature 1e-9 a worse proposal is accepted with probability ~1e-9 |d|^-1
    cfg = AnnealingConfig(population=3, proposals=200, episodes=4, initial_temperature=1e-9,
                          final_temperature=1e-12, max_iterations=3)
    res = population_annealing(tiger(episodic=True, discount=1.0), cfg, generator)
    best = [h["mean_estimated_return"] for h in res.history]
    assert best == sorted(best)


def test_same_seed_same_run_and_resume(tmp_path, generator):
    world = world_tables(outcome_world())
    cfg = AnnealingConfig(population=4, proposals=30, episodes=3, gaps=0.3, initial_temperature=1.0, max_iterations=6)
    set_threads(2)
    full = population_annealing(world, cfg, torch.Generator().manual_seed(5))
    set_threads(1)
    again = population_annealing(world, cfg, torch.Generator().manual_seed(5))
    assert torch.equal(full.estimated_returns, again.estimated_returns)
    assert torch.equal(full.population.transition_weights, again.population.transition_weights)
    # interrupted after 3 iterations, then resumed
    ckpt = tmp_path / "run.pt"
    part = population_annealing(world, AnnealingConfig(**{**cfg.__dict__, "max_iterations": 3}),
                                torch.Generator().manual_seed(5), checkpoint=ckpt)
    assert part.iterations == 3 and ckpt.exists()
    resumed = population_annealing(world, cfg, torch.Generator().manual_seed(999), checkpoint=ckpt)
    assert resumed.iterations == 6
    assert torch.equal(full.estimated_returns, resumed.estimated_returns)
    assert torch.equal(full.population.action_weights, resumed.population.action_weights)
    assert resumed.env_steps == full.env_steps
    with pytest.raises(ValueError, match="different config"):
        population_annealing(world, AnnealingConfig(**{**cfg.__dict__, "episodes": 4}), generator, checkpoint=ckpt)


def test_finds_the_optimum_of_a_small_goal_task(generator):
    from ignota.models.worlds import WORLDS, make_world

    if "load-unload" not in WORLDS:
        pytest.skip("load-unload world not registered")
    world = make_world("load-unload")
    cfg = AnnealingConfig(proposals=100)
    res = population_annealing(world, cfg, generator)
    exact = population_values(world, res.population)
    assert res.estimated_returns.max().item() == -4.0
    assert exact.max().item() > -4.1


def coin_world() -> TabularPOMDP:
    """One step, then the episode ends with reward +1 or -1 by a fair coin, whatever the action:
    every controller's value is exactly 0, so any estimate above 0 is luck."""
    T = torch.tensor([[0.0, 0.5, 0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    O = torch.ones(2, 3, 1)
    R = torch.tensor([0.0, 1.0, -1.0])[None, None, :, None].expand(2, 3, 3, 1)
    return TabularPOMDP(T, O, R, torch.tensor([1.0, 0.0, 0.0]), 1.0, terminal=torch.tensor([False, True, True]))


@pytest.mark.parametrize("reestimate", [False, True])
def test_reestimate_scores_the_incumbent_afresh(reestimate, generator):
    # Population 8, 60 proposals of 4 episodes each at a tiny temperature (pure hill climbing).
    # Kept scores ratchet to the luckiest estimate, +1 (4 heads: P = 1/16 per proposal, so a
    # chain misses it with probability (15/16)^60 = 0.02, all 8 chains 1e-14). Fresh scores of
    # the incumbent stay near the true value 0. Each proposal costs 4 episodes of one step, plus
    # 4 more for the incumbent when re-estimating: the step counts are exact.
    cfg = AnnealingConfig(population=8, proposals=60, episodes=4, initial_temperature=1e-9,
                          final_temperature=1e-12, max_iterations=1, reestimate=reestimate)
    res = population_annealing(coin_world(), cfg, generator)
    assert res.history[0]["env_steps"] == 8 * 60 * 4 * (2 if reestimate else 1)
    mean = float(res.estimated_returns.mean())
    if reestimate:
        # each final score is one fresh comparison's winner: over 20 seeds the mean was 0.31
        # (sd 0.12), so 0.75 fails with probability about 2e-4 (the seed here is fixed)
        assert mean < 0.75
    else:
        assert mean == 1.0


def test_cloning_from_the_current_population(generator):
    # Without cloning the chains never meet, so processing them one at a time changes nothing.
    base = dict(population=4, proposals=30, episodes=3, cooling=0.3, max_iterations=3, max_steps=40)
    world = tiger(episodic=True, discount=0.95)
    runs = {src: population_annealing(world, AnnealingConfig(cloning=0.0, cloning_source=src, **base),
                                      torch.Generator().manual_seed(3))
            for src in ("iteration-start", "current")}
    a, b = runs["iteration-start"], runs["current"]
    assert torch.equal(a.estimated_returns, b.estimated_returns) and a.env_steps == b.env_steps
    assert torch.equal(a.population.action_weights, b.population.action_weights)
    # With cloning they differ, and each is reproducible from its seed.
    once, twice = (population_annealing(world, AnnealingConfig(cloning=0.5, cloning_source="current", **base),
                                        torch.Generator().manual_seed(3)) for _ in range(2))
    start = population_annealing(world, AnnealingConfig(cloning=0.5, **base), torch.Generator().manual_seed(3))
    assert torch.equal(once.estimated_returns, twice.estimated_returns)
    assert not torch.equal(once.population.action_weights, start.population.action_weights)


def test_resume_from_a_checkpoint_written_before_new_config_fields(tmp_path):
    world = world_tables(outcome_world())
    cfg = AnnealingConfig(population=3, proposals=10, episodes=2, initial_temperature=1.0, max_iterations=4)
    full = population_annealing(world, cfg, torch.Generator().manual_seed(2))
    ckpt = tmp_path / "old.pt"
    population_annealing(world, AnnealingConfig(**{**cfg.__dict__, "max_iterations": 2}),
                         torch.Generator().manual_seed(2), checkpoint=ckpt)
    state = torch.load(ckpt, weights_only=False)
    for key in ("reestimate", "cloning_source"):  # as written by the first release
        del state["config"][key]
    torch.save(state, ckpt)
    resumed = population_annealing(world, cfg, torch.Generator().manual_seed(0), checkpoint=ckpt)
    assert torch.equal(resumed.estimated_returns, full.estimated_returns)


def test_gaps_operator_ascends_with_the_step_it_is_given(generator):
    # Every proposal is one GAPS step from the same controller, accepted at temperature 1e12, so
    # (new - old) / alpha is the kernel's GAPS estimate. Averaged over 16 members of 1000 episodes
    # it must point along the exact gradient of the 10-step value (cosine > 0.95; measured 0.9997)
    # with the same length (projection ratio 0.8..1.25; measured 1.008). Descent (+= to -=) gives
    # cosine -1, a 10x step a ratio near 10.
    from ignota.policies.fsc import FSC, FSCPopulation
    from ignota.policies.fsc_evaluation import fsc_value

    pomdp, horizon, alpha = outcome_world(), 10, 0.01
    fsc = FSC.random(2, 2, 2, torch.Generator().manual_seed(1))
    fsc_value(pomdp, fsc, horizon=horizon).backward()
    exact = torch.cat([fsc.action_weights.grad.flatten(), fsc.transition_weights.grad.flatten()])
    start = FSCPopulation.from_fscs([fsc] * 16)
    cfg = AnnealingConfig(population=16, proposals=1, episodes=1000, cloning=0.0, jumping=0.0, gaps=1.0,
                          initial_temperature=1e12, max_iterations=1, max_steps=horizon, initial_states=2,
                          max_states=2, gaps_step_size=alpha, gaps_update="batch")  # one step of the average
    res = population_annealing(pomdp, cfg, generator, initial_population=start)
    step = torch.cat([(res.population.action_weights - start.action_weights).flatten(1),
                      (res.population.transition_weights - start.transition_weights).flatten(1)], 1) / alpha
    mean = step.detach().mean(0)
    cosine = float(mean @ exact / (mean.norm() * exact.norm()))
    ratio = float(mean @ exact / (exact @ exact))
    assert cosine > 0.95, (cosine, mean, exact)
    assert 0.8 < ratio < 1.25, ratio


def choice_world() -> TabularPOMDP:
    """One step: action 0 earns +1, action 1 earns -1, then the episode ends."""
    T = torch.tensor([0.0, 1.0])[None, None, :].expand(2, 2, 2)
    O = torch.ones(2, 2, 1)
    R = torch.tensor([1.0, -1.0])[:, None, None, None].expand(2, 2, 2, 1)
    return TabularPOMDP(T, O, R, torch.tensor([1.0, 0.0]), 1.0, terminal=torch.tensor([False, True]))


def test_cloning_copies_members_by_their_returns(generator):
    # 20 members choose action 0 (return +1), 20 action 1 (return -1), each with probability
    # 1 - 2e-9. One cloning proposal each, all accepted: cloning_weights gives the good half
    # 2.05 / 2.1 = 97.6% of the draws (39 of 40 expected, sd 1.0); cloning that ignored the
    # returns would give 20 (sd 3.2). 32 or more good copies fails under the returns' weights
    # with probability < 1e-9, and passes uniform cloning with probability about 1e-4.
    from ignota.policies.fsc import FSCPopulation

    aw = torch.zeros(40, 1, 2)
    aw[:20, 0, 0], aw[20:, 0, 1] = 10.0, 10.0
    start = FSCPopulation(aw, torch.zeros(40, 1, 1, 1), torch.ones(40, dtype=torch.long))
    cfg = AnnealingConfig(population=40, proposals=1, episodes=5, cloning=1.0, jumping=0.0, initial_temperature=1e12,
                          max_iterations=1, max_states=1)
    res = population_annealing(choice_world(), cfg, generator, initial_population=start)
    good = int((res.population.action_weights[:, 0, 0] > 0).sum())
    assert good >= 32, good
    assert res.history[0]["operator_accepts"]["cloning"] == 40


def test_general_path_runs_the_same_search_on_an_environment(generator):
    # The Python chains over a gymnasium env (engine="general") against the compiled kernel on
    # the same world: both hill-climb Load/Unload-like outcome_world from the thesis' initial
    # controller; their final estimates agree in distribution to within a loose bound (each is
    # a mean of 10-episode estimates of 6 members; measured difference of means 0.1-0.3).
    from ignota.models.gym_env import make_env

    world = outcome_world()
    cfg = AnnealingConfig(population=6, proposals=15, episodes=10, cloning=0.2, jumping=0.1, gaps=0.3,
                          initial_temperature=0.05, max_iterations=2, max_steps=30, max_states=2)
    general = population_annealing(make_env(world, max_steps=30), cfg, torch.Generator().manual_seed(1), engine="general")
    fast = population_annealing(make_env(world, max_steps=30), cfg, torch.Generator().manual_seed(1))
    assert general.history[0]["operator_tries"]["gaps"] > 0 and general.iterations == 2
    values = {name: population_values(world, r.population, horizon=30) for name, r in
              (("general", general), ("fast", fast))}
    start = population_values(world, population_annealing(world, AnnealingConfig(**{**cfg.__dict__, "max_iterations": 0}),
                                                          generator).population, horizon=30)
    assert float(values["general"].mean()) > float(start.mean()) and float(values["fast"].mean()) > float(start.mean())
    assert abs(float(values["general"].mean() - values["fast"].mean())) < 0.6
    again = population_annealing(make_env(world, max_steps=30), cfg, torch.Generator().manual_seed(1), engine="general")
    assert torch.equal(again.estimated_returns, general.estimated_returns)


@pytest.mark.parametrize("acceptance", ["text", "printed", "metropolis"])
def test_acceptance_rules(acceptance, generator):
    # coin_world: every proposal is as good as any; a worse estimate (d = -0.5 .. -2 here) is
    # accepted with min(1, temp/|d|), min(1, exp(d)/temp) or exp(d/temp). At temperature 4 the
    # text rule accepts everything, the printed rule accepts a worse one with exp(d)/4 < 0.25
    cfg = AnnealingConfig(population=8, proposals=200, episodes=4, initial_temperature=4.0, max_iterations=1,
                          acceptance=acceptance)
    rate = population_annealing(coin_world(), cfg, generator).history[0]["acceptance_rate"]
    if acceptance == "text":
        assert rate == 1.0
    elif acceptance == "printed":
        assert rate < 0.75
    else:
        assert 0.75 < rate < 1.0


def test_gaps_per_episode_steps_further_than_the_batch_average(generator):
    # the per-episode update (eq. 4.16-4.17 after each of E episodes) moves about E times as far
    # as one step along the batch average
    from ignota.policies.fsc import FSC, FSCPopulation

    fsc = FSC.random(2, 2, 2, torch.Generator().manual_seed(1))
    start = FSCPopulation.from_fscs([fsc] * 8)
    lengths = {}
    for update in ("batch", "episode"):
        cfg = AnnealingConfig(population=8, proposals=1, episodes=20, cloning=0.0, jumping=0.0, gaps=1.0,
                              initial_temperature=1e12, max_iterations=1, max_steps=10, initial_states=2,
                              max_states=2, gaps_step_size=0.01, gaps_update=update)
        res = population_annealing(outcome_world(), cfg, generator, initial_population=start)
        lengths[update] = float((res.population.action_weights - start.action_weights).detach().norm())
    assert 8 < lengths["episode"] / lengths["batch"] < 40, lengths


def test_in_place_updates_the_module(generator):
    from ignota.policies.fsc import FSCPopulation

    pop = FSCPopulation.uniform(4, 1, 3, 2, 2)
    weights = pop.transition_weights
    cfg = AnnealingConfig(population=4, proposals=20, episodes=3, max_states=3, jumping=0.5, max_iterations=2)
    res = population_annealing(outcome_world(), cfg, generator, initial_population=pop, in_place=True)
    assert res.population is pop and pop.transition_weights is weights
    assert not bool((pop.transition_weights == 0).all()) and pop.sizes.tolist() == res.history[-1]["sizes"]


def test_general_path_on_a_vector_env_is_reproducible():
    import gymnasium

    from ignota.models.gym_env import make_env

    world = outcome_world()
    env = gymnasium.vector.SyncVectorEnv([lambda: make_env(world, max_steps=30)] * 3)
    cfg = AnnealingConfig(population=3, proposals=5, episodes=4, gaps=0.3, max_iterations=1, max_steps=30, max_states=2)
    runs = [population_annealing(env, cfg, torch.Generator().manual_seed(0), engine="general") for _ in range(2)]
    assert torch.equal(runs[0].estimated_returns, runs[1].estimated_returns)
    assert sum(runs[0].history[0]["operator_tries"].values()) == 15 and runs[0].env_steps > 0


def dense_world() -> TabularPOMDP:
    """Six states, 18 outcomes per row: the sampler's alias path (rows longer than 8)."""
    g = torch.Generator().manual_seed(3)
    S, A, O = 6, 2, 3
    T = torch.rand(A, S, S, generator=g, dtype=torch.float64)
    T[:, :, -1] += 0.3
    T = T / T.sum(-1, keepdim=True)
    Z = torch.rand(A, S, O, generator=g, dtype=torch.float64)
    Z = Z / Z.sum(-1, keepdim=True)
    R = -torch.rand(A, S, 1, 1, generator=g, dtype=torch.float64)
    term = torch.zeros(S, dtype=torch.bool)
    term[-1] = True
    return TabularPOMDP(T, Z, R, torch.full((S,), 1.0 / S, dtype=torch.float64), 1.0, terminal=term)


# Exact output of short runs, recorded before the sampler's speed changes (2026-12-15, 13speed): the
# stored paper-scale units are only valid while the same seed gives the same numbers, so a change to
# the kernel or the sampler that moves any draw fails here.
PINNED = {
    "m-maze-gaps": (dict(population=4, proposals=30, cloning=0.1, jumping=0.05, gaps=0.45, gaps_update="batch"),
                    [-38.2, -28.2, -30.0, -36.2], [2, 2, 2, 2], 1722150, 13),
    "m-maze-gaps-episode": (dict(population=3, proposals=20, cloning=0.1, jumping=0.05, gaps=0.45, gaps_update="episode"),
                            [-19.2, -21.0, -14.4], [2, 2, 2], 1307654, 11),
    "dense-metropolis": (dict(population=4, proposals=40, acceptance="metropolis"),
                         [-0.059076628282923725, -0.16169000014028295, -0.11185053650660133, -0.09538601313065993],
                         [2, 2, 2, 2], 36967, 17),
    "small-maze-stochastic": (dict(population=3, proposals=10, max_iterations=6), [-38.8, -249.2, -60.8], [2, 2, 2], 339655, 6),
}


@pytest.mark.parametrize("case", sorted(PINNED))
def test_short_runs_give_their_pinned_numbers(case):
    from ignota.models.worlds import make_world

    set_threads(1)
    overrides, returns, sizes, env_steps, iterations = PINNED[case]
    world = dense_world() if case.startswith("dense") else make_world(case.split("-gaps")[0])
    res = population_annealing(world, AnnealingConfig(episodes=5, cooling=0.5, **overrides), torch.Generator().manual_seed(11))
    assert (res.estimated_returns.tolist(), res.population.sizes.tolist(), res.env_steps, res.iterations) == \
        (returns, sizes, env_steps, iterations)


def test_kernel_caches_older_than_the_rollout_code_are_dropped(monkeypatch):
    # numba's cache checks only the defining file; annealing's kernels compile rollout.py's episode code in
    import os
    from pathlib import Path

    from ignota.policies import annealing, rollout

    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    cache = Path(annealing.__file__).parent / "__pycache__"
    cache.mkdir(exist_ok=True)
    stale, fresh = cache / "annealing._test_stale-1.py311.nbi", cache / "annealing._test_fresh-1.py311.nbi"
    src = Path(rollout.__file__).stat().st_mtime
    for f, t in ((stale, src - 10), (fresh, src + 10)):
        f.write_bytes(b"")
        os.utime(f, (t, t))
    try:
        annealing._drop_stale_kernels()
        assert not stale.exists() and fresh.exists()
    finally:
        stale.unlink(missing_ok=True)
        fresh.unlink(missing_ok=True)
