"""``ignota learn --checkpoint``: a run stopped at its iteration limit and run again with a larger
one prints what one uninterrupted run prints (subprocess, as a user would)."""

from __future__ import annotations

import json

import pytest

from ._run import assert_user_error, ignota, in_process

KEYS = ("trace", "iterations", "converged", "log_likelihood", "reward_function", "lower_bound", "restarts")


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    from ignota.cli import main

    path = tmp_path_factory.mktemp("learn_checkpoint") / "ep.jsonl"
    assert main(["simulate", "tiger", "--episodes", "8", "--max-steps", "8", "--seed", "3", "--out", str(path)]) == 0
    return path


@pytest.mark.slow  # three learner subprocesses; tests/inference/test_resumable.py covers the library fast
def test_stopped_and_resumed_prints_the_uninterrupted_run(episodes, tmp_path):
    base = ("learn", episodes, "--states", 2, "--method", "vbem", "--observations", "per-action", "--json")
    whole = ignota(*base, "--iterations", 12)
    assert whole.returncode == 0, whole.stderr
    first = ignota(*base, "--iterations", 5, "--checkpoint", tmp_path / "c.npz")
    assert first.returncode == 0, first.stderr
    assert json.loads(first.stdout)["iterations"] == 5
    again = ignota(*base, "--iterations", 12, "--checkpoint", tmp_path / "c.npz")
    assert again.returncode == 0, again.stderr
    a, b = json.loads(whole.stdout), json.loads(again.stdout)
    assert {k: b[k] for k in KEYS} == {k: a[k] for k in KEYS} and b["checkpoint"] == str(tmp_path / "c.npz")


def test_user_errors(episodes, tmp_path, capsys):
    base = ("learn", episodes, "--states", 2, "--method", "baum-welch", "--checkpoint", tmp_path / "c.npz")
    assert_user_error(in_process(capsys, *base, "--observations", "shared", "--restarts", 2), "--restarts 1")
    assert in_process(capsys, *base, "--observations", "shared", "--iterations", 2).returncode == 0
    assert_user_error(in_process(capsys, *base, "--observations", "shared", "--seed", 4), "other data or settings")


def test_auto_observations_resume_each_model_to_the_uninterrupted_run(episodes, tmp_path, capsys):
    """--observations auto fits both observation models; with --checkpoint each model's run has its
    own file (FILE.shared.npz, FILE.per-action.npz), and a run stopped at 4 iterations and run again
    to 10 prints what one uninterrupted 10-iteration run prints, choice included."""
    base = ("learn", episodes, "--states", 2, "--method", "baum-welch", "--json", "--tolerance", 0)
    whole = json.loads(in_process(capsys, *base, "--iterations", 10).stdout)
    ckpt = tmp_path / "c.npz"
    first = json.loads(in_process(capsys, *base, "--iterations", 4, "--checkpoint", ckpt).stdout)
    assert first["iterations"] == 4
    assert (tmp_path / "c.shared.npz").exists() and (tmp_path / "c.per-action.npz").exists()
    again = json.loads(in_process(capsys, *base, "--iterations", 10, "--checkpoint", ckpt).stdout)
    keys = ("trace", "iterations", "log_likelihood", "observation_model", "observation_model_choice")
    assert {k: again[k] for k in keys} == {k: whole[k] for k in keys}
