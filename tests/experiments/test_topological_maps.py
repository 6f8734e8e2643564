"""The Two Squares experiment: the data set follows the documented layout and walk, and the
quick scale runs end to end with figures and a report section."""

from __future__ import annotations

import numpy as np
import pytest

from ignota.experiments.registry import experiments
from ignota.experiments.topological_maps import (
    TWO_SQUARES_EDGES,
    TWO_SQUARES_WALLS,
    TwoSquaresConfig,
    run_two_squares,
    two_squares_data,
    two_squares_layout,
)


def test_layout_and_data():
    pos = two_squares_layout()
    np.testing.assert_allclose(pos.mean(0), [15.0, 5.0])
    # walls are exactly where the layout has no corridor (N, E, S, W)
    dirs = np.array([[0, 1], [1, 0], [0, -1], [-1, 0]])
    for i in range(8):
        for j in np.flatnonzero(TWO_SQUARES_EDGES[i]):
            d = (pos[j] - pos[i]) / np.linalg.norm(pos[j] - pos[i])
            k = int(np.argmax(dirs @ d))
            assert TWO_SQUARES_WALLS[i, k] == 0
        assert TWO_SQUARES_WALLS[i].sum() == 4 - TWO_SQUARES_EDGES[i].sum()
    np.testing.assert_array_equal(TWO_SQUARES_EDGES, TWO_SQUARES_EDGES.T)
    d = two_squares_data(TwoSquaresConfig())
    assert len(d["places"]) == 39 and len(set(d["places"].tolist())) == 8 and d["places"][0] == 0
    for a, b in zip(d["places"][:-1], d["places"][1:]):
        assert TWO_SQUARES_EDGES[a, b] == 1
    # about 10% of the readings are flipped (binomial, 156 readings: 4 sd band)
    flipped = np.abs(d["obstacle"] - TWO_SQUARES_WALLS[d["places"]]).mean()
    assert abs(flipped - 0.1) < 4 * np.sqrt(0.09 / 156)
    # odometry errors do not accumulate: every reading within 3 m of its true place
    assert np.linalg.norm(d["odometry"] - d["positions"][d["places"]], axis=1).max() < 3.0


def test_quick_scale_end_to_end(tmp_path):
    exp = experiments()["two-squares"]
    units = exp.units("quick")
    assert {u.key for u in units} == {"itm-exact", "itm-thesis", "ptm"}
    results = {u.key: u.fn(**{**u.kwargs, "iterations": 40}) for u in units}
    section = exp.summarise("quick", results, tmp_path)
    assert "4668" in section.markdown and "15.4" in section.markdown
    assert all(p.exists() for p in section.figures) and len(section.figures) >= 6


def test_run_two_squares_is_deterministic():
    a, _ = run_two_squares(TwoSquaresConfig(iterations=15, seed=4), "ptm")
    b, _ = run_two_squares(TwoSquaresConfig(iterations=15, seed=4), "ptm")
    assert a.best_places == b.best_places and a.log_likelihood == b.log_likelihood


@pytest.mark.slow
def test_austin_quick_scale(robot_dir, tmp_path, monkeypatch):
    # 12 observations (144 scan matches, cached under IGNOTA_CACHE) and a few sweeps
    from ignota.experiments.topological_maps import AustinConfig, run_austin

    monkeypatch.setenv("IGNOTA_CACHE", str(tmp_path / "cache"))
    summary, problem = run_austin(AustinConfig(iterations=10, num_observations=12), "itm", robot_dir)
    assert len(problem.truth) == 12 and summary.iterations == 10
    assert summary.best_adjusted_rand_index is not None and len(summary.best_places) == 12


def test_odometry_prior_scales_with_the_building():
    """prior="extent": prior variance the odometry's own, reading variance a fixed fraction of it,
    so stretching the odometry by a factor c stretches every variance by c^2 and leaves the
    sampler's odometry conditionals unchanged; "thesis" keeps 10 and 3 m^2."""
    from ignota.experiments.topological_maps import ODOMETRY_NOISE_FRACTION, odometry_sensor

    rng = np.random.default_rng(0)
    odo = rng.normal(0.0, [20.0, 5.0], (30, 2))
    ext = odometry_sensor(odo, "extent")
    np.testing.assert_allclose(ext.prior_variance, odo.var(0))
    np.testing.assert_allclose(ext.variance, ODOMETRY_NOISE_FRACTION * odo.var(0))
    np.testing.assert_allclose(ext.prior_mean, odo.mean(0))
    big = odometry_sensor(3.0 * odo, "extent")
    np.testing.assert_allclose(big.variance, 9.0 * ext.variance)
    data, data_big = ext.prepare(odo), big.prepare(3.0 * odo)
    stats, stats_big = ext.empty_stats(data, 3), big.empty_stats(data_big, 3)
    for t, place in ((0, 0), (1, 0), (2, 1)):
        ext.add(stats, data, place, t)
        big.add(stats_big, data_big, place, t)
    # densities of points in 2-D scale by 1/c^2: log-predictives differ by -2 log 3 everywhere
    np.testing.assert_allclose(big.log_predictive(stats_big, data_big, 5), ext.log_predictive(stats, data, 5) - 2 * np.log(3.0))
    thesis = odometry_sensor(odo, "thesis")
    np.testing.assert_allclose(thesis.prior_variance, 10.0) and np.testing.assert_allclose(thesis.variance, 3.0)
    with pytest.raises(ValueError, match="odometry prior"):
        odometry_sensor(odo, "wide")


def test_drift_prior_is_algorithm_7_1s_accumulated_error():
    """prior="drift": reading variance the variance along the walk of Algorithm 7.1's odometry
    error. On a straight walk of unit legs there is no turn noise and the error is a random walk
    with step variances 0.1^2 (forward) and 0.05^2 (sideways), whose variance over T steps has
    expectation sigma^2 (T + 1) / 6; stretching the walk by c stretches the error by c exactly."""
    from ignota.experiments.topological_maps import odometry_drift_variance, odometry_sensor

    T = 30
    walk = np.stack([np.arange(T, dtype=float), np.zeros(T)], axis=1)
    drift = odometry_drift_variance(walk, simulations=400)
    np.testing.assert_allclose(drift, np.array([0.1, 0.05]) ** 2 * (T + 1) / 6, rtol=0.15)
    np.testing.assert_allclose(odometry_drift_variance(3.0 * walk, simulations=400), 9.0 * drift, rtol=1e-9)
    np.testing.assert_array_equal(odometry_drift_variance(walk, simulations=400), drift)  # seeded: deterministic
    rng = np.random.default_rng(1)
    odo = np.cumsum(rng.normal(0.0, 5.0, (25, 2)), axis=0)
    sensor = odometry_sensor(odo, "drift")
    np.testing.assert_allclose(sensor.prior_variance, odo.var(0))
    np.testing.assert_allclose(sensor.variance, odometry_drift_variance(odo))
    assert np.all(sensor.variance < sensor.prior_variance)


def test_neighbours_prior_recovers_the_reading_variance_at_any_building_size():
    """prior="neighbours": with two readings of each place (variance v per axis) and places far
    apart, a reading's nearest other reading is its own place's, whose squared distance has mean
    4 v: the estimate is v (here 2.0, 400 places: its sd is about 0.07, so a 10% band fails with
    probability below 1e-6), at 5 m or 5 km between places alike. The chunked loop equals brute
    force; a wrong divisor, a missing diagonal mask or a nearest that is not the nearest fails."""
    from ignota.experiments.topological_maps import odometry_neighbour_variance, odometry_sensor

    rng = np.random.default_rng(3)
    v = 2.0
    for spacing in (1e2, 1e4):
        centres = spacing * np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
        odo = np.repeat(centres, 2, axis=0) + rng.normal(0.0, np.sqrt(v), (800, 2))
        est = odometry_neighbour_variance(odo, chunk=77)
        assert abs(est - v) < 0.1 * v, (spacing, est)
        d2 = ((odo[:, None] - odo[None]) ** 2).sum(-1)
        np.fill_diagonal(d2, np.inf)
        assert est == pytest.approx(d2.min(1).mean() / 4.0, rel=1e-12)
        sensor = odometry_sensor(odo, "neighbours")
        np.testing.assert_allclose(sensor.variance, [est, est])
        np.testing.assert_allclose(sensor.prior_variance, odo.var(0))
    with pytest.raises(ValueError, match="at least two"):
        odometry_neighbour_variance(np.zeros((1, 2)))


@pytest.mark.slow
def test_default_settings_map_the_shared_logs(robot_dir, tmp_path, monkeypatch):
    """The command line's defaults (matcher, laser scale "mean", odometry prior "neighbours", one
    chain of 1000 sweeps, sampler seed 0) on data seeds 0-2 of both shared logs: the best map's
    ARI (measured 0.975 0.754 1.000 on Austin, 0.939 0.872 0.847 on CSAIL; with the "extent"
    prior, the default before, 0.975 0.814 1.000 and 0.941 0.872 0.896; docs/deviations.md,
    issue 15) stays at least 0.85 in each log's mean and 0.75 in every run. The earlier defaults
    (scale "std", the thesis' prior: CSAIL 0.779 0.827 0.774 with the sampler's split-merge
    default, 0.920 0.827 0.774 with single-site sweeps only) and ``odometry_prior="drift"`` (CSAIL
    0.546 0.835 0.730) fail it."""
    from ignota.experiments.topological_maps import (
        DEFAULT_LASER_SCALE,
        DEFAULT_MATCHER,
        DEFAULT_ODOMETRY_PRIOR,
        load_problem,
    )
    from ignota.inference.map_summary import fit_map

    monkeypatch.setenv("IGNOTA_CACHE", str(tmp_path / "cache"))
    for log in ("austin", "csail"):
        ari = []
        for seed in range(3):
            p = load_problem(log, seed=seed, matcher=DEFAULT_MATCHER, laser_scale=DEFAULT_LASER_SCALE,
                             odometry_prior=DEFAULT_ODOMETRY_PRIOR)
            summary, _, _ = fit_map(p.sensor, p.observations, model="itm", iterations=1000, seed=0, truth=p.truth)
            ari.append(summary.best_adjusted_rand_index)
        assert np.mean(ari) >= 0.85 and min(ari) >= 0.75, (log, ari)
