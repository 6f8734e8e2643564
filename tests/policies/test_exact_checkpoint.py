"""Exact value iteration checkpointed per epoch: a run stopped any number of times and resumed
ends where an uninterrupted run ends, which is where exact_value_iteration ends."""

from __future__ import annotations

import pytest
import torch

from ignota.models.worlds import make_world
from ignota.policies.exact_checkpoint import resumable_exact_value_iteration
from ignota.policies.exact_value_iteration import exact_value_iteration


@pytest.fixture(scope="module")
def tiger():
    return make_world("tiger", discount=0.75).to(dtype=torch.float64)  # converges in about 50 epochs


def _beliefs(n=101):
    p = torch.linspace(0, 1, n, dtype=torch.float64)
    return torch.stack([p, 1 - p], -1)


@pytest.mark.parametrize("horizon", [12, None])
def test_stopped_and_resumed_equals_uninterrupted(tiger, tmp_path, horizon):
    kwargs = dict(horizon=horizon, epsilon=1e-3)
    whole = resumable_exact_value_iteration(tiger, tmp_path / "whole.npz", **kwargs)
    reference = exact_value_iteration(tiger, **kwargs)
    assert whole.epochs == reference.epochs and whole.stopped_by == reference.stopped_by
    assert torch.allclose(whole.alpha.values(_beliefs()), reference.alpha.values(_beliefs()), rtol=0, atol=1e-12)
    assert whole.bounds(tiger.initial_belief) == pytest.approx(reference.bounds(tiger.initial_belief), abs=1e-12)
    path = tmp_path / "pieces.npz"
    stopped = resumable_exact_value_iteration(tiger, path, time_limit=1e-9, **kwargs)  # stopped before an epoch
    assert stopped.stopped_by == "time limit" and stopped.epochs == 0
    for total in range(5, 500, 5):  # stopped every 5 epochs, as a killed run would be
        part = resumable_exact_value_iteration(tiger, path, max_epochs=total, **kwargs)
        assert part.epochs == min(total, whole.epochs)
        if part.epochs == whole.epochs:
            break
    assert part.epochs > 5 and part.stopped_by == whole.stopped_by and part.converged == whole.converged
    assert part.epochs == whole.epochs and part.residual == whole.residual and part.sizes == whole.sizes
    assert torch.equal(part.alpha.vectors, whole.alpha.vectors) and torch.equal(part.alpha.actions, whole.alpha.actions)


def test_a_checkpoint_of_other_settings_is_refused(tiger, tmp_path):
    path = tmp_path / "c.npz"
    resumable_exact_value_iteration(tiger, path, horizon=2)
    with pytest.raises(ValueError, match="another model or other settings"):
        resumable_exact_value_iteration(tiger, path, horizon=3)
    with pytest.raises(ValueError, match="another model or other settings"):
        resumable_exact_value_iteration(make_world("tiger", discount=0.9).to(dtype=torch.float64), path, horizon=2)
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.npz"):
        resumable_exact_value_iteration(tiger, tmp_path / "junk.npz", horizon=2)
