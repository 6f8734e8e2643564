"""Chapter 2 planning experiment: units against the reference values, skipping without the
shared data, and a summary that puts the reference numbers beside ours."""

from __future__ import annotations

import dataclasses

import pytest

from ignota.experiments import planning as pl
from ignota.experiments.registry import experiments


def test_registered_as_chapter_2():
    known = experiments()
    assert "planning" in known and known["planning"].chapter == "ch2"


def test_unit_keys_per_scale():
    quick = [u.key for u in pl._units("quick")]
    paper = [u.key for u in pl._units("paper")]
    assert quick == ["exact-tiger.95", "tiger-horizons", "hsvi-tiger.95", "hsvi-4x3.95", "mouse-maze"]
    assert paper[:4] == quick[:4] and {"hsvi-hallway", "hsvi-hallway2", "hsvi-tiger-grid"} <= set(paper)
    # every unit's keyword arguments are JSON-ready (the runner stores them)
    import json

    for u in pl._units("paper"):
        json.dumps(u.kwargs)
    assert pl.PlanningConfig.from_json(pl.PlanningConfig.quick().to_json()) == pl.PlanningConfig.quick()


def test_tiger_horizons_match_the_reference():
    r = pl.horizon_run([1, 2, 3, 4, 5, 10])
    for row in r["rows"]:
        ref = pl.TIGER_HORIZON_REFERENCE[row["d"]]
        # the reference prints 4 to 6 decimals; exact VI and lookahead are independent planners
        assert row["exact"] == pytest.approx(ref, abs=1e-4)
        assert row["lookahead"] == pytest.approx(ref, abs=1e-4)
        assert row["exact"] == pytest.approx(row["lookahead"], abs=1e-9)


def test_mouse_maze_closed_form_policy_value_and_monte_carlo():
    r = pl.mouse_maze_run(0.95, 0.9, 2000, seed=3)
    assert r["moves"] == 18  # the layout's shortest path from 46 to the cheese (models/worlds/mouse_maze.py)
    assert r["value"] == pytest.approx(r["closed_form"], abs=1e-8)
    assert r["value"] == pytest.approx(r["policy_value"], abs=1e-8)
    # Monte Carlo within 4 standard errors: failure rate about 6e-5 for a fixed seed's first use
    assert abs(r["monte_carlo"] - r["value"]) < 4 * r["monte_carlo_se"]
    again = pl.mouse_maze_run(0.95, 0.9, 2000, seed=3)
    assert {k: v for k, v in again.items() if k != "seconds"} == {k: v for k, v in r.items() if k != "seconds"}


def test_closed_form_edge_cases():
    # one move that always succeeds: the single step earns the goal reward
    assert pl.mouse_maze_closed_form(1, 1.0, 0.9) == pytest.approx(100.0)
    # two sure moves: -1 then 100 discounted once
    assert pl.mouse_maze_closed_form(2, 1.0, 0.9) == pytest.approx(-1 + 0.9 * 100)


def test_exact_run_time_limited_brackets_pomdp_solve(pomdp_dir):
    # tiger.95 converges in about 1 s (272 epochs), so 0.02 s stops it well before the end
    r = pl.exact_run("tiger.95.POMDP", 1e-6, time_limit=0.02)
    assert not r["converged"] and r["epochs"] >= 1
    # V_t is within residual * gamma / (1 - gamma) of V*, so the reference must lie in that bracket
    assert abs(r["value"] - pl.TIGER_EXACT) <= r["error_bound"] + 1e-6


def test_missing_shared_data_is_reported_as_skipped(tmp_path, monkeypatch):
    monkeypatch.setenv("IGNOTA_SHARED", str(tmp_path))
    r = pl.exact_run("tiger.95.POMDP", 1e-6, time_limit=1.0)
    assert set(r) == {"skipped"} and str(tmp_path) in r["skipped"]
    section = pl._summarise("quick", {"exact-tiger.95": r}, tmp_path)
    assert "Not run" in section.markdown


def test_unknown_problem_is_an_error():
    with pytest.raises(ValueError, match="unknown planning problem"):
        pl.hsvi_run("no-such-problem", 0.01, 1.0)


def test_hsvi_small_problems_reach_the_reference(pomdp_dir):
    for problem in ("tiger.95", "4x3.95"):
        r = pl.hsvi_run(problem, 0.01, 20.0)
        ref = pl.REFERENCE[problem]["sarsop"][-1]
        assert r["lower"] <= r["upper"] + 1e-9
        assert r["upper"] - r["lower"] <= 0.01 + 1e-9, r
        assert r["lower"] <= ref[2] + 1e-4 and r["upper"] >= ref[1] - 1e-4  # overlaps SARSOP's bracket
        assert all(lo <= hi + 1e-9 for _, lo, hi in r["trace"])
        if problem == "tiger.95":
            assert r["lower"] - 1e-6 <= pl.TIGER_EXACT <= r["upper"] + 1e-6


def test_summary_has_the_reference_numbers_and_figures(tmp_path, pomdp_dir):
    cfg = dataclasses.replace(pl.PlanningConfig.quick(), exact_time_limit=1.0, horizons=(1, 3, 10),
                              hsvi_small_time_limit=20.0, mouse_episodes=500)
    results = {u.key: u.fn(**u.kwargs) for u in pl._units("quick", cfg)}
    section = pl._summarise("quick", results, tmp_path)
    md = section.markdown
    for number in ("19.371368", "6.693368", "2.3098", "[19.3711, 19.3721]", "[1.88988, 1.89085]", "closed form"):
        assert number in md, number
    assert {p.name for p in section.figures} == {"hsvi-bounds.png", "tiger-horizons.png", "mouse-maze-values.png"}
    assert all(p.exists() for p in section.figures)
    quantities = [r["quantity"] for r in section.summary_rows]
    assert "exact VI V(b0), tiger.95" in quantities and "mouse maze V(46), value iteration" in quantities
    assert all(r["experiment"] == "planning" for r in section.summary_rows)
    # a converged exact run agrees with pomdp-solve; one stopped by its time limit is neither
    # claimed to agree nor to disagree (tiger.95 converges in about a second, so either can happen)
    exact_row = next(r for r in section.summary_rows if r["quantity"].startswith("exact VI"))
    assert exact_row["agrees"] is (True if results["exact-tiger.95"]["converged"] else None)
    assert all(r["agrees"] for r in section.summary_rows if r["quantity"].startswith(("HSVI bounds", "mouse", "Tiger")))
    # the speed goals are reported as measured in the section, never as a summary verdict
    assert not [r for r in section.summary_rows if "goal" in r["quantity"]]
    assert "goal met" in md
    assert all(r["verdict"] in ("agrees", "disagrees") for r in section.summary_rows)


@pytest.mark.slow
def test_quick_scale_units_as_registered(tmp_path, pomdp_dir):
    results = {u.key: u.fn(**u.kwargs) for u in pl._units("quick")}
    section = pl._summarise("quick", results, tmp_path)
    assert "19.371368" in section.markdown and len(section.summary_rows) >= 5


@pytest.fixture
def float32_default():
    """The runner's worker processes keep torch's float32 default (conftest sets float64)."""
    import torch

    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)
    yield
    torch.set_default_dtype(old)


def test_units_compute_in_float64_whatever_the_default(float32_default, pomdp_dir):
    m = pl.mouse_maze_run(0.95, 0.9, 200, seed=0)
    assert m["value"] == pytest.approx(m["closed_form"], abs=1e-8)
    h = pl.horizon_run([4, 5])
    assert [round(r["exact"], 6) for r in h["rows"]] == [pl.TIGER_HORIZON_REFERENCE[4], pl.TIGER_HORIZON_REFERENCE[5]]
    assert [round(r["lookahead"], 6) for r in h["rows"]] == [pl.TIGER_HORIZON_REFERENCE[4], pl.TIGER_HORIZON_REFERENCE[5]]
    r = pl.hsvi_run("tiger.95", 0.01, 20.0)
    assert r["lower"] - 1e-6 <= pl.TIGER_EXACT <= r["upper"] + 1e-6
