"""``--out`` as a hostile or careless user gives it (issue 11, item 2): planted links at the
temporary name are not followed, a link the user named is written through, devices and FIFOs
are refused with one line, ``-`` is standard output."""

from __future__ import annotations

import json
import os

import pytest

from ._run import assert_user_error, ignota, in_process


def test_simulate_ignores_a_link_planted_at_the_temporary_name(tmp_path, capsys):
    victim = tmp_path / "victim"
    victim.write_text("keep")
    (tmp_path / "ep.jsonl.tmp").symlink_to(victim)
    result = in_process(capsys, "simulate", "tiger", "--episodes", 2, "--max-steps", 3, "--out", tmp_path / "ep.jsonl")
    assert result.returncode == 0, result.stderr
    assert victim.read_text() == "keep"
    assert len((tmp_path / "ep.jsonl").read_text().splitlines()) == 2


def test_simulate_writes_through_a_link(tmp_path, capsys):
    target = tmp_path / "target.jsonl"
    target.write_text("")
    link = tmp_path / "link.jsonl"
    link.symlink_to(target)
    result = in_process(capsys, "simulate", "tiger", "--episodes", 2, "--max-steps", 3, "--out", link)
    assert result.returncode == 0, result.stderr
    assert link.is_symlink() and len(target.read_text().splitlines()) == 2


def test_learn_writes_through_a_link(tmp_path, capsys):
    data = tmp_path / "ep.jsonl"
    data.write_text('{"observations": [0, 1, 0], "actions": [0, 0]}\n')
    target = tmp_path / "model.POMDP"
    target.write_text("")
    link = tmp_path / "link.POMDP"
    link.symlink_to(target)
    result = in_process(capsys, "learn", data, "--states", 2, "--method", "baum-welch", "--iterations", 2, "--out", link)
    assert result.returncode == 0, result.stderr
    assert link.is_symlink() and target.read_text().startswith("# learned")


@pytest.mark.parametrize("command", ["simulate", "learn"])
@pytest.mark.parametrize("kind", ["fifo", "link-to-fifo"])
def test_fifos_are_refused_before_any_work(tmp_path, capsys, command, kind):
    # (a FIFO of our own, not a real device: a regression must not replace /dev/null when run as root)
    out = tmp_path / "fifo"
    os.mkfifo(out)
    if kind == "link-to-fifo":
        (tmp_path / "link").symlink_to(out)
        out = tmp_path / "link"
    if command == "simulate":
        args = ("simulate", "tiger", "--episodes", 1, "--out", out)
    else:
        data = tmp_path / "ep.jsonl"
        data.write_text('{"observations": [0, 1]}\n')
        args = ("learn", data, "--states", 2, "--method", "vbem", "--out", out)
    assert_user_error(in_process(capsys, *args), "it is a FIFO, not a regular file")
    assert (tmp_path / "fifo").is_fifo()


def test_a_device_is_refused_before_any_work(capsys, monkeypatch):
    """Checked on /dev/null with ``os.replace`` disabled, so that a regression cannot replace it."""
    def refuse(*args):
        raise AssertionError(f"os.replace{args} reached")

    monkeypatch.setattr(os, "replace", refuse)
    assert_user_error(in_process(capsys, "simulate", "tiger", "--episodes", 1, "--out", "/dev/null"),
                      "it is a device, not a regular file")


def test_dash_writes_standard_output(tmp_path):
    result = ignota("simulate", "tiger", "--episodes", 3, "--max-steps", 2, "--out", "-", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    episodes = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(episodes) == 3 and all(len(e["observations"]) == 3 for e in episodes)
    assert list(tmp_path.iterdir()) == []


def test_learn_dash_writes_the_model_to_standard_output(tmp_path, capsys):
    data = tmp_path / "ep.jsonl"
    data.write_text('{"observations": [0, 1, 0], "actions": [0, 1]}\n')
    result = in_process(capsys, "learn", data, "--states", 2, "--method", "vbem", "--iterations", 2, "--out", "-")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("# learned-vbem") and "\nT:" in result.stdout and "wrote" not in result.stdout
    assert "iterations" in result.stderr
    both = in_process(capsys, "learn", data, "--states", 2, "--method", "vbem", "--out", "-", "--json")
    assert_user_error(both, "--out -", "--json")
