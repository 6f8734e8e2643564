"""VBEM and Baum-Welch checkpointed per iteration: stopped and resumed, they return what one
uninterrupted call returns, field by field (all but the wall-clock seconds)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ignota.inference.baum_welch import baum_welch
from ignota.inference.resumable import resumable_baum_welch, resumable_vbem
from ignota.inference.vbem import vbem
from ignota.models import RandomAgent, sample_episode
from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch
from ignota.models.serialize import tree_equal
from ignota.models.worlds import make_world


@pytest.fixture(scope="module")
def batch() -> EpisodeBatch:
    tiger = make_world("tiger")
    g = torch.Generator().manual_seed(3)
    return EpisodeBatch.from_episodes([sample_episode(tiger, RandomAgent(3), g, max_steps=8) for _ in range(8)], 2, 3)


def _same(a, b) -> None:
    for f in dataclasses.fields(a):
        if f.name != "seconds":
            assert tree_equal(getattr(a, f.name), getattr(b, f.name)), f.name


@pytest.mark.parametrize("tolerance", [1e-6, 1e-2])  # runs to the limit; converges on the way
def test_vbem_stopped_and_resumed_equals_one_call(batch, tmp_path, tolerance):
    prior = DirichletPrior.uniform(2, 3, 2, tied=False)
    kwargs = dict(iterations=30, tolerance=tolerance, rewards="occupancy")
    whole = vbem(batch, prior, generator=torch.Generator().manual_seed(1), **kwargs)
    path = tmp_path / "v.npz"
    for stop in (1, 4, 9):  # a run killed after 1, then 4, then 9 iterations (a larger limit continues it)
        part = resumable_vbem(batch, prior, path, generator=torch.Generator().manual_seed(1),
                              **{**kwargs, "iterations": min(stop, whole.iterations)})
        assert part.iterations == min(stop, whole.iterations)
    _same(resumable_vbem(batch, prior, path, generator=torch.Generator().manual_seed(1), **kwargs), whole)
    _same(resumable_vbem(batch, prior, path, generator=torch.Generator().manual_seed(1), **kwargs), whole)  # done


def test_baum_welch_stopped_and_resumed_equals_one_call(batch, tmp_path):
    kwargs = dict(iterations=20, tied=False, rewards="occupancy")
    whole = baum_welch(batch, 2, generator=torch.Generator().manual_seed(2), **kwargs)
    path = tmp_path / "e.npz"
    resumable_baum_welch(batch, 2, path, generator=torch.Generator().manual_seed(2), **{**kwargs, "iterations": 6})
    _same(resumable_baum_welch(batch, 2, path, generator=torch.Generator().manual_seed(2), **kwargs), whole)


def test_a_checkpoint_of_other_data_or_settings_is_refused(batch, tmp_path):
    prior = DirichletPrior.uniform(2, 3, 2, tied=False)
    path = tmp_path / "v.npz"
    resumable_vbem(batch, prior, path, generator=torch.Generator().manual_seed(1), iterations=2, settings={"seed": 1})
    with pytest.raises(ValueError, match="other data or settings"):
        resumable_vbem(batch, prior, path, iterations=3, settings={"seed": 2})
    with pytest.raises(ValueError, match="other data or settings"):
        resumable_vbem(batch, DirichletPrior.uniform(2, 3, 2, count=2.0, tied=False), path, iterations=3,
                       settings={"seed": 1})
    with pytest.raises(ValueError, match="expected a 'em-checkpoint'"):
        resumable_baum_welch(batch, 2, path, iterations=3)
