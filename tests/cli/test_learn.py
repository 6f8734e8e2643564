"""``ignota learn``: end to end on ``ignota simulate`` output; JSON contract; user errors."""

from __future__ import annotations

import json

import pytest

from ._run import assert_user_error, ignota, in_process


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    path = tmp_path_factory.mktemp("learn") / "tiger.jsonl"
    result = ignota("simulate", "tiger", "--episodes", 20, "--seed", 1, "--max-steps", 15, "--out", path)
    assert result.returncode == 0, result.stderr
    return path


@pytest.mark.parametrize("method", ["baum-welch", "vbem"])
def test_learn_end_to_end(episodes, tmp_path, method):
    out = tmp_path / "model.POMDP"
    result = ignota("learn", episodes, "--states", 2, "--method", method, "--iterations", 30, "--seed", 4,
                    "--observations", "per-action", "--json", "--out", out)
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    for key in ("trace", "log_likelihood", "iterations", "seconds"):
        assert key in info
    assert 1 <= info["iterations"] == len(info["trace"]) <= 30
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(info["trace"], info["trace"][1:]))
    assert info["log_likelihood"] < 0 and info["actions"] == 3 and info["observations"] == 2
    assert len(info["reward_function"]) == 3 and len(info["reward_function"][0]) == 2
    from ignota.models.pomdp_file import read_pomdp

    model = read_pomdp(out)
    assert (model.num_states, model.num_actions, model.num_observations) == (2, 3, 2)
    assert model.discount == 0.95


def test_learn_is_reproducible_and_reads_hmm_data(tmp_path, capsys):
    path = tmp_path / "hmm.jsonl"
    path.write_text("".join(json.dumps({"observations": [i % 3, (i * 7) % 3, 1, 0, 2]}) + "\n" for i in range(8)))
    args = ("learn", path, "--states", 3, "--method", "vbem", "--iterations", 20, "--seed", 2, "--json")
    first = in_process(capsys, *args)
    assert first.returncode == 0, first.stderr
    second = in_process(capsys, *args)
    a, b = json.loads(first.stdout), json.loads(second.stdout)
    assert a["trace"] == b["trace"] and a["actions"] == 1 and a["reward_function"] is None
    # a fresh interpreter (torch's default dtype float32 there, float64 in these tests) gives
    # the same numbers: the command computes in float64 regardless
    sub = json.loads(ignota(*args).stdout)
    assert sub["trace"] == pytest.approx(a["trace"], rel=1e-12, abs=0)
    text = in_process(capsys, "learn", path, "--states", 2, "--method", "baum-welch", "--restarts", 2)
    assert text.returncode == 0 and "log-likelihood" in text.stdout


def test_learn_user_errors(episodes, tmp_path, capsys):
    assert_user_error(ignota("learn", tmp_path / "missing.jsonl", "--states", 2, "--method", "vbem"), "missing.jsonl")
    assert_user_error(in_process(capsys, "learn", episodes, "--states", 0, "--method", "vbem"), "--states")
    assert_user_error(in_process(capsys, "learn", episodes, "--states", 2, "--method", "vbem", "--prior-count", 0),
                      "--prior-count")
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"observations": [0, 1], "actions": [0, 0]}\n')
    assert_user_error(in_process(capsys, "learn", bad, "--states", 2, "--method", "baum-welch"), "bad.jsonl", "episode 1")
    assert_user_error(in_process(capsys, "learn", episodes, "--states", 2, "--method", "vbem", "--out", tmp_path),
                      "directory")


def test_learn_auto_observation_model_decode_and_rewards(episodes, tmp_path, capsys):
    """The default --observations auto fits both models on Tiger and keeps per-action (the
    shared model cannot tell listening from opening); --decode gives each episode's Viterbi
    path; --rewards observation learns the reward as a further observation; --restarts for VBEM
    runs in the library (each start's F reported)."""
    result = ignota("learn", episodes, "--states", 2, "--method", "vbem", "--iterations", 40, "--seed", 4,
                    "--decode", "--rewards", "observation", "--restarts", 2, "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["observation_model"] == "per-action"
    choice = info["observation_model_choice"]
    assert choice["criterion"] == "lower_bound" and choice["per-action"] > choice["shared"]
    assert info["lower_bound"] == choice["per-action"] == max(info["restarts"]) and len(info["restarts"]) == 2
    assert info["rewards"] == "observation" and len(info["reward_function"]) == 3
    lengths = [len(json.loads(line)["observations"]) for line in episodes.read_text().splitlines() if line.strip()]
    assert [len(p) for p in info["decoded"]] == lengths
    assert {s for p in info["decoded"] for s in p} <= {0, 1}
    # an explicit choice keeps its meaning; Baum-Welch's criterion is BIC
    shared = in_process(capsys, "learn", episodes, "--states", 2, "--method", "baum-welch", "--iterations", 5,
                    "--observations", "shared", "--rewards", "none", "--json")
    info = json.loads(shared.stdout)
    assert info["observation_model"] == "shared" and info["observation_model_choice"] is None
    assert info["reward_function"] is None and info["rewards"] == "none" and "decoded" not in info
    bw = json.loads(in_process(capsys, "learn", episodes, "--states", 2, "--method", "baum-welch", "--iterations", 5,
                               "--json").stdout)
    assert bw["observation_model_choice"]["criterion"] == "bic"
    assert bw["observation_model"] == max(("shared", "per-action"), key=lambda k: bw["observation_model_choice"][k])


def test_learn_new_options_user_errors(tmp_path, capsys):
    path = tmp_path / "hmm.jsonl"
    path.write_text("".join(json.dumps({"observations": [i % 3, 1, 0, 2]}) + "\n" for i in range(4)))
    assert_user_error(in_process(capsys, "learn", path, "--states", 2, "--method", "vbem", "--rewards", "observation"),
                      "--rewards observation", "no")
    ok = in_process(capsys, "learn", path, "--states", 2, "--method", "vbem", "--iterations", 3, "--json")
    assert ok.returncode == 0 and json.loads(ok.stdout)["observation_model"] == "shared"  # one action: shared


@pytest.mark.slow
def test_learn_plan_and_act_from_the_command_line(tmp_path, capsys):
    """simulate (random) -> learn (rewards as observations) -> solve (HSVI to a gap within a trial budget, not a time)
    -> simulate with the learned policy, beliefs tracked in the learned model, acting in the true
    Tiger: its mean discounted return is within three standard errors (of both means, 2000
    evaluation episodes each) of the true model's policy. Fixed seeds throughout."""
    import math

    def run(*args):
        result = in_process(capsys, *args)
        assert result.returncode == 0, result.stderr
        return result

    def returns(path, discount=0.95):
        values = [sum(r * discount ** t for t, r in enumerate(json.loads(line)["rewards"]))
                  for line in path.read_text().splitlines() if line.strip()]
        mean = sum(values) / len(values)
        sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
        return mean, sd / math.sqrt(len(values)), len(values)

    data, learned, alpha, true_alpha = (tmp_path / n for n in ("random.jsonl", "learned.POMDP", "learned.alpha",
                                                               "true.alpha"))
    run("simulate", "tiger", "--episodes", 200, "--seed", 1, "--max-steps", 15, "--out", data)
    info = json.loads(run("learn", data, "--states", 2, "--method", "baum-welch", "--observations", "per-action",
                          "--rewards", "observation", "--restarts", 3, "--iterations", 200, "--seed", 2,
                          "--out", learned, "--json").stdout)
    assert info["rewards"] == "observation"
    run("solve", learned, "--gap", 0.05, "--max-trials", 5000, "--out", alpha, "--quiet", "--json")
    run("solve", "tiger", "--gap", 0.05, "--max-trials", 5000, "--out", true_alpha, "--quiet", "--json")
    ours, truth = tmp_path / "learned_eval.jsonl", tmp_path / "true_eval.jsonl"
    run("simulate", "tiger", "--policy", alpha, "--belief-model", learned, "--episodes", 2000, "--max-steps", 60,
        "--seed", 5, "--out", ours)
    run("simulate", "tiger", "--policy", true_alpha, "--episodes", 2000, "--max-steps", 60, "--seed", 6,
        "--out", truth)
    (m1, se1, n1), (m2, se2, n2) = returns(ours), returns(truth)
    assert n1 == n2 == 2000
    assert abs(m1 - m2) < 3 * math.sqrt(se1 ** 2 + se2 ** 2), (m1, se1, m2, se2)
    assert m1 > 5  # a policy that only listens earns -20
