"""``ignota anneal``: the JSON contract, reproducibility from the seed, progress lines, user errors."""

from __future__ import annotations

import json

import pytest
import torch

from ._run import assert_user_error, ignota, in_process

QUICK = ("--population", 4, "--proposals", 20, "--episodes", 3, "--cooling", 0.3)


def test_anneal_json_contract_end_to_end():
    result = ignota("anneal", "tiger", *QUICK, "--seed", 4, "--json", "--max-steps", 50)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    for key in ("best_estimated_return", "best_exact_value", "mean_estimated_return", "env_steps", "seconds", "states"):
        assert key in out, key
    assert out["env_steps"] > 0 and 1 <= out["states"] <= 5
    assert out["best_estimated_return"] >= out["mean_estimated_return"]
    assert "temp" in result.stderr and "best" in result.stderr  # progress lines
    again = json.loads(ignota("anneal", "tiger", *QUICK, "--seed", 4, "--json", "--max-steps", 50, "--quiet").stdout)
    assert again["estimated_returns"] == out["estimated_returns"] and again["env_steps"] == out["env_steps"]


def test_anneal_pomdp_file_and_checkpoint(tmp_path, pomdp_dir):
    path = pomdp_dir / "tiger.95.POMDP"
    if not path.exists():
        pytest.skip(f"{path} absent")
    ckpt = tmp_path / "run.pt"
    result = ignota("anneal", path, *QUICK, "--max-iterations", 2, "--max-steps", 20, "--checkpoint", ckpt, "--json", "--quiet")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["iterations"] == 2 and out["stopped"] == "max_iterations" and ckpt.exists()
    assert isinstance(out["best_exact_value"], float)
    state = torch.load(ckpt, weights_only=False)
    assert state["iteration"] == 2


@pytest.mark.parametrize("args, part", [
    (("nowhere-world",), "nowhere-world"),
    (("tiger", "--cloning", "0.8", "--jumping", "0.5"), "exceeds 1"),
    (("tiger", "--cooling", "1.5"), "cooling"),
    (("tiger", "--max-states", "0"), "--max-states"),
])
def test_anneal_user_errors(args, part, capsys):
    assert_user_error(in_process(capsys, "anneal", *args), part)


def test_anneal_user_error_end_to_end():
    assert_user_error(ignota("anneal", "tiger", "--episodes", "0"), "episodes")


def test_anneal_reestimate_option(capsys):
    base = ("anneal", "tiger", *QUICK, "--max-iterations", 1, "--max-steps", 20, "--seed", 1, "--json", "--quiet")
    kept = in_process(capsys, *base)
    fresh = in_process(capsys, *base, "--reestimate")
    assert kept.returncode == 0 and fresh.returncode == 0, (kept.stderr, fresh.stderr)
    kept, fresh = json.loads(kept.stdout), json.loads(fresh.stdout)
    assert kept["config"]["reestimate"] is False and fresh["config"]["reestimate"] is True
    assert fresh["env_steps"] > 1.5 * kept["env_steps"]  # the incumbent's episodes too
