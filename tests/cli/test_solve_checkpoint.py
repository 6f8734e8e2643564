"""``ignota solve --method exact --checkpoint``: a run stopped by its time limit, run again, ends
with the JSON and the .alpha file of an uninterrupted run (subprocess, as a user would)."""

from __future__ import annotations

import json

import pytest

from ._run import assert_user_error, ignota, in_process

KEYS = ("lower", "upper", "epochs", "residual", "value", "alpha_vectors", "converged", "stopped_by")


@pytest.mark.slow
def test_resumed_equals_uninterrupted(tmp_path):
    base = ("solve", "tiger", "--method", "exact", "--horizon", "60", "--json", "--quiet")
    # all three in subprocesses: a world built in this (float64-default) test process can differ in its last bits
    whole = json.loads(ignota(*base, "--checkpoint", tmp_path / "a.npz", "--out", tmp_path / "a.alpha").stdout)
    first = ignota(*base, "--checkpoint", tmp_path / "b.npz", "--time-limit", "0.05")
    assert first.returncode == 0, first.stderr
    stopped = json.loads(first.stdout)
    assert stopped["epochs"] < 60 and stopped["stopped_by"] == "time limit" and stopped["checkpoint"] == str(tmp_path / "b.npz")
    again = ignota(*base, "--checkpoint", tmp_path / "b.npz", "--out", tmp_path / "b.alpha")
    assert again.returncode == 0, again.stderr
    resumed = json.loads(again.stdout)
    assert {k: resumed[k] for k in KEYS} == {k: whole[k] for k in KEYS}
    assert (tmp_path / "a.alpha").read_text() == (tmp_path / "b.alpha").read_text()
    # (the same values as without a checkpoint: tests/policies/test_exact_checkpoint.py)


def test_user_errors(tmp_path, capsys):
    assert_user_error(in_process(capsys, "solve", "tiger", "--method", "value-iteration", "--checkpoint",
                                 tmp_path / "c.npz"), "--checkpoint applies to --method exact and hsvi")
    in_process(capsys, "solve", "tiger", "--method", "exact", "--horizon", "2", "--checkpoint", tmp_path / "c.npz")
    assert_user_error(in_process(capsys, "solve", "tiger", "--method", "exact", "--horizon", "3", "--checkpoint",
                                 tmp_path / "c.npz"), "another model or other settings")
