"""Save and load of FSC populations and annealing runs: ``load(save(x))`` equals ``x`` in every
field, and the loaded population acts as the saved one."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ignota.models.serialize import tree_equal
from ignota.models.worlds import make_world
from ignota.policies import io
from ignota.policies.annealing import AnnealingConfig, population_annealing
from ignota.policies.fsc import FSC, FSCPopulation


def _population(dtype=torch.float64) -> FSCPopulation:
    g = torch.Generator().manual_seed(5)
    fscs = [FSC.random(n, 3, 2, g) for n in (1, 3, 2)]
    pop = FSCPopulation.from_fscs(fscs, max_states=4).to(dtype=dtype)
    return FSCPopulation(pop.action_weights, pop.transition_weights, pop.sizes, 0.5, torch.tensor([0, 2, 1]))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_population_round_trips(tmp_path, dtype):
    pop = _population(dtype)
    back = io.load_population(io.save_population(pop, tmp_path / "pop.npz"))
    for name, value in pop.state_dict().items():
        assert tree_equal(back.state_dict()[name], value), name
    assert back.action_weights.dtype == dtype and back.tau == 0.5
    assert torch.equal(back.action_probs(), pop.action_probs())
    assert torch.equal(back.transition_probs(), pop.transition_probs())
    assert not tree_equal(back, _population(dtype).to(dtype=torch.float16))


def test_annealing_result_round_trips(tmp_path):
    config = AnnealingConfig(population=3, proposals=2, episodes=2, max_states=3, max_iterations=2, max_steps=20)
    result = population_annealing(make_world("tiger"), config, torch.Generator().manual_seed(1), progress=False)
    back = io.load_annealing_result(io.save_annealing_result(result, tmp_path / "run.npz"))
    for f in dataclasses.fields(result):
        assert tree_equal(getattr(back, f.name), getattr(result, f.name)), f.name
    assert back.to_json() == result.to_json() and back.config == config


def test_wrong_kind_and_type_are_refused(tmp_path):
    path = io.save_population(_population(), tmp_path / "pop.npz")
    with pytest.raises(ValueError, match="expected a 'annealing-result'"):
        io.load_annealing_result(path)
    with pytest.raises(TypeError, match="save_population takes an FSCPopulation"):
        io.save_population(FSC.uniform(2, 2, 2), tmp_path / "x.npz")
