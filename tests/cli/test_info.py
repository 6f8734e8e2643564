"""``ignota info SOURCE [--json]`` on a world and on a shared file; user errors."""

from __future__ import annotations

import json

from ._run import assert_user_error, ignota, in_process

MALFORMED = "discount: 0.9\nvalues: reward\nstates: a b\nactions: 1\nobservations: 1\n\nT: 0 : a : c 1.0\n"


def test_info_json_on_a_world():
    result = ignota("info", "tiger", "--json")  # end to end, in a subprocess
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    summary = json.loads(lines[0])
    assert (summary["states"], summary["actions"], summary["observations"]) == (2, 3, 2)
    assert isinstance(summary["states"], int) and summary["discount"] == 0.95


def test_info_on_a_malformed_file_names_file_and_line(tmp_path, capsys):
    path = tmp_path / "bad.POMDP"
    path.write_text(MALFORMED)
    assert_user_error(ignota("info", path), f"ignota info: error: {path}:7:12:", "unknown state 'c'")
    path.write_text("discount: 0.9\nstates: 2\nactions: 1\nobservations: 1\nT: 0\n0.5 0.5\n0.5 0.4\nO: 0 uniform\n")
    assert_user_error(in_process(capsys, "info", path), f"{path}:5:1:", "T[a=0, s=1, :] sums to 0.9")


def test_info_on_a_shared_file(pomdp_dir, capsys):
    path = pomdp_dir / "hallway.pomdp"
    summary = json.loads(in_process(capsys, "info", path, "--json").stdout)
    assert (summary["states"], summary["actions"], summary["observations"]) == (60, 5, 21)
    assert summary["discount"] == 0.95 and summary["name"] == "hallway"
    assert summary["reward_depends_on_outcome"] is True
    text = in_process(capsys, "info", path)
    assert text.returncode == 0 and text.stdout.startswith("hallway: 60 states, 5 actions, 21 observations")


def test_info_on_a_bad_source(tmp_path, capsys):
    assert_user_error(in_process(capsys, "info", "no-such-world"), "ignota info: error:", "'no-such-world'", "tiger")
    assert_user_error(in_process(capsys, "info", tmp_path), "is a directory")


def test_info_and_solve_read_pomdpx(pomdp_dir, capsys):
    """SARSOP's POMDPX files (issue 14, part 4); one too large for a dense model is one line."""
    summary = json.loads(in_process(capsys, "info", pomdp_dir / "Tiger.pomdpx", "--json").stdout)
    assert (summary["states"], summary["actions"], summary["observations"]) == (2, 3, 2)
    assert summary["name"] == "Tiger" and summary["discount"] == 0.95
    solved = json.loads(in_process(capsys, "solve", pomdp_dir / "Tiger.pomdpx", "--method", "exact",
                                   "--epsilon", "1e-4", "--json").stdout)
    assert solved["lower"] <= 19.371368 <= solved["upper"]
    assert_user_error(ignota("info", pomdp_dir / "RockSample_7_8.pomdpx", "--max-memory", "1M"),
                      "ignota info: error:", "states=12800, actions=13", "over the memory limit")


def test_info_on_rock_sample_reads_the_sparse_model(pomdp_dir):
    """RockSample[7,8]: 12,800 states, read sparse (its dense transition would be 17 GB)."""
    result = ignota("info", pomdp_dir / "RockSample_7_8.pomdpx", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert (summary["states"], summary["actions"], summary["observations"]) == (12800, 13, 2)
    assert summary["sparse"] is True and summary["transition_density"] == 1 / 12800
