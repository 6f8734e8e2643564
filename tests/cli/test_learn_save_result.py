"""``ignota learn --save-result``: the whole result, written losslessly and read back by
ignota.inference.io (subprocess, as a user would run it)."""

from __future__ import annotations

import json

import pytest
import torch

from ignota.inference.io import load_em, load_vbem

from ._run import assert_user_error, ignota, in_process


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    from ignota.cli import main

    path = tmp_path_factory.mktemp("learn_save") / "ep.jsonl"
    assert main(["simulate", "tiger", "--episodes", "6", "--max-steps", "8", "--seed", "2", "--out", str(path)]) == 0
    return path


@pytest.mark.parametrize("method, load", [("vbem", load_vbem), ("baum-welch", load_em)])
def test_the_saved_result_is_the_printed_one(episodes, tmp_path, capsys, method, load):
    path = tmp_path / "result.npz"
    run = ignota if method == "vbem" else lambda *a: in_process(capsys, *a)  # one subprocess run is enough
    r = run("learn", episodes, "--states", 2, "--method", method, "--iterations", 4, "--observations",
               "per-action", "--json", "--save-result", path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["saved_result"] == str(path)
    result = load(path)
    assert result.trace == out["trace"] and result.iterations == out["iterations"]
    assert torch.equal(result.reward_function, torch.tensor(out["reward_function"], dtype=torch.float64))
    tables = result.posterior if method == "vbem" else result.params
    assert tables.initial_observation is not None  # the first-observation row .POMDP cannot hold


def test_an_unwritable_path_is_a_user_error(episodes, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    r = in_process(capsys, "learn", episodes, "--states", 2, "--method", "vbem", "--save-result", tmp_path / "file" / "r.npz")
    assert_user_error(r, "cannot write")
