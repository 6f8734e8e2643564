"""``ignota map`` end to end (subprocess): JSON keys of the contract, figures and samples under
--out, the JSON data-set format, and one-line user errors."""

from __future__ import annotations

import json

from ._run import assert_user_error, ignota, in_process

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
    for name in ("best_map.png", "places.png", "log_likelihood.png", "samples.json", "summary.json",
                 "best_map.graphml"):
        assert (tmp_path / "o" / name).stat().st_size > 0
    import networkx as nx

    graph = nx.read_graphml(tmp_path / "o" / "best_map.graphml")
    assert graph.number_of_nodes() == out["best_num_places"] == len(set(out["best_places"]))
    assert sum(d["observations"] for _, d in graph.nodes(data=True)) == 39
    assert out["distinct_assignments"] >= out["distinct_samples"]
    samples = json.loads((tmp_path / "o" / "samples.json").read_text())
    assert len(samples["assignment"]) == 30 and len(samples["assignment"][0]) == 39
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["best_places"] == out["best_places"]  # (determinism: tests/experiments/test_topological_maps.py)
    assert out["matcher"] is None and out["laser_scale"] is None and out["odometry_prior"] is None  # no robot log


def test_json_dataset_without_truth_gives_null_ari(tmp_path):
    path = tmp_path / "walk.json"
    path.write_text(json.dumps({"obstacle": [[1, 0], [0, 1], [1, 0], [0, 1], [1, 0]],
                                "odometry": [[0, 0], [5, 0], [0, 0.2], [5.1, 0], [0.1, 0]]}))
    r = ignota("map", path, "--model", "ptm", "--iterations", "20", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["best_adjusted_rand_index"] is None and len(out["best_places"]) == 5


def test_user_errors(tmp_path, capsys):
    assert_user_error(ignota("map", "nowhere", "--model", "itm"), "unknown data set")
    assert_user_error(in_process(capsys, "map", str(tmp_path / "missing.log.gz"), "--model", "itm"), "no such file")
    assert_user_error(ignota("map", "two-squares", "--model", "itm", "--iterations", "0"), "--iterations")
    bad = tmp_path / "bad.json"
    bad.write_text('{"odometry": [[0, 0], [1]]}')
    assert_user_error(ignota("map", bad, "--model", "itm"), "bad.json")


KNOBS = ("--laser-scale", "--matcher", "--places", "--place-radius", "--place-separation", "--walk", "--chains",
         "--device", "--progress", "--split-merge", "--odometry-gate", "--odometry-prior", "--threads")


def test_help_lists_every_knob():
    r = ignota("map", "--help")
    assert r.returncode == 0
    for knob in KNOBS:
        assert knob in r.stdout, knob


def test_odometry_prior_choices_are_the_library_priors():
    # the parser spells the choices out (experiments are imported only when a command runs):
    # they must stay the priors odometry_sensor knows, and each default one of them
    import argparse

    from ignota.commands import map as map_command
    from ignota.experiments.topological_maps import ODOMETRY_PRIORS, default_odometry_prior

    parser = argparse.ArgumentParser()
    map_command.register(parser.add_subparsers())
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices["map"]
    choices = next(a.choices for a in sub._actions if "--odometry-prior" in a.option_strings)
    assert tuple(choices) == ODOMETRY_PRIORS
    assert {default_odometry_prior("simulated"), default_odometry_prior("log")} <= set(ODOMETRY_PRIORS)


def test_chains_report_r_hat_and_effective_samples():
    r = ignota("map", "two-squares", "--model", "ptm", "--iterations", "20", "--chains", "3", "--split-merge", "2",
               "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in KEYS:
        assert key in out
    assert out["chains"] == 3 and sum(out["places_histogram"].values()) == 60
    for key in ("r_hat", "effective_samples"):
        assert set(out[key]) == {"log_joint", "num_places"}
    assert out["effective_samples"]["log_joint"] > 0 and out["r_hat"]["log_joint"] > 0.5


def test_robot_log_knobs_and_one_cache(tmp_path, monkeypatch):
    """Every robot knob reaches the data set and the matcher: three places of the ACES log, its
    own visits, the batched correlative matcher with a progress bar on a cold cache; the second
    run reads the matrix from the cache (no bar), the same one the API's match_errors uses."""
    from tests.conftest import ROBOT_DIR, require_shared

    require_shared(ROBOT_DIR)
    monkeypatch.setenv("IGNOTA_CACHE", str(tmp_path))
    args = ("map", "austin", "--model", "itm", "--iterations", "20", "--places", "3", "--walk", "log",
            "--place-radius", "1.4", "--place-separation", "7", "--matcher", "correlative", "--laser-scale", "0.2",
            "--device", "cpu", "--json")
    r = ignota(*args, "--progress")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["true_places"] == 3 and out["observations"] == len(out["best_places"]) >= 3
    assert "correlative matches" in r.stderr
    cached = list((tmp_path / "scan_matching").glob("match-correlative-*.npz"))
    assert len(cached) == 1
    again = ignota(*args)
    assert again.returncode == 0 and "matches" not in again.stderr
    assert json.loads(again.stdout)["best_places"] == out["best_places"]
    assert list((tmp_path / "scan_matching").glob("*.npz")) == cached
    extent = ignota(*args, "--odometry-prior", "extent")  # another odometry model, the same matrix
    assert extent.returncode == 0, extent.stderr
    assert list((tmp_path / "scan_matching").glob("*.npz")) == cached
    drift = ignota(*args, "--odometry-prior", "drift")  # the walk's own drift: the same matrix too
    assert drift.returncode == 0, drift.stderr
    assert json.loads(drift.stdout)["observations"] == out["observations"]
    assert list((tmp_path / "scan_matching").glob("*.npz")) == cached
    gated = ignota(*args, "--odometry-gate", "3")  # the candidate filter: its own cache entry
    assert gated.returncode == 0, gated.stderr
    assert len(list((tmp_path / "scan_matching").glob("*.npz"))) == 2


def test_knob_errors(capsys):
    """One subprocess (the real entry point), the rest in this process (same code path, no new
    interpreter each)."""
    base = ("map", "two-squares", "--model", "itm")
    assert_user_error(ignota(*base, "--place-separation", "2"), "--place-separation", "twice")
    assert_user_error(in_process(capsys, *base, "--chains", "0"), "--chains")
    assert_user_error(in_process(capsys, *base, "--split-merge", "-1"), "--split-merge")
    assert_user_error(in_process(capsys, *base, "--places", "0"), "--places")
    assert_user_error(in_process(capsys, *base, "--place-radius", "-1"), "--place-radius")
    assert_user_error(in_process(capsys, *base, "--laser-scale", "wide"), "--laser-scale")
    assert_user_error(in_process(capsys, *base, "--laser-scale", "-0.5"), "--laser-scale")
    assert_user_error(in_process(capsys, *base, "--device", "nonsense"), "--device")
    assert_user_error(in_process(capsys, *base, "--odometry-gate", "0"), "--odometry-gate")
    assert_user_error(in_process(capsys, *base, "--threads", "0"), "--threads")


def test_blocked_move_on_the_command_line(capsys):
    """``--blocked`` / ``--block-length``: listed in --help, a run with them keeps every key,
    and bad values are one-line errors."""
    assert "--blocked" in ignota("map", "--help").stdout
    r = ignota("map", "two-squares", "--model", "itm", "--iterations", "20", "--blocked", "1", "--block-length", "5",
               "--split-merge", "2", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in KEYS + ("chains", "r_hat", "effective_samples"):
        assert key in out
    assert sum(out["places_histogram"].values()) == 20
    base = ("map", "two-squares", "--model", "ptm")
    assert_user_error(in_process(capsys, *base, "--blocked", "-1"), "--blocked")
    assert_user_error(in_process(capsys, *base, "--block-length", "0"), "--block-length")


def test_split_merge_default_is_40_for_the_exact_itm_and_0_for_the_thesis_urn():
    """The documented ``--split-merge`` default: 40 moves per sweep for the ITM with the exact
    network (the same draws as ``--split-merge 40``, not those of ``0``), none for the thesis' urn."""
    def run(*extra):
        r = ignota("map", "two-squares", "--model", "itm", "--iterations", "30", "--json", *extra)
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        out.pop("seconds")
        return out

    default = run()
    assert default == run("--split-merge", "40")
    assert default != run("--split-merge", "0")
    assert run("--edge-model", "thesis") == run("--edge-model", "thesis", "--split-merge", "0")


def test_default_odometry_prior_follows_the_walk(tmp_path, monkeypatch):
    """Without --odometry-prior, the simulated walk (places seen about three times) gets
    "neighbours" and the log's own visits (places mostly seen once) get "extent": each default
    run prints what the explicit prior prints, and the two priors give different maps' log joints."""
    from tests.conftest import ROBOT_DIR, require_shared

    require_shared(ROBOT_DIR)
    monkeypatch.setenv("IGNOTA_CACHE", str(tmp_path))
    for walk, default, other in (("log", "extent", "neighbours"), ("simulated", "neighbours", "extent")):
        args = ("map", "austin", "--model", "itm", "--iterations", "30", "--walk", walk, "--json")
        runs = {}
        for prior in (None, default, other):
            r = ignota(*args, *(() if prior is None else ("--odometry-prior", prior)))
            assert r.returncode == 0, r.stderr
            runs[prior] = json.loads(r.stdout)
        assert runs[None]["best_log_joint"] == runs[default]["best_log_joint"], walk
        assert runs[None]["best_places"] == runs[default]["best_places"], walk
        assert runs[other]["best_log_joint"] != runs[default]["best_log_joint"], walk
        assert [runs[p]["odometry_prior"] for p in (None, default, other)] == [default, default, other]
        assert runs[None]["matcher"] == "correlative" and runs[None]["laser_scale"] == "mean"
