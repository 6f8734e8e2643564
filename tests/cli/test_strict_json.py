"""Strict JSON in every file and stream ignota writes (issue 11, item 5): a non-finite number
becomes ``null``, with one warning on stderr naming the file and where the value was; never
``NaN`` or ``Infinity``, which are not JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ignota.experiments import registry
from ignota.experiments.registry import Experiment, Section, Unit
from ignota.models.atomic import dumps_strict, finite_or_null

from ._run import in_process

NAN, INF = float("nan"), float("inf")
CALLS: list[int] = []


def strict_load(text: str):
    """``json.loads`` that fails on ``NaN``, ``Infinity`` and ``-Infinity``."""
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c} in {text[:200]}"))


def test_dumps_strict_names_each_non_finite_value(capsys):
    bad: list[str] = []
    out = finite_or_null({"a": [1.0, NAN], "b": {"c": -INF}, "d": (INF, "x", None, True, 3)}, bad)
    assert out == {"a": [1.0, None], "b": {"c": None}, "d": [None, "x", None, True, 3]}
    assert bad == ["a[1]=nan", "b.c=-inf", "d[0]=inf"]
    text = dumps_strict({"upper": NAN, "lower": 1.5}, "bounds.json")
    assert strict_load(text) == {"upper": None, "lower": 1.5}
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning" in err and "bounds.json" in err and "upper=nan" in err
    assert dumps_strict({"a": 1.0}) == '{"a": 1.0}' and capsys.readouterr().err == ""


def test_dumps_strict_checks_values_that_default_converts(capsys):
    def default(obj):
        if isinstance(obj, (np.ndarray, torch.Tensor)):
            return obj.tolist()
        if isinstance(obj, np.generic):
            return obj.item()
        raise TypeError(type(obj).__name__)

    obj = {"array": np.array([1.0, np.inf]), "tensor": torch.tensor([NAN, 2.0]), "f32": np.float32("nan"),
           "f64": np.float64("-inf"), "ok": np.int64(3)}
    assert strict_load(dumps_strict(obj, "r.json", default=default)) == {
        "array": [1.0, None], "tensor": [None, 2.0], "f32": None, "f64": None, "ok": 3}
    err = capsys.readouterr().err
    for where in ("array[1]=inf", "tensor[0]=nan", "f32=nan", "f64=-inf"):
        assert where in err
    with pytest.raises(TypeError):
        dumps_strict({"x": object()}, default=default)


def test_print_json_still_strict(capsys):
    from ignota.cli import print_json

    print_json({"upper": NAN, "trace": [1.0, INF]})
    captured = capsys.readouterr()
    assert strict_load(captured.out) == {"upper": None, "trace": [1.0, None]}
    assert "the JSON output" in captured.err and "upper=nan" in captured.err and "trace[1]=inf" in captured.err


# --------------------------------------------------------------------------- ignota map --out
def test_map_out_files_are_strict_json(tmp_path, capsys, monkeypatch):
    """A summary with a non-finite statistic: summary.json and samples.json stay JSON."""
    import ignota.inference.map_summary as map_summary

    real = map_summary.fit_map

    def fit_with_non_finite(*args, **kwargs):
        summary, samples, kernel = real(*args, **kwargs)
        summary.log_likelihood_variance = NAN
        summary.log_likelihood = [-INF] + list(summary.log_likelihood)[1:]
        return summary, samples, kernel

    monkeypatch.setattr(map_summary, "fit_map", fit_with_non_finite)
    data = tmp_path / "walk.json"
    data.write_text(json.dumps({"obstacle": [[1, 0], [0, 1], [1, 0], [0, 1], [1, 0]],
                                "odometry": [[0, 0], [5, 0], [0, 0.2], [5.1, 0], [0.1, 0]]}))
    out = tmp_path / "o"
    r = in_process(capsys, "map", data, "--model", "ptm", "--iterations", "2", "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    summary = strict_load((out / "summary.json").read_text())
    samples = strict_load((out / "samples.json").read_text())
    assert summary["log_likelihood_variance"] is None and samples["log_likelihood"][0] is None
    assert strict_load(r.stdout)["log_likelihood_variance"] is None
    warnings = [line for line in r.stderr.splitlines() if "non-finite" in line]
    assert any("summary.json" in w and "log_likelihood_variance=nan" in w for w in warnings), r.stderr
    assert any("samples.json" in w and "log_likelihood[0]=-inf" in w for w in warnings), r.stderr


# --------------------------------------------------------------------------- the experiment store
def nan_unit(seed: int, threshold: float) -> dict:
    CALLS.append(seed)
    return {"seed": seed, "sd": NAN, "values": np.array([1.0, np.inf]), "t": torch.tensor(-INF)}


def _summarise(scale, results, out_dir):
    return Section(markdown="nan toy", data={"sd": [r["sd"] for r in results.values()], "thesis": NAN},
                   summary_rows=[{"quantity": "runs", "ours": len(results), "thesis": None}])


@pytest.fixture
def nan_experiment():
    e = Experiment(name="nan-toy", chapter="ch2", title="non-finite results",
                   units=lambda scale: [Unit(f"seed={s}", nan_unit, {"seed": s, "threshold": NAN}) for s in range(2)],
                   summarise=_summarise)
    registry.register(e)
    yield e
    registry._REGISTRY.pop("nan-toy", None)


def test_reproduce_writes_strict_json_and_reuses_it(tmp_path, capsys, nan_experiment):
    from ignota.experiments.runner import reproduce

    CALLS.clear()
    reproduce("nan-toy", "quick", tmp_path / "out", workers=1, progress=False)
    files = sorted((tmp_path / "out").rglob("*.json"))
    assert len(files) >= 4  # two units, data.json, manifest.json
    for f in files:
        strict_load(f.read_text())
    unit = strict_load((tmp_path / "out" / "results" / "quick" / "nan-toy" / "seed=0.json").read_text())
    assert unit["result"] == {"seed": 0, "sd": None, "values": [1.0, None], "t": None}
    assert unit["kwargs"] == {"seed": 0, "threshold": None}
    data = strict_load((tmp_path / "out" / "nan-toy" / "data.json").read_text())
    assert data["data"] == {"sd": [None, None], "thesis": None}
    err = capsys.readouterr().err
    assert "seed=0.json" in err and "result.sd=nan" in err and "kwargs.threshold=nan" in err
    assert "data.json" in err and "data.thesis=nan" in err
    assert CALLS == [0, 1]
    reproduce("nan-toy", "quick", tmp_path / "out", workers=1, progress=False)
    assert CALLS == [0, 1]  # a stored result whose arguments held NaN is reused, not recomputed
