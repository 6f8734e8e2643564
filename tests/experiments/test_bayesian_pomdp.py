"""Chapter 6 experiments: quick-scale smoke runs, determinism for a seed, and the thesis' priors."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ignota.experiments import bayesian_pomdp as bp
from ignota.experiments.registry import experiments


def test_registered():
    names = experiments()
    assert "fig-6.1" in names and names["fig-6.1"].chapter == "ch6"


def test_tiger_quick_units_and_summary(tmp_path):
    cfg = dataclasses.replace(bp.TigerConfig.quick(), runs=1, episodes=6)
    units = bp._tiger_units("quick", cfg)
    assert [u.key for u in units] == ["vbem-run0000", "bapomdp-run0000"]
    results = {u.key: u.fn(**u.kwargs) for u in units}
    again = {u.key: u.fn(**u.kwargs) for u in units}
    assert results == again  # same seed, same numbers
    for r in results.values():
        assert len(r["returns"]) == 6 and all(s >= 1 for s in r["steps"])
        # the learned sensor moves from the prior's 0.625 (mean) / 0.667 (MAP) towards 0.85
        assert 0.6 < r["accuracy"][-1] < 0.95
    section = bp._tiger_summarise("quick", results, tmp_path, cfg)
    assert "| 1-" in section.markdown and "thesis" in section.markdown
    assert all(p.exists() and p.suffix == ".png" for p in section.figures)
    assert section.summary_rows[0]["experiment"] == "fig-6.1"


def test_tiger_prior_is_the_thesis_psi0():
    cfg = bp.TigerConfig()
    world = bp.tiger_world(cfg)
    prior = bp.tiger_observation_prior(cfg, world)
    assert prior[0, 0].tolist() == [5.0, 3.0] and prior[0, 1].tolist() == [3.0, 5.0]
    assert float(prior[1:].abs().sum()) == 0.0 and float(prior[0, 2].abs().sum()) == 0.0
    # expected accuracy under the prior is 62.5% (thesis 6.4.1)
    assert float(prior[0, 0, 0] / prior[0, 0].sum()) == pytest.approx(0.625)


def test_unknown_method_is_an_error():
    with pytest.raises(ValueError, match="unknown Tiger method"):
        bp.tiger_run("sarsa", 0, bp.TigerConfig.quick().to_json())


def test_grid_quick_run_and_summary(tmp_path):
    cfg = dataclasses.replace(bp.Grid4x3Config.quick(), episodes=2, mixing=(0.2, 0.8))
    units = bp._grid_units("quick", cfg)
    results = {u.key: u.fn(**u.kwargs) for u in units}
    assert results == {u.key: u.fn(**u.kwargs) for u in units}
    for r in results.values():
        # prior eq. 6.52: E[T] = p T + (1 - p) U, so the prior's L1 is (1 - p) sum |U - T|
        world = bp._world("grid-4x3")
        base = float((world.transition - 1 / 11).abs().sum())
        assert r["l1_prior"] == pytest.approx((1 - r["p"]) * base)
        assert len(r["l1"]) == 2 and all(x > 0 for x in r["l1"])
    section = bp._grid_summarise("quick", results, tmp_path, cfg)
    assert "47.53" in section.markdown and len(section.figures) == 2


def test_grid_learning_world_turns_terminal_rewards_into_observations():
    world = bp._world("grid-4x3")
    learn = bp.grid_learning_world(world)
    assert learn.num_observations == 6 and learn.observation_names[-2:] == ("good", "bad")
    assert bp._grid_symbol(world, 2, 1.0) == 4 and bp._grid_symbol(world, 2, -1.0) == 5
    assert bp._grid_symbol(world, 2, -0.04) == 2


def test_mmaze_data_policy_is_optimal_and_priors_follow_eq_6_53():
    world = bp._world("m-maze", discount=0.99)
    g = torch.Generator().manual_seed(5)
    agent = bp._DataPolicy(world, 0.0)
    returns = [bp.sample_episode(world, agent, g, max_steps=251).discounted_return(0.99) for _ in range(6)]
    assert returns == pytest.approx([bp.OPTIMAL_RETURN] * 6, abs=1e-4)
    weak = bp.mmaze_prior(world, "weak")
    # eq. 6.53 on a deterministic row of 11 entries: (v * 0.5 + 1) / 11.5
    row = weak.transition[0, 8]
    assert sorted(set(round(float(x), 6) for x in row)) == [round(1 / 11.5, 6), round(1.5 / 11.5, 6)]
    assert float(bp.mmaze_prior(world, "uniform").observation.min()) == 1.0
    with pytest.raises(ValueError, match="unknown M-Maze prior"):
        bp.mmaze_prior(world, "medium")


def test_mmaze_pipeline_with_qmdp_is_deterministic(tmp_path):
    cfg = dataclasses.replace(bp.MMazeConfig.quick(), planner="qmdp", episodes=10,
                              priors=("strong",), policies=("exploring",))
    units = bp._mmaze_units("quick", cfg)
    results = {u.key: u.fn(**u.kwargs) for u in units}
    assert results == {u.key: u.fn(**u.kwargs) for u in units}
    (r,) = results.values()
    assert len(r["returns_by_start"]) == 2
    # a deterministic maze: each start gives the optimal -3.95 or a return of a policy that never arrives
    for x in r["returns_by_start"]:
        assert x == pytest.approx(-3.95, abs=1e-4) or x < -50
    section = bp._mmaze_summarise("quick", results, tmp_path, cfg)
    assert "-25.96 (38.60)" in section.markdown and "30 of 40" in section.markdown


def test_units_run_under_a_float32_default_dtype():
    """The CLI runs units without the tests' float64 default; the units must not depend on it."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)
    try:
        cfg = dataclasses.replace(bp.Grid4x3Config.quick(), episodes=3, mixing=(0.2,))
        r = bp.grid_run(0.2, 0, cfg.to_json())
        t = bp.tiger_run("vbem", 0, dataclasses.replace(bp.TigerConfig.quick(), episodes=3).to_json())
    finally:
        torch.set_default_dtype(old)
    assert len(r["l1"]) == 3 and len(t["returns"]) == 3


def test_mmaze_quick_unit_with_hsvi():
    cfg = dataclasses.replace(bp.MMazeConfig.quick(), hsvi_time_limit=0.5)
    unit = [u for u in bp._mmaze_units("quick", cfg) if u.key == "strong-exploring-rep00"][0]
    r = unit.fn(**unit.kwargs)
    assert r["hsvi_lower"] <= r["hsvi_upper"] + 1e-9
    assert r["return"] <= bp.OPTIMAL_RETURN + 1e-3
