"""``ignota map`` end to end (subprocess): JSON keys of the contract, figures and samples under
--out, the JSON data-set format, and one-line user errors."""

from __future__ import annotations

import json

from ._run import assert_user_error, ignota

KEYS = ("distinct_samples", "log_likelihood_variance", "places_histogram", "best_places",
        "best_adjusted_rand_index", "seconds")


def test_two_squares_json_and_out(tmp_path):
    r = ignota("map", "two-squares", "--model", "itm", "--iterations", "30", "--seed", "1", "--json", "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in KEYS:
        assert key in out
    assert sum(out["places_histogram"].values()) == 30 and 1 <= out["distinct_samples"] <= 30
    assert len(out["best_places"]) == 39 and -1.0 <= out["best_adjusted_rand_index"] <= 1.0
    for name in ("best_map.png", "places.png", "log_likelihood.png", "samples.json", "summary.json"):
        assert (tmp_path / "o" / name).stat().st_size > 0
    samples = json.loads((tmp_path / "o" / "samples.json").read_text())
    assert len(samples["assignment"]) == 30 and len(samples["assignment"][0]) == 39
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["best_places"] == out["best_places"]  # (determinism: tests/experiments/test_topological_maps.py)


def test_json_dataset_without_truth_gives_null_ari(tmp_path):
    path = tmp_path / "walk.json"
    path.write_text(json.dumps({"obstacle": [[1, 0], [0, 1], [1, 0], [0, 1], [1, 0]],
                                "odometry": [[0, 0], [5, 0], [0, 0.2], [5.1, 0], [0.1, 0]]}))
    r = ignota("map", path, "--model", "ptm", "--iterations", "20", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["best_adjusted_rand_index"] is None and len(out["best_places"]) == 5


def test_user_errors(tmp_path):
    assert_user_error(ignota("map", "nowhere", "--model", "itm"), "unknown data set")
    assert_user_error(ignota("map", "two-squares", "--model", "itm", "--iterations", "0"), "--iterations")
    bad = tmp_path / "bad.json"
    bad.write_text('{"odometry": [[0, 0], [1]]}')
    assert_user_error(ignota("map", bad, "--model", "itm"), "bad.json")
