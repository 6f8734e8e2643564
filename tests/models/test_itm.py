"""The ITM (thesis 7.2): the collapsed walk probabilities against brute-force enumeration of the
edge matrix, normalisation over all walks, and Monte Carlo from the Pyro generative model."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pyro
import pytest
import torch

from ignota.models.itm import ITMPrior, default_capacity, itm_model, pb_support, poisson_binomial, sample_itm
from ignota.models.sensors import ObstacleSensor, OdometrySensor, ProductSensor


def brute_force_walk(z, g, K):
    """sum over all 2^(K*K) edge matrices of P(E) P(walk | E), E_ij ~ Bernoulli(g^j)."""
    q = g ** np.arange(1, K + 1)
    total = 0.0
    for bits in itertools.product([0, 1], repeat=K * K):
        E = np.array(bits).reshape(K, K)
        p = np.prod(np.where(E == 1, q[None, :], 1 - q[None, :])) * q[z[0]] / q.sum()
        for a, b in zip(z[:-1], z[1:]):
            d = E[a].sum()
            p *= E[a, b] / d if d > 0 else 0.0
        total += p
    return total


@pytest.mark.parametrize("g", [0.3, 0.5, 0.8])
def test_exact_walk_marginal_equals_edge_enumeration(g):
    prior = ITMPrior(g=g, capacity=3, edge_model="exact")
    for z in [(0,), (0, 1), (0, 0, 1, 0), (1, 2, 1, 0, 1), (2, 2, 2), (2, 0, 1, 2, 0)]:
        assert math.exp(prior.log_walk(z)) == pytest.approx(brute_force_walk(z, g, 3), rel=1e-10)


@pytest.mark.parametrize("edge_model", ["exact", "thesis"])
def test_walk_probabilities_sum_to_one(edge_model):
    prior = ITMPrior(g=0.6, capacity=3, edge_model=edge_model)
    total = sum(math.exp(prior.log_walk(z)) for z in itertools.product(range(3), repeat=4))
    if edge_model == "thesis":  # the urn always moves on
        assert total == pytest.approx(1.0, abs=1e-12)
    else:  # a place without edges ends the walk: P(4 steps) = 1 - P(stuck within 3 moves) < 1
        assert 0.5 < total < 1.0


def test_poisson_binomial_and_truncated_support():
    probs = np.array([0.5, 0.25, 0.125, 0.9])
    pmf = poisson_binomial(probs)
    ref = np.zeros(5)
    for bits in itertools.product([0, 1], repeat=4):
        ref[sum(bits)] += np.prod(np.where(np.array(bits) == 1, probs, 1 - probs))
    np.testing.assert_allclose(pmf, ref, atol=1e-15)
    q = 0.5 ** np.arange(1, 54)
    L = pb_support(q)
    assert L < 30 and poisson_binomial(q)[L:].sum() < 1e-20
    assert default_capacity(0.5) == 54 and default_capacity(0.5, 39) == 39


@pytest.mark.parametrize("edge_model", ["exact", "thesis"])
def test_pyro_model_monte_carlo_matches_collapsed_marginal(edge_model):
    # 200k walks of length 3 from the Pyro model; every walk's frequency within 5 binomial
    # standard errors plus 1e-4 of its exact probability (failure rate below 1e-4 over 27 walks)
    prior = ITMPrior(g=0.5, capacity=3, edge_model=edge_model)
    sensor = ObstacleSensor(dims=1)
    n = 200_000
    pyro.set_rng_seed(7)
    with torch.no_grad():
        places, alive = itm_model(sensor, 3, prior, num_maps=n)
    ok = alive[:, -1]
    codes = (places[:, 0] * 9 + places[:, 1] * 3 + places[:, 2])[ok]
    freq = torch.bincount(codes, minlength=27).double() / n
    for code, z in enumerate(itertools.product(range(3), repeat=3)):
        p = math.exp(prior.log_walk(z))
        assert abs(float(freq[code]) - p) < 5 * math.sqrt(p * (1 - p) / n) + 1e-4, (z, float(freq[code]), p)
    # the walks that stopped early: exactly the missing mass
    assert float(ok.double().mean()) == pytest.approx(sum(math.exp(prior.log_walk(z)) for z in
                                                          itertools.product(range(3), repeat=3)), abs=5e-3)


def test_sample_itm_is_deterministic_and_consistent():
    sensor = ProductSensor(ObstacleSensor(), OdometrySensor((15.0, 5.0), 10.0, 3.0))
    prior = ITMPrior(g=0.5, capacity=8)
    a = sample_itm(prior, sensor, 12, torch.Generator().manual_seed(3))
    b = sample_itm(prior, sensor, 12, torch.Generator().manual_seed(3))
    assert torch.equal(a.places, b.places) and torch.equal(a.edges, b.edges)
    # the walk only follows edges
    for s, t in zip(a.places[:-1].tolist(), a.places[1:].tolist()):
        assert a.edges[s, t] == 1
    assert len(a.places) == len(a.observations[0]) == len(a.observations[1])


def test_bad_prior_is_rejected():
    with pytest.raises(ValueError, match="g must lie"):
        ITMPrior(g=1.5)
    with pytest.raises(ValueError, match="edge_model"):
        ITMPrior(edge_model="bogus")


def test_a_dead_walk_contributes_nothing_after_it_dies():
    """With no edges at all every walk dies after its first observation: the trace's log density
    is that of C, E, theta, z_0 and x_0 only, whatever the later observations are (the mask the
    docstring promises); a live walk's later sites do count."""
    prior = ITMPrior(g=0.5, capacity=3)
    sensor = OdometrySensor((0.0, 0.0), 10.0, 3.0)
    T, maps = 4, 2
    x = torch.randn(T, maps, 2, generator=torch.Generator().manual_seed(0))

    def logp(edges, obs):
        model = pyro.poutine.condition(itm_model, data={"E": edges})
        tr = pyro.poutine.trace(model).get_trace(sensor, T, prior, maps, obs)
        tr.compute_log_prob()
        later = sum(float(tr.nodes[f"x_{t}"]["log_prob"].sum()) + float(tr.nodes[f"z_{t}"]["log_prob"].sum())
                    for t in range(1, T))
        return tr, later

    pyro.set_rng_seed(0)
    tr, later = logp(torch.zeros(maps, 3, 3), x)
    places, alive = tr.nodes["_RETURN"]["value"]
    assert not alive[:, 1:].any() and later == 0.0
    pyro.set_rng_seed(0)
    _, later_live = logp(torch.ones(maps, 3, 3), x)
    assert later_live != 0.0
