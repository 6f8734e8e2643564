"""Annealing checkpoints from untrusted files (issue 11, item 1): a crafted file runs no code, a
truncated or foreign file is one clear error, and a genuine checkpoint still resumes."""

from __future__ import annotations

import pytest
import torch

from ignota.policies.annealing import AnnealingConfig, _load_checkpoint, population_annealing

from ..cli._run import assert_user_error, in_process

QUICK = ("--population", 3, "--proposals", 10, "--episodes", 2, "--cooling", 0.3, "--max-steps", 20, "--quiet")


class _RunsCode:
    """Unpickling this calls ``exec``: what a crafted checkpoint does."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('ran')",)


def _checkpoint(tmp_path):
    from ignota.models.worlds import make_world

    ckpt = tmp_path / "run.pt"
    cfg = AnnealingConfig(population=3, proposals=10, episodes=2, initial_temperature=1.0, max_iterations=2)
    population_annealing(make_world("tiger"), cfg, torch.Generator().manual_seed(1), checkpoint=ckpt)
    return ckpt, cfg


def test_a_crafted_checkpoint_runs_no_code(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"config": _RunsCode(marker)}, evil)
    with pytest.raises(ValueError, match="could run code"):
        _load_checkpoint(evil)
    assert not marker.exists()


def test_the_cli_refuses_a_crafted_checkpoint_in_one_line(tmp_path, capsys):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"config": _RunsCode(marker)}, evil)
    result = in_process(capsys, "anneal", "tiger", *QUICK, "--checkpoint", evil)
    assert_user_error(result, "cannot read checkpoint", str(evil))
    assert not marker.exists()


@pytest.mark.parametrize("damage", ["truncated", "empty", "text", "foreign"])
def test_damaged_or_foreign_checkpoints_are_one_clear_error(tmp_path, capsys, damage):
    ckpt, _ = _checkpoint(tmp_path)
    data = ckpt.read_bytes()
    if damage == "truncated":
        ckpt.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        ckpt.write_bytes(b"")
    elif damage == "text":
        ckpt.write_text("not a checkpoint\n")
    else:
        torch.save({"weights": torch.zeros(3)}, ckpt)
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        _load_checkpoint(ckpt)
    result = in_process(capsys, "anneal", "tiger", *QUICK, "--checkpoint", ckpt)
    assert_user_error(result, "cannot read checkpoint")


def test_a_genuine_checkpoint_loads_safely_and_resumes(tmp_path):
    ckpt, cfg = _checkpoint(tmp_path)
    state = _load_checkpoint(ckpt)
    assert state["iteration"] == 2
    # an old checkpoint without the later config fields still resumes (they take their defaults)
    del state["config"]["reestimate"], state["config"]["cloning_source"]
    torch.save(state, ckpt)
    longer = AnnealingConfig(**{**cfg.__dict__, "max_iterations": 3})
    from ignota.models.worlds import make_world

    resumed = population_annealing(make_world("tiger"), longer, torch.Generator().manual_seed(0), checkpoint=ckpt)
    assert resumed.iterations == 3
