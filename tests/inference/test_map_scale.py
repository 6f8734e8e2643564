"""The split-merge moves' similarity table at O(T k) memory (issue 15, part 5): the compiled
similarity against the sensor object's predictive, the table's pair distribution against the
brute-force weights, and `_pick_pair` against that distribution."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from ignota.inference.map_gibbs import MapData, _pick_pair, make_data, pair_weights
from ignota.models.itm import ITMPrior
from ignota.models.sensors import ObstacleSensor, OdometrySensor, ProductSensor


def _obstacle_data(T=30, seed=4):
    gen = torch.Generator().manual_seed(seed)
    obs = ((torch.rand(T, 4, generator=gen) < 0.4).double(), torch.randn(T, 2, generator=gen) * 3)
    sensor = ProductSensor(ObstacleSensor(), OdometrySensor((0.0, 0.0), 10.0, 3.0))
    return make_data(sensor, obs, ITMPrior(g=0.85, capacity=T))


def _laser_data(combine, T=24):
    from ignota.models.laser import LaserSensor

    gen = torch.Generator().manual_seed(3)
    pos = torch.randint(0, 5, (T,), generator=gen)
    e = (pos[:, None] != pos[None, :]).double() * 0.4 + 0.1 * torch.rand(T, T, generator=gen)
    odo = pos[:, None].double() * 2 + torch.randn(T, 2, generator=gen)
    sensor = ProductSensor(LaserSensor(combine=combine), OdometrySensor((0.0, 0.0), 10.0, 3.0))
    return make_data(sensor, (e.numpy(), odo.numpy()), ITMPrior(g=0.85, capacity=T))


def _brute_similarity(data: MapData, temperature: float) -> np.ndarray:
    """s_ij = log p(x_i | a place holding x_j alone) - log p(x_i | an empty place), through
    the sensor object, one place per observation plus an empty one; -inf on the diagonal."""
    sensor, d, T = data.sensor, data.data, data.num_observations
    s = np.empty((T, T))
    for i in range(T):
        for j in range(T):
            stats = sensor.empty_stats(d, 2)
            sensor.add(stats, d, 0, j)
            lp = np.asarray(sensor.log_predictive(stats, d, i), dtype=np.float64)
            s[i, j] = (lp[0] - lp[1]) / temperature
    np.fill_diagonal(s, -np.inf)
    return s


def _row_probabilities(table: np.ndarray, T: int) -> np.ndarray:
    """The similarity draw's probability of each partner j of each row i, read from the table
    (k partners' cumulative weights, the row's total, the partners; the rest spread evenly)."""
    k = (table.shape[1] - 1) // 2
    p = np.zeros((T, T))
    for i in range(T):
        cum, total, idx = table[i, :k], table[i, k], table[i, k + 1:].astype(int)
        w = np.diff(np.concatenate([[0.0], cum]))
        p[i, idx] = w / total
        rest = [j for j in range(T) if j != i and j not in set(idx)]
        if rest:
            p[i, rest] = (total - cum[-1]) / total / len(rest)
    return p


@pytest.mark.parametrize("make", [lambda: _obstacle_data(), lambda: _laser_data("mean"), lambda: _laser_data("sum")],
                         ids=["obstacle+odometry", "laser-mean", "laser-sum"])
def test_compiled_similarity_equals_the_sensor_objects(make):
    """The compiled similarity (_pair_similarity, read from the conjugate arrays) against the
    generic path through the sensor's predictive: the same table."""
    data = make()
    assert data.conjugate is not None
    generic = replace(data, conjugate=None)
    for partners in (64, 5):
        a, b = pair_weights(data, 3.0, partners), pair_weights(generic, 3.0, partners)
        k = min(partners, data.num_observations - 1)
        assert np.array_equal(a[:, k + 1:], b[:, k + 1:]), partners  # the same partners
        np.testing.assert_allclose(a[:, :k + 1], b[:, :k + 1], rtol=1e-10)


@pytest.mark.parametrize("temperature", [1.0, 3.0])
def test_table_gives_the_brute_force_pair_distribution(temperature):
    """Every partner kept (T <= partners + 1): row i's draw is exp(s_ij / temperature)
    normalised over j != i. With k = 5 partners: the 5 most similar exactly, the rest of the
    row's weight spread evenly over the others."""
    data = _obstacle_data()
    T = data.num_observations
    s = _brute_similarity(replace(data, conjugate=None), temperature)
    w = np.exp(s - s.max(axis=1, keepdims=True))
    full = w / w.sum(axis=1, keepdims=True)
    table = pair_weights(data, temperature)
    assert table.shape == (T, 2 * (T - 1) + 1)
    np.testing.assert_allclose(_row_probabilities(table, T), full, rtol=1e-9, atol=1e-15)
    k = 5
    table = pair_weights(data, temperature, partners=k)
    assert table.shape == (T, 2 * k + 1)
    expect = np.zeros((T, T))
    for i in range(T):
        top = np.argsort(-s[i])[:k]
        assert set(table[i, k + 1:].astype(int)) == set(top), i
        expect[i, top] = full[i, top]
        rest = [j for j in range(T) if j != i and j not in set(top)]
        expect[i, rest] = (1.0 - full[i, top].sum()) / len(rest)
    np.testing.assert_allclose(_row_probabilities(table, T), expect, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("partners", [3, 64])
def test_pick_pair_draws_the_tables_distribution(partners):
    """_pick_pair's similarity half (u1 >= 1/2) on a fine grid of u1 against the table's
    probabilities: each j's share of the grid is its probability to 1/grid; never j == i."""
    data = _obstacle_data(T=12)
    T = data.num_observations
    table = pair_weights(data, 1.0, partners=partners)
    p = _row_probabilities(table, T)
    n = 200_000
    grid = 0.5 + (np.arange(n) + 0.5) / (2 * n)
    for i in range(T):
        u0 = (i + 0.5) / T
        counts = np.zeros(T)
        for u1 in grid:
            a, b = _pick_pair(u0, u1, T, table)
            assert a == i and b != i
            counts[b] += 1
        np.testing.assert_allclose(counts / n, p[i], atol=2.0 / n + 1e-12)
    # the uniform half (u1 < 1/2): every other observation with equal share
    counts = np.zeros(T)
    for u1 in (np.arange(n // 10) + 0.5) / (n // 10) / 2:
        counts[_pick_pair(0.5 / T, u1, T, table)[1]] += 1
    assert counts[0] == 0
    np.testing.assert_allclose(counts[1:] / counts.sum(), 1.0 / (T - 1), atol=1e-3)


def test_table_memory_is_linear_in_observations():
    """At T = 3000 the table is (T, 2 k + 1), k = 64 (1.6 MB, where the full cumulative rows
    were 72 MB), and its partners are each row's most similar observations."""
    data = _obstacle_data(T=3000, seed=1)
    table = pair_weights(data, 3.0)
    assert table.shape == (3000, 129)
    assert np.all(np.diff(table[:, :64], axis=1) >= 0) and np.all(table[:, 64] >= table[:, 63])
    idx = table[:, 65:].astype(int)
    assert not np.any(idx == np.arange(3000)[:, None])
    # row 7's partners against its brute-force similarities, via the sensor object
    sensor, d = data.sensor, data.data
    stats = sensor.empty_stats(d, 3001)
    for j in range(3000):
        sensor.add(stats, d, j, j)
    lp = np.asarray(sensor.log_predictive(stats, d, 7), dtype=np.float64)
    s = lp[:3000] - lp[3000]
    s[7] = -np.inf
    assert set(idx[7]) == set(np.argsort(-s)[:64])


def test_pair_weights_rejects_bad_arguments():
    data = _obstacle_data(T=6)
    with pytest.raises(ValueError, match="temperature"):
        pair_weights(data, 0.0)
    with pytest.raises(ValueError, match="partners"):
        pair_weights(data, 1.0, partners=0)
    with pytest.raises(ValueError, match="partners"):
        pair_weights(data, 1.0, partners=True)


@pytest.mark.slow
def test_split_merge_with_few_partners_matches_the_exact_posterior():
    """Pairs drawn from a table that keeps 2 of 4 partners per row (the rest spread evenly):
    split-merge moves alone still sample the ITM's exact posterior (failure rate of the TV
    bound: tests/inference/map_exact.py)."""
    from ignota.inference.gibbs_itm import ITMGibbs

    from .map_exact import empirical, exact_partition_posterior, move_samples, tv, tv_bound
    from .test_gibbs_itm import OBS, _sensor

    n = 15000
    kernel = ITMGibbs(_sensor(), OBS, g=0.8, capacity=5, seed=4)
    kernel.data = replace(kernel.data, pairs=pair_weights(kernel.data, 1.0, partners=2))
    assert kernel.data.pairs.shape == (5, 5)
    exact = exact_partition_posterior(kernel.data, 5, labelled=True)
    emp = empirical(move_samples(kernel, n, thin=3, split_merge_moves=2, allocation="sequential"))
    assert tv(emp, exact) < tv_bound(exact, n), tv(emp, exact)
