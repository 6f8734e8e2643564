"""``ignota simulate``: JSONL episodes in thesis eq. 6.8 order, reproducible from the seed; errors."""

from __future__ import annotations

import json

from ignota.models.worlds import make_world

from ._run import assert_user_error, ignota, in_process


def read_jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_simulate_writes_episodes_in_thesis_order(tmp_path, capsys):
    out = tmp_path / "tiger.jsonl"
    args = ("simulate", "tiger", "--episodes", 5, "--seed", 3, "--max-steps", 20, "--out")
    result = ignota(*args, out)  # end to end, in a subprocess
    assert result.returncode == 0, result.stderr
    episodes = read_jsonl(out)
    assert len(episodes) == 5
    model = make_world("tiger")
    R = model.full_reward
    for ep in episodes:
        T = len(ep["observations"])
        assert len(ep["actions"]) == len(ep["rewards"]) == T - 1 == 20 and len(ep["states"]) == T
        assert ep["truncated"] and not ep["terminated"]
        for t, (a, r) in enumerate(zip(ep["actions"], ep["rewards"])):
            s, s2, o = ep["states"][t], ep["states"][t + 1], ep["observations"][t + 1]
            assert r == R[a, s, s2, o].item() and model.transition[a, s, s2] > 0
    again = tmp_path / "again.jsonl"
    assert in_process(capsys, *args, again).returncode == 0
    assert again.read_text() == out.read_text()  # same seed, same episodes
    other = tmp_path / "other.jsonl"
    in_process(capsys, *args[:5], 4, *args[6:], other)
    assert other.read_text() != out.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.jsonl", "other.jsonl", "tiger.jsonl"]


def test_simulate_a_shared_file_and_an_episodic_world(pomdp_dir, tmp_path, capsys):
    out = tmp_path / "hallway.jsonl"
    result = in_process(capsys, "simulate", pomdp_dir / "hallway.pomdp", "--episodes", 2, "--max-steps", 5, "--out", out)
    assert result.returncode == 0, result.stderr
    assert [len(ep["observations"]) for ep in read_jsonl(out)] == [6, 6]
    out = tmp_path / "new" / "folder" / "m.jsonl"  # missing folders are created
    assert in_process(capsys, "simulate", "m-maze", "--episodes", 3, "--out", out).returncode == 0
    for ep in read_jsonl(out):  # a goal task: episodes end at the goal (or the default 1000 steps)
        assert ep["terminated"] != ep["truncated"]
        assert len(ep["observations"]) == len(ep["actions"]) + 1 <= 1001


def test_simulate_user_errors(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert_user_error(ignota("simulate", "tiger", "--episodes", 1, "--out", tmp_path / "file" / "x.jsonl"),
                      "ignota simulate: error: cannot write")
    assert_user_error(in_process(capsys, "simulate", "tiger", "--episodes", 1, "--out", tmp_path), "it is a directory")
    assert_user_error(in_process(capsys, "simulate", "nowhere", "--episodes", 1, "--out", tmp_path / "x.jsonl"),
                      "'nowhere'")
    bad = tmp_path / "bad.pomdp"
    bad.write_text("states: 2\nactions: 1\nobservations: 1\nT: 0 identity\nO: 0 uniform\nR: 0 : 0 : * : * x\n")
    assert_user_error(in_process(capsys, "simulate", bad, "--episodes", 1, "--out", tmp_path / "x.jsonl"), f"{bad}:6:")
    assert_user_error(in_process(capsys, "simulate", "tiger", "--episodes", -1, "--out", tmp_path / "x.jsonl"),
                      "--episodes")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pomdp", "file"]


def test_simulate_with_policy_files(tmp_path, capsys):
    import torch

    from ignota.policies.alpha_vectors import AlphaVectors
    from ignota.policies.fsc import FSC
    from ignota.policies.policy_files import write_fsc

    # an FSC that always listens: every action in the episodes is 0
    write_fsc(FSC(torch.tensor([[60.0, -60.0, -60.0]]), torch.zeros(1, 2, 1)), tmp_path / "listen.json")
    out = tmp_path / "e.jsonl"
    result = in_process(capsys, "simulate", "tiger", "--episodes", 3, "--max-steps", 10, "--policy",
                        tmp_path / "listen.json", "--out", out)
    assert result.returncode == 0, result.stderr
    assert {a for ep in read_jsonl(out) for a in ep["actions"]} == {0}
    # alpha vectors that prefer open-right (action 2) whatever the belief, tracked in another model
    AlphaVectors(torch.tensor([[0.0, 0.0], [1.0, 1.0]]), torch.tensor([0, 2])).write(tmp_path / "v.alpha")
    result = ignota("simulate", "tiger", "--episodes", 2, "--max-steps", 5, "--policy", tmp_path / "v.alpha",
                    "--belief-model", "tiger", "--out", out)
    assert result.returncode == 0, result.stderr
    assert {a for ep in read_jsonl(out) for a in ep["actions"]} == {2}


def test_simulate_policy_errors(tmp_path, capsys):
    assert_user_error(in_process(capsys, "simulate", "tiger", "--episodes", 1, "--policy", tmp_path / "none.json",
                                 "--out", tmp_path / "e.jsonl"), "none.json", "no such file")
    (tmp_path / "bad.json").write_text("{}")
    assert_user_error(ignota("simulate", "tiger", "--episodes", 1, "--policy", tmp_path / "bad.json",
                             "--out", tmp_path / "e.jsonl"), "bad.json", "not an ignota FSC file")
    assert_user_error(in_process(capsys, "simulate", "tiger", "--episodes", 1, "--policy", "random",
                                 "--belief-model", "nowhere", "--out", tmp_path / "e.jsonl"), "--belief-model")
