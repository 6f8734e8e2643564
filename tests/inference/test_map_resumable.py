"""Map sampling checkpointed every few sweeps: a run interrupted (here after a set number of
sweeps) and run again returns the samples and summary of one uninterrupted fit_map call."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ignota.experiments.topological_maps import load_problem
from ignota.inference import map_gibbs
from ignota.inference.map_resumable import resumable_fit_map
from ignota.inference.map_summary import fit_map
from ignota.models.serialize import tree_equal


@pytest.fixture(scope="module")
def problem():
    return load_problem("two-squares", seed=1)


def _same(a, b) -> None:
    assert torch.equal(a[1], b[1])
    for f in dataclasses.fields(a[0]):
        if f.name != "seconds":
            assert tree_equal(getattr(a[0], f.name), getattr(b[0], f.name)), f.name


MOVES = dict(split_merge=5, allocation="sequential", pair_temperature=3.0, blocked=1)


@pytest.mark.parametrize("model, stop, moves", [("itm", 17, {}), ("itm", 43, {}), ("ptm", 36, {}), ("itm", 17, MOVES),
                                                ("ptm", 36, MOVES)])
def test_interrupted_and_resumed_equals_fit_map(problem, tmp_path, monkeypatch, model, stop, moves):
    kwargs = dict(model=model, iterations=25, seed=1, truth=problem.truth, chains=2, warmup=3, **moves)
    whole = fit_map(problem.sensor, problem.observations, **kwargs)
    original, calls = map_gibbs.MapGibbsKernel.sample, [0]

    def interrupted(self, params):
        calls[0] += 1
        if calls[0] > stop:  # sweep `stop` of the run (43: in the second chain)
            raise KeyboardInterrupt
        return original(self, params)

    path = tmp_path / "c.npz"
    monkeypatch.setattr(map_gibbs.MapGibbsKernel, "sample", interrupted)
    with pytest.raises(KeyboardInterrupt):
        resumable_fit_map(problem.sensor, problem.observations, path, every=5, **kwargs)
    monkeypatch.setattr(map_gibbs.MapGibbsKernel, "sample", original)
    assert path.exists()
    _same(resumable_fit_map(problem.sensor, problem.observations, path, every=5, **kwargs), whole)
    _same(resumable_fit_map(problem.sensor, problem.observations, path, every=5, **kwargs), whole)  # finished


def test_a_checkpoint_of_other_arguments_is_refused(problem, tmp_path):
    path = tmp_path / "c.npz"
    resumable_fit_map(problem.sensor, problem.observations, path, iterations=3, seed=1)
    with pytest.raises(ValueError, match="other data or arguments"):
        resumable_fit_map(problem.sensor, problem.observations, path, iterations=3, seed=2)


def test_a_checkpoint_of_other_moves_is_refused(problem, tmp_path):
    path = tmp_path / "c.npz"
    resumable_fit_map(problem.sensor, problem.observations, path, iterations=3, seed=1, split_merge=2,
                      allocation="sequential")
    with pytest.raises(ValueError, match="other data or arguments"):
        resumable_fit_map(problem.sensor, problem.observations, path, iterations=3, seed=1, split_merge=2,
                          allocation="random")
