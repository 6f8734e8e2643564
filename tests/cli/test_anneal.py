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


def test_anneal_out_writes_a_controller_that_simulate_reads(tmp_path, capsys):
    from ignota.policies.policy_files import read_fsc

    out = tmp_path / "best.json"
    result = in_process(capsys, "anneal", "load-unload", "--population", 4, "--proposals", 30, "--episodes", 3,
                        "--cooling", 0.3, "--max-iterations", 3, "--max-steps", 100, "--seed", 2, "--json", "--quiet",
                        "--out", out)
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert doc["policy_file"] == str(out) and doc["task"] == "goal" and doc["engine"] == "fast"
    assert doc["best_exact_value_method"] == "linear solve"
    fsc = read_fsc(out)
    assert fsc.num_states == doc["states"] and not fsc.is_deterministic()  # stochastic weights kept
    assert doc["policy_graph_file"] is None
    episodes = tmp_path / "episodes.jsonl"
    sim = ignota("simulate", "load-unload", "--episodes", 5, "--policy", out, "--max-steps", 100, "--out", episodes)
    assert sim.returncode == 0, sim.stderr
    assert len(episodes.read_text().splitlines()) == 5


def test_anneal_out_adds_a_policy_graph_when_deterministic(tmp_path, capsys):
    # temperature 1e-9 and 60 perturbations of weights 1: the controller stays stochastic, so
    # build the deterministic case directly through the writer the command uses
    from ignota.commands.anneal import _write_policy
    from ignota.policies.fsc import FSC

    fsc = FSC(torch.tensor([[50.0, -50.0]]), torch.zeros(1, 3, 1))
    path, pg = _write_policy(fsc, str(tmp_path / "det.json"), {})
    assert pg == str(tmp_path / "det.pg") and (tmp_path / "det.pg").read_text().split() == ["0", "0", "0", "0", "0"]


def test_anneal_gym_source_through_the_general_path(capsys):
    args = ("anneal", "gym:FrozenLake-v1", "--population", 3, "--proposals", 4, "--episodes", 2, "--cooling", 0.3,
            "--max-iterations", 1, "--max-steps", 30, "--json", "--quiet")
    result = ignota(*args)
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert doc["engine"] == "general" and doc["task"] == "environment"
    assert doc["best_exact_value"] is None and doc["best_exact_value_truncated"] is None
    assert 0.0 <= doc["best_estimated_return"] <= 1.0 and doc["env_steps"] > 0
    tiger = json.loads(in_process(capsys, "anneal", "gym:ignota/Tiger-v0", *QUICK, "--max-iterations", 1,
                                  "--max-steps", 20, "--json", "--quiet").stdout)
    assert tiger["engine"] == "fast" and tiger["task"] == "discounted" and isinstance(tiger["best_exact_value"], float)


@pytest.mark.parametrize("args, part", [
    (("gym:NoSuchEnv-v9",), "gym:NoSuchEnv-v9"),
    (("gym:CartPole-v1",), "Discrete"),
    (("tiger", "--acceptance", "printed", "--discount", "1.5"), "--discount"),
])
def test_anneal_new_user_errors(args, part, capsys):
    assert_user_error(in_process(capsys, "anneal", *args, *QUICK, "--max-iterations", 1), part)


def test_anneal_out_is_checked_before_the_run(tmp_path, capsys):
    assert_user_error(in_process(capsys, "anneal", "tiger", *QUICK, "--out", tmp_path), "it is a directory")


def test_anneal_help_explains_both_exact_values():
    text = " ".join(ignota("anneal", "--help").stdout.split())
    assert "best_exact_value_truncated is the value of episodes cut at --max-steps" in text
    assert "printed" in text and "gym:ID" in text
