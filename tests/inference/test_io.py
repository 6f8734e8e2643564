"""Save and load of the learners' results: ``load(save(x))`` equals ``x`` in every field, nothing
is pickled, and bad files are refused with a message naming the file."""

from __future__ import annotations

import dataclasses
import zipfile

import numpy as np
import pytest
import torch

from ignota.inference import io
from ignota.inference.bapomdp import BayesAdaptivePOMDP
from ignota.inference.baum_welch import baum_welch
from ignota.inference.map_summary import MapSummary
from ignota.inference.vbem import vbem
from ignota.models import RandomAgent, sample_episode
from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch, FixedParts, POMDPParameters
from ignota.models.serialize import tree_equal
from ignota.models.worlds import make_world


@pytest.fixture(scope="module")
def batch() -> EpisodeBatch:
    tiger = make_world("tiger")
    g = torch.Generator().manual_seed(3)
    episodes = [sample_episode(tiger, RandomAgent(tiger.num_actions), g, max_steps=6) for _ in range(6)]
    return EpisodeBatch.from_episodes(episodes, tiger.num_observations, tiger.num_actions)


def _fields_equal(a, b) -> None:
    """Every dataclass field, compared on its own (so a failure names the field)."""
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        assert tree_equal(getattr(a, f.name), getattr(b, f.name)), f.name


@pytest.mark.parametrize("tied", [True, False])
def test_vbem_result_round_trips(batch, tmp_path, tied):
    prior = DirichletPrior.uniform(2, batch.num_actions, batch.num_observations, count=1.0, tied=tied)
    result = vbem(batch, prior, generator=torch.Generator().manual_seed(1), iterations=4, rewards="occupancy")
    assert result.reward_function is not None and result.counts.reward_sum is not None
    assert tied or result.posterior.initial_observation is not None  # the first-observation row is kept
    back = io.load_vbem(io.save_vbem(result, tmp_path / "q.npz"))
    _fields_equal(back, result)
    assert tree_equal(back.posterior_mean(), result.posterior_mean())
    assert back.posterior.initial.dtype == result.posterior.initial.dtype == torch.float64


def test_vbem_with_known_rows_and_masks_round_trips(batch, tmp_path):
    tiger = make_world("tiger")
    prior = DirichletPrior.uniform(2, batch.num_actions, batch.num_observations, tied=False)
    known = POMDPParameters.from_pomdp(tiger)
    fixed = FixedParts(transition=True, initial=True, observation=torch.tensor([[False, False], [True, True],
                                                                                 [True, True]]))
    result = vbem(batch, prior, generator=torch.Generator().manual_seed(2), iterations=3, known=known, fixed=fixed)
    back = io.load_vbem(io.save_vbem(result, tmp_path / "q.npz"))
    _fields_equal(back, result)
    assert isinstance(back.fixed.transition, bool) and back.fixed.observation.dtype == torch.bool


def test_baum_welch_result_round_trips(batch, tmp_path):
    result = baum_welch(batch, 2, generator=torch.Generator().manual_seed(1), iterations=4, restarts=2, tied=False,
                        rewards="occupancy")
    back = io.load_em(io.save_em(result, tmp_path / "em.npz"))
    _fields_equal(back, result)
    assert back.params.initial_observation is not None and len(back.restarts) == 2


def test_dirichlet_and_parameters_round_trip(tmp_path):
    g = torch.Generator().manual_seed(0)
    params = POMDPParameters.random(3, 2, 4, g, tied=False, num_rewards=2)
    assert tree_equal(io.load_parameters(io.save_parameters(params, tmp_path / "p.npz")), params)
    q = DirichletPrior.uniform(3, 2, 4, count=0.5, tied=True, num_rewards=3, dtype=torch.float32)
    back = io.load_dirichlet(io.save_dirichlet(q, tmp_path / "d.npz"))
    assert tree_equal(back, q) and back.transition.dtype == torch.float32


def test_hyperbelief_round_trips(tmp_path):
    model = BayesAdaptivePOMDP(make_world("tiger"), observation_prior=torch.ones(3, 2, 2), max_hyperstates=8)
    belief = model.initial_belief(0)
    for action, observation in ((0, 1), (0, 0), (0, 1)):
        belief = model.update(belief, action, observation)
    assert belief.counts.sum() > 0
    back = io.load_hyperbelief(io.save_hyperbelief(belief, tmp_path / "h.npz"))
    _fields_equal(back, belief)
    assert back.support() == belief.support() and back.states.dtype == torch.long


def test_map_samples_round_trip(tmp_path):
    samples = torch.tensor([[0, 0, 1, 1], [0, 1, 1, 2], [0, 0, 0, 1]])
    summary = MapSummary(model="itm", iterations=3, distinct_samples=3, log_likelihood=[-1.5, -2.0, float("-inf")],
                         log_likelihood_variance=0.25, log_joint=[-3.0, -4.0, -5.0], places_histogram={2: 2, 3: 1},
                         best_index=0, best_places=[0, 0, 1, 1], best_num_places=2, best_log_joint=-3.0,
                         best_edge_probabilities=[[0.0, 1.0], [1.0, 0.0]], adjusted_rand_index=[1.0, 0.5, float("nan")],
                         best_adjusted_rand_index=1.0, extra={"edge_model": "exact", "capacity": (8, 2)})
    got, back = io.load_map_samples(io.save_map_samples(tmp_path / "m.npz", samples, summary))
    assert tree_equal(got, samples) and got.dtype == torch.long
    _fields_equal(back, summary)
    assert list(back.places_histogram) == [2, 3]  # integer keys stay integers
    got, none = io.load_map_samples(io.save_map_samples(tmp_path / "n.npz", samples))
    assert none is None and tree_equal(got, samples)


def test_the_file_is_an_npz_without_pickles(batch, tmp_path):
    prior = DirichletPrior.uniform(2, batch.num_actions, batch.num_observations)
    path = io.save_vbem(vbem(batch, prior, generator=torch.Generator().manual_seed(1), iterations=2), tmp_path / "q.npz")
    with np.load(path, allow_pickle=False) as archive:  # numpy reads it without pickle
        assert "__manifest__" in archive.files and all(archive[n].dtype != object for n in archive.files)
    with zipfile.ZipFile(path) as z:
        assert all(name.endswith(".npy") for name in z.namelist())


def test_bad_files_are_refused_with_the_file_named(batch, tmp_path):
    params = POMDPParameters.random(2, 2, 2, torch.Generator().manual_seed(0))
    path = io.save_parameters(params, tmp_path / "p.npz")
    with pytest.raises(ValueError, match=r"p\.npz: holds a 'pomdp-parameters', expected a 'vbem-result'"):
        io.load_vbem(path)
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="junk.npz"):
        io.load_parameters(tmp_path / "junk.npz")
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, __manifest__=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="pickled.npz"):
        io.load_parameters(pickled)
    with pytest.raises(TypeError, match="save_vbem takes a VBEMResult"):
        io.save_vbem(params, tmp_path / "x.npz")


def test_a_type_outside_the_allowed_list_is_not_built(tmp_path):
    """A file naming a dataclass the loader was not told about is refused, not instantiated."""
    from ignota.models.serialize import load_tree, save_tree

    q = DirichletPrior.uniform(2, 2, 2)
    path = save_tree(tmp_path / "d.npz", q, "dirichlet", {"DirichletPrior": DirichletPrior})
    with pytest.raises(ValueError, match="holds a 'DirichletPrior', which this loader does not read"):
        load_tree(path, "dirichlet", {"POMDPParameters": POMDPParameters})
