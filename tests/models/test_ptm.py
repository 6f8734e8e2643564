"""The PTM (thesis 7.4): the CRP partition probability sums to one over all partitions and
matches the Pyro model's sequential form by Monte Carlo."""

from __future__ import annotations

import itertools
import math
from collections import Counter

import pyro
import pytest
import torch

from ignota.models.ptm import PTMPrior, canonical_partition, crp_log_prob, ptm_model, sample_ptm, synthesised_edges
from ignota.models.sensors import ObstacleSensor


def _partitions(n):
    return sorted({canonical_partition(z) for z in itertools.product(range(n), repeat=n)})


def test_crp_sums_to_one():
    for n in (1, 3, 5):
        assert sum(math.exp(crp_log_prob(z, 2.5)) for z in _partitions(n)) == pytest.approx(1.0, abs=1e-12)


def test_pyro_model_matches_crp():
    # 1500 draws of a 3-observation partition (5 partitions): within 5 standard errors
    pyro.set_rng_seed(11)
    sensor = ObstacleSensor(dims=1)
    n = 1500
    counts = Counter(canonical_partition(ptm_model(sensor, 3, PTMPrior(1.5)).tolist()) for _ in range(n))
    for z in _partitions(3):
        p = math.exp(crp_log_prob(z, 1.5))
        assert abs(counts[z] / n - p) < 5 * math.sqrt(p * (1 - p) / n)


def test_sample_ptm_and_edges():
    places, params, obs = sample_ptm(PTMPrior(5.0), ObstacleSensor(), 10, torch.Generator().manual_seed(0))
    assert len(places) == 10 and len(params) == int(places.max()) + 1 and obs.shape == (10, 4)
    e = synthesised_edges([0, 1, 1, 2, 0])
    assert e.tolist() == [[0, 1, 1], [1, 0, 1], [1, 1, 0]]
    assert canonical_partition([3, 0, 3, 5]) == (0, 1, 0, 2)
    with pytest.raises(ValueError, match="alpha"):
        PTMPrior(0.0)
