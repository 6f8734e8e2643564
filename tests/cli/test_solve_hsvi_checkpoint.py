"""``ignota solve --method hsvi --checkpoint``: a run with a trial budget, rerun with a larger one,
ends with the bounds of a fresh run with the larger budget; another model's checkpoint is refused."""

from __future__ import annotations

import json

from ._run import assert_user_error, ignota, in_process

KEYS = ("lower", "upper", "trials", "alpha_vectors", "upper_points", "converged")


def _solve(capsys, *extra):
    result = in_process(capsys, "solve", "tiger", "--method", "hsvi", "--gap", "1e-9", "--json", "--quiet", *extra)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_resumed_run_matches_a_fresh_run(tmp_path, capsys):
    whole = _solve(capsys, "--max-trials", 20)
    first = _solve(capsys, "--max-trials", 10, "--checkpoint", tmp_path / "h.npz")
    assert first["trials"] == 10 and first["checkpoint"] == str(tmp_path / "h.npz")
    resumed = _solve(capsys, "--max-trials", 20, "--checkpoint", tmp_path / "h.npz", "--out", tmp_path / "b.alpha")
    _solve(capsys, "--max-trials", 20, "--out", tmp_path / "a.alpha")
    assert {k: resumed[k] for k in KEYS} == {k: whole[k] for k in KEYS}
    assert (first["lower"], first["upper"]) != (whole["lower"], whole["upper"])
    assert (tmp_path / "a.alpha").read_text() == (tmp_path / "b.alpha").read_text()


def test_another_models_checkpoint_is_refused(tmp_path, capsys):
    _solve(capsys, "--max-trials", 2, "--checkpoint", tmp_path / "h.npz")
    assert_user_error(ignota("solve", "tiger", "--method", "hsvi", "--gap", "0.5", "--max-trials", 2,
                             "--checkpoint", tmp_path / "h.npz"), "other settings")
    assert_user_error(in_process(capsys, "solve", "grid-4x3", "--method", "hsvi", "--max-trials", 2,
                                 "--checkpoint", tmp_path / "h.npz"), "another model")
