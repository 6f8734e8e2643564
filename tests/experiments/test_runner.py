"""The experiment runner: resumable store, process pool, Ray, and errors before any work starts."""

import json
import subprocess
import sys

import pytest

from ignota.experiments import registry
from ignota.experiments.registry import Experiment, Section, Unit
from ignota.experiments.runner import ResultStore, reproduce, run_units

CALLS = []


def toy_unit(seed: int, size: int) -> dict:
    import torch

    g = torch.Generator().manual_seed(seed)
    return {"seed": seed, "mean": float(torch.rand(size, generator=g, dtype=torch.float64).mean())}


def failing_unit(seed: int) -> dict:
    if seed == 2:
        raise KeyboardInterrupt  # stands in for the user pressing Ctrl-C mid-run
    return {"seed": seed}


def _summarise(scale, results, out_dir):
    means = [results[k]["mean"] for k in sorted(results)]
    return Section(markdown=f"{len(means)} runs", data={"means": means},
                   summary_rows=[{"quantity": "runs", "ours": len(means), "thesis": None}])


@pytest.fixture
def toy_experiment():
    e = Experiment(
        name="toy", chapter="ch2", title="a toy sweep",
        units=lambda scale: [Unit(f"seed={s}", toy_unit, {"seed": s, "size": 10}) for s in range(4)],
        summarise=_summarise,
    )
    registry.register(e)
    yield e
    registry._REGISTRY.pop("toy", None)


def test_store_skips_finished_units(tmp_path, toy_experiment):
    store = ResultStore(tmp_path, "quick")
    jobs = [("toy", u) for u in toy_experiment.units("quick")]
    first = run_units(jobs[:2], store, workers=1, progress=False)
    assert set(first["toy"]) == {"seed=0", "seed=1"}
    # a changed file on disk proves the second run reads instead of recomputing
    p = store.path("toy", "seed=0")
    stored = json.loads(p.read_text())
    stored["result"]["mean"] = -1.0
    p.write_text(json.dumps(stored))
    second = run_units(jobs, store, workers=1, progress=False)
    assert second["toy"]["seed=0"]["mean"] == -1.0
    assert second["toy"]["seed=3"] == toy_unit(3, 10)


def test_interrupted_run_keeps_finished_units(tmp_path):
    store = ResultStore(tmp_path, "quick")
    jobs = [("fail", Unit(f"seed={s}", failing_unit, {"seed": s})) for s in range(4)]
    with pytest.raises(KeyboardInterrupt):
        run_units(jobs, store, workers=1, progress=False)
    assert store.path("fail", "seed=0").exists() and store.path("fail", "seed=1").exists()
    assert not store.path("fail", "seed=2").exists()


def test_pool_matches_serial(tmp_path, toy_experiment):
    jobs = [("toy", u) for u in toy_experiment.units("quick")]
    serial = run_units(jobs, ResultStore(tmp_path / "a", "quick"), workers=1, progress=False)
    pooled = run_units(jobs, ResultStore(tmp_path / "b", "quick"), workers=2, progress=False)
    assert serial == pooled


def test_ray_matches_local_pool(tmp_path, toy_experiment):
    pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'ignota[ray]')")
    jobs = [("toy", u) for u in toy_experiment.units("quick")]
    pooled = run_units(jobs, ResultStore(tmp_path / "a", "quick"), workers=2, progress=False)
    on_ray = run_units(jobs, ResultStore(tmp_path / "b", "quick"), ray_address="local", progress=False)
    assert pooled == on_ray


def test_reproduce_writes_report(tmp_path, toy_experiment):
    report = reproduce("toy", "quick", tmp_path / "out", workers=1, progress=False)
    text = report.read_text()
    assert "a toy sweep" in text and "| toy | runs | 4 |" in text
    assert (tmp_path / "out" / "toy" / "data.json").exists()


@pytest.mark.parametrize("args, message", [
    (["no-such-experiment", "--scale", "quick"], "unknown experiment"),
    (["all", "--scale", "huge"], "unknown scale"),
    (["all", "--scale", "quick", "--out", "/proc/ignota-cannot-write"], "cannot write"),
])
def test_reproduce_command_errors_before_work(tmp_path, args, message):
    r = subprocess.run([sys.executable, "-m", "ignota", "reproduce", *args, "--quiet"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_store_keys_on_version_and_revision(tmp_path, toy_experiment, monkeypatch):
    """Results are reused on equal arguments only when the same ignota version and experiment
    revision wrote them, and the stored result is a JSON object (issue 11, item 8)."""
    from ignota.experiments import runner

    jobs = [("toy", u) for u in toy_experiment.units("quick")][:1]
    store = ResultStore(tmp_path, "quick", {"toy": 3})
    run_units(jobs, store, workers=1, progress=False)
    p = store.path("toy", "seed=0")
    stored = json.loads(p.read_text())
    assert stored["revision"] == 3 and stored["ignota"] == runner._version()

    def reused(store, edit=None):
        record = dict(stored)
        if edit:
            edit(record)
        record["result"] = dict(record["result"], mean=-1.0) if isinstance(record["result"], dict) else record["result"]
        p.write_text(json.dumps(record))
        return run_units(jobs, store, workers=1, progress=False)["toy"]["seed=0"]["mean"] == -1.0

    assert reused(ResultStore(tmp_path, "quick", {"toy": 3}))
    assert not reused(ResultStore(tmp_path, "quick", {"toy": 4}))  # a bumped revision recomputes
    assert not reused(ResultStore(tmp_path, "quick", {"toy": 3}), lambda r: r.pop("ignota"))  # from before versions
    assert not reused(ResultStore(tmp_path, "quick", {"toy": 3}), lambda r: r.update(ignota="0.0.1"))
    assert not reused(ResultStore(tmp_path, "quick", {"toy": 3}), lambda r: r.update(result=[1, 2]))
    p.write_text("[" * 100000 + "]" * 100000)  # damaged beyond the parser's depth: recomputed, not a traceback
    assert run_units(jobs, ResultStore(tmp_path, "quick", {"toy": 3}), workers=1, progress=False)["toy"]["seed=0"] == toy_unit(0, 10)
