"""Map summaries: the adjusted Rand index and variation of information against scikit-learn and
hand computation, distinct samples up to relabelling, edge probabilities by enumeration."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from ignota.inference.map_summary import adjusted_rand_index, edge_probabilities, summarise_samples, variation_of_information
from ignota.models.itm import ITMPrior
from ignota.models.ptm import PTMPrior


def test_adjusted_rand_index_against_sklearn():
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.integers(0, 4, 15), rng.integers(0, 5, 15)
        assert adjusted_rand_index(a, b) == pytest.approx(metrics.adjusted_rand_score(a, b), abs=1e-12)
        # VI = H(A) + H(B) - 2 I(A; B), with sklearn's mutual information in nats
        pa, pb = np.bincount(a) / 15, np.bincount(b) / 15
        h = lambda p: -(p[p > 0] * np.log(p[p > 0])).sum()  # noqa: E731
        vi = h(pa) + h(pb) - 2 * metrics.mutual_info_score(a, b)
        assert variation_of_information(a, b) == pytest.approx(vi, abs=1e-12)
    assert adjusted_rand_index([0, 0, 1, 1], [5, 5, 2, 2]) == 1.0 and variation_of_information([0, 1], [1, 0]) == 0.0


def test_summary_counts_distinct_maps_up_to_relabelling():
    samples = torch.tensor([[0, 0, 1], [2, 2, 0], [0, 1, 1], [1, 1, 0]])
    s = summarise_samples(samples, [-1.0, -2.0, -3.0, -4.0], [-1.0, -2.0, -0.5, -4.0], PTMPrior(1.0), truth=[0, 0, 1])
    assert s.distinct_samples == 2 and s.places_histogram == {2: 4}
    assert s.best_index == 2 and s.best_places == [0, 1, 1]
    assert s.adjusted_rand_index[0] == 1.0 and s.log_likelihood_variance == pytest.approx(np.var([-1, -2, -3, -4], ddof=1))


def test_itm_edge_probabilities_against_enumeration():
    # P(E_ij = 1 | walk) by enumerating the 2^(K*K) edge matrices (K = 3)
    prior = ITMPrior(0.5, 3)
    z = [0, 1, 0, 2, 0, 1]
    q = prior.weights
    num = np.zeros((3, 3))
    den = 0.0
    for bits in itertools.product([0, 1], repeat=9):
        E = np.array(bits).reshape(3, 3)
        p = np.prod(np.where(E == 1, q[None, :], 1 - q[None, :]))
        for a, b in zip(z[:-1], z[1:]):
            d = E[a].sum()
            p *= E[a, b] / d if d else 0.0
        num += p * E
        den += p
    ref = num / den
    ref = 0.5 * (ref + ref.T)  # labels 0, 1, 2 are already in order of first appearance
    np.testing.assert_allclose(edge_probabilities(z, prior), ref, atol=1e-12)


def test_distinct_partitions_and_distinct_labelled_assignments():
    """Three samples, two partitions: relabelled copies are one partition but two assignments."""
    z = torch.tensor([[0, 0, 1], [1, 1, 0], [0, 1, 1]])
    s = summarise_samples(z, [0.0] * 3, [0.0, 1.0, 2.0], PTMPrior(1.0))
    assert s.distinct_samples == 2 and s.distinct_assignments == 3
    assert s.to_json()["distinct_assignments"] == 3


def test_chain_diagnostics_tell_mixed_from_stuck_chains():
    from ignota.inference.map_summary import chain_diagnostics

    g = torch.Generator().manual_seed(0)
    mixed = torch.randn(4, 500, generator=g, dtype=torch.float64)
    stuck = mixed + torch.arange(4, dtype=torch.float64)[:, None] * 3.0  # each chain at its own level
    r, ess = chain_diagnostics({"mixed": mixed.tolist(), "stuck": stuck.tolist(), "flat": [[1.0] * 10] * 2})
    assert abs(r["mixed"] - 1.0) < 0.02 and r["stuck"] > 2.0
    assert 1000 < ess["mixed"] <= 2600 and ess["stuck"] < 50
    assert r["flat"] == 1.0 and ess["flat"] == 20.0


def test_map_graph_carries_places_and_edge_probabilities(tmp_path):
    nx = pytest.importorskip("networkx")
    from ignota.inference.map_summary import map_graph, write_graphml

    places = [3, 3, 7, 3, 9]
    prob = np.array([[0.0, 1.0, 0.2], [1.0, 0.5, 0.0], [0.2, 0.0, 0.0]])
    odo = np.array([[0.0, 0.0], [2.0, 0.0], [5.0, 5.0], [1.0, 3.0], [9.0, 9.0]])
    g = map_graph(places, prob, odo)
    assert sorted(g.nodes) == [0, 1, 2] and g.nodes[0]["observations"] == 3 and g.nodes[0]["x"] == 1.0
    assert {(a, b): d["probability"] for a, b, d in g.edges(data=True)} == {(0, 1): 1.0, (0, 2): 0.2, (1, 1): 0.5}
    write_graphml(g, tmp_path / "m.graphml")
    back = nx.read_graphml(tmp_path / "m.graphml")
    assert back.number_of_edges() == 3 and back.nodes["1"]["observations"] == 1
    with pytest.raises(ValueError, match="edge-probability"):
        map_graph(places, prob[:2, :2])


def test_fit_map_adds_sequential_split_merge_moves_to_the_itm_by_default():
    """fit_map's default (measured in benchmarks/README.md): 40 sequential split-merge moves per
    sweep for the ITM with the exact network, none for the PTM or the thesis' urn; an explicit
    ``split_merge`` wins."""
    from ignota.experiments.topological_maps import load_problem
    from ignota.inference.map_summary import DEFAULT_SPLIT_MERGE, default_split_merge, fit_map

    problem = load_problem("two-squares", seed=1)
    for model, edge_model, moves in (("itm", "exact", DEFAULT_SPLIT_MERGE), ("itm", "thesis", 0), ("ptm", "exact", 0)):
        _, _, kernel = fit_map(problem.sensor, problem.observations, model=model, edge_model=edge_model, iterations=2)
        assert kernel.split_merge == moves == default_split_merge(model, edge_model) and kernel.allocation == "sequential"
        assert (kernel.data.pairs is not None) == (moves > 0)  # similar pairs (only with split-merge moves)
    _, _, kernel = fit_map(problem.sensor, problem.observations, iterations=2, split_merge=0)
    assert kernel.split_merge == 0
