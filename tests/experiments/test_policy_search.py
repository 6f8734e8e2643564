"""Tables 5.3-5.5 at quick scale: every unit runs, the summaries put the thesis' numbers beside ours."""

import json

import pytest

from ignota.experiments import policy_search as ps
from ignota.experiments.registry import experiments


@pytest.fixture(scope="module")
def quick_results():
    out = {}
    for name in ("table-5.3", "table-5.4", "table-5.5"):
        exp = experiments()[name]
        out[name] = {u.key: u.fn(**u.kwargs) for u in exp.units("quick")}
    return out


def test_registered_and_keys_unique():
    exps = experiments()
    for name in ("table-5.3", "table-5.4", "table-5.5"):
        assert exps[name].chapter == "ch5"
        for scale in ("quick", "paper"):
            keys = [u.key for u in exps[name].units(scale)]
            assert len(keys) == len(set(keys))
    paper = exps["table-5.3"].units("paper")
    runs = [u for u in paper if u.fn is ps.annealing_run]
    assert len(runs) == sum(r[2] for r in ps.TABLE_5_3)
    assert {u.kwargs["config"]["proposals"] for u in runs} == {1000}
    gaps_units = [u for u in exps["table-5.5"].units("paper")]
    assert sorted({(u.kwargs["cloning"], u.kwargs["gaps"]) for u in gaps_units}) == [(0.0, 0.95), (0.1, 0.425), (0.1, 0.85)]


def test_quick_tables(quick_results, tmp_path):
    for name, results in quick_results.items():
        json.dumps(results)
        section = experiments()[name].summarise("quick", results, tmp_path)
        json.dumps(section.data)
        assert section.figures and all(p.exists() for p in section.figures)
        assert "Welch" in section.markdown
        for r in results.values():
            if "best_exact_value" in r:
                assert r["best_exact_value"] <= 1.0  # goal tasks: at most +1 in a step
                assert len(r["estimated_returns"]) == 4
    md = experiments()["table-5.3"].summarise("quick", quick_results["table-5.3"], tmp_path).markdown
    assert "-57.41" in md and "-681.3" in md and "-917.8" in md  # thesis figures beside ours
    bounds = quick_results["table-5.3"]["bounds-tunnels"]
    assert bounds["oracle"] == pytest.approx(-33.0, abs=1.5)
    assert bounds["random_mean"] < -500
    md5 = experiments()["table-5.5"].summarise("quick", quick_results["table-5.5"], tmp_path).markdown
    assert "GAPS and perturbation > GAPS" in md5
