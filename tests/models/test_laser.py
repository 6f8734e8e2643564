"""The laser sensor model (models/laser.py): pairwise match errors (batched IDC against one
match at a time), the thesis' predictive against its definition, the consistent "sum" variant
against its closed-form marginal, and scans of one real place matching better than scans of
different places."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from ignota.models.laser import LaserSensor, MatchErrors, pairwise_match_errors
from ignota.models.scan_matching import idc, transform_points


pytestmark = pytest.mark.usefixtures("one_thread")


def _scan_family(rng, k=4):
    """k noisy, slightly moved copies of a random 'room' outline, ordered by bearing."""
    t = np.linspace(-1.4, 1.4, 80)
    base = np.stack([4 + np.cos(3 * t), 3 * np.sin(t)], -1)
    out = []
    for _ in range(k):
        T = rng.normal(0, [0.1, 0.1, 0.03])
        q = transform_points(base, T) + rng.normal(0, 0.01, base.shape)
        out.append(q[np.argsort(np.arctan2(q[:, 1], q[:, 0]))])
    return out


def test_batched_pairwise_idc_equals_single_matches(tmp_path):
    rng = np.random.default_rng(0)
    scans = _scan_family(rng, 4)
    E = pairwise_match_errors(scans, "idc", batch=5, cache_dir=tmp_path)
    for i, j in itertools.permutations(range(4), 2):
        r = idc(scans[i], scans[j])
        np.testing.assert_allclose(E.transforms[i, j], r.transform, atol=1e-8)
        assert E.errors[i, j] == pytest.approx(r.error, abs=1e-10)
    assert np.all(np.diag(E.errors) == 0)
    again = pairwise_match_errors(scans, "idc", batch=5, cache_dir=tmp_path)  # from the cache
    np.testing.assert_array_equal(again.errors, E.errors)
    assert len(list(tmp_path.glob("match-idc-*.npz"))) == 1


def test_batched_correlative_pairwise_equals_its_matcher_and_inverts_each_search(tmp_path):
    """The batched front end searches each unordered pair once (scan j against i < j): its
    transforms are correlative_batch's, the reverse ones their inverses, and each directed
    error is match_error against its own reference. Searching both orders
    (symmetric_search=False) gives directed transforms of the same quality."""
    from ignota.models.laser import BATCH_DEFAULTS
    from ignota.models.scan_matching import correlative_batch, match_error

    rng = np.random.default_rng(2)
    scans = _scan_family(rng, 4)
    E = pairwise_match_errors(scans, "correlative", cache_dir=tmp_path)
    pairs = [(i, j) for i, j in itertools.combinations(range(4), 2)]
    T, _, _ = correlative_batch(scans, scans, pairs, **{k: v for k, v in BATCH_DEFAULTS.items() if k != "refine"})
    for (i, j), t in zip(pairs, T):
        np.testing.assert_allclose(E.transforms[i, j], t, atol=1e-12)
        back = transform_points(transform_points(scans[i][:5], E.transforms[j, i]), E.transforms[i, j])
        np.testing.assert_allclose(back, scans[i][:5], atol=1e-9)
        for a, b in ((i, j), (j, i)):
            assert E.errors[a, b] == pytest.approx(match_error(scans[a], scans[b], E.transforms[a, b])[0], abs=1e-12)
    both = pairwise_match_errors(scans, "correlative", symmetric_search=False, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("match-correlative-*.npz"))) == 2  # distinct settings, distinct entries
    assert np.abs(both.errors - E.errors).max() < 0.01


@pytest.mark.parametrize("method, kw", [("correlative", {}), ("idc", {}), ("correlative", {"batched": False})])
def test_candidate_filter_against_the_unfiltered_matrix(tmp_path, method, kw):
    """The unfiltered matrix is the oracle: filtered by odometry, every candidate pair has
    exactly its unfiltered error and transform, every other pair the truncation's worst error
    (and a different cache entry)."""
    from ignota.models.laser import odometry_candidates

    rng = np.random.default_rng(3)
    scans = _scan_family(rng, 5)
    odo = np.array([[0.0, 0.0], [1.0, 0.0], [9.0, 0.0], [0.5, 0.5], [20.0, 3.0]])
    mask = odometry_candidates(odo, 2.0)
    full = pairwise_match_errors(scans, method, cache_dir=tmp_path, **kw)
    part = pairwise_match_errors(scans, method, cache_dir=tmp_path, candidates=mask, **kw)
    off = ~np.eye(5, dtype=bool)
    np.testing.assert_array_equal(part.errors[mask & off], full.errors[mask & off])
    np.testing.assert_array_equal(part.transforms[mask & off], full.transforms[mask & off])
    assert np.all(part.errors[~mask] == 1.0) and np.all(part.matched_fraction[~mask] == 0.0)
    assert mask.sum() == 5 + 6 and len(list(tmp_path.glob("*.npz"))) == 2
    with pytest.raises(ValueError, match="candidates"):
        pairwise_match_errors(scans, method, candidates=mask[:4, :4], **kw)


def test_pairwise_input_errors():
    with pytest.raises(ValueError, match="method"):
        pairwise_match_errors([np.zeros((5, 2))], "icp")
    with pytest.raises(ValueError, match=r"scan 1: points must have shape"):
        pairwise_match_errors([np.ones((5, 2)), np.ones((2, 2))], "idc")
    with pytest.raises(ValueError, match="initial"):
        pairwise_match_errors([np.ones((5, 2))] * 2, "idc", initial=np.zeros((2, 3)))


def _random_errors(rng, T=6):
    e = rng.gamma(2.0, 0.05, (T, T))
    np.fill_diagonal(e, 0.0)
    return e


@pytest.mark.parametrize("scale", ["std", "rms", "mean", 0.2])
def test_thesis_predictive_is_the_gaussian_of_the_average_error(scale):
    rng = np.random.default_rng(1)
    e = _random_errors(rng)
    sensor = LaserSensor(scale=scale)
    data = sensor.prepare(MatchErrors(e, np.zeros(e.shape + (3,)), np.ones(e.shape), "idc"))
    d = 0.5 * (e + e.T)
    off = d[~np.eye(6, dtype=bool)]
    s = {"std": off.std(), "rms": np.sqrt((off**2).mean()), "mean": d.mean(), 0.2: 0.2}[scale]
    assert data["s"] == pytest.approx(s)
    stats = sensor.empty_stats(data, 3)
    members = {0: [1, 2], 1: [4], 2: []}
    for k, ms in members.items():
        for m in ms:
            sensor.add(stats, data, k, m)
    sensor.add(stats, data, 1, 5)
    sensor.remove(stats, data, 1, 5)

    def logn(x):
        return -0.5 * math.log(2 * math.pi) - math.log(s) - 0.5 * (x / s) ** 2

    got = sensor.log_predictive(stats, data, 3)
    want = [logn(np.mean([d[m, 3] for m in members[0]])), logn(d[4, 3]), logn(s)]
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_sum_variant_is_a_chain_rule_increment_of_its_marginal():
    """For combine="sum" the predictives multiply to the marginal in every order (so a Gibbs
    sampler targets a real joint); the thesis' "mean" model's product depends on the order."""
    rng = np.random.default_rng(2)
    e = _random_errors(rng, 5)
    for combine in ("sum", "mean"):
        sensor = LaserSensor(combine=combine)
        data = sensor.prepare(e)
        totals = []
        for order in itertools.permutations([0, 2, 3, 4]):
            stats = sensor.empty_stats(data, 1)
            total = 0.0
            for t in order:
                total += float(sensor.log_predictive(stats, data, t)[0])
                sensor.add(stats, data, 0, t)
            assert total == pytest.approx(sensor.log_marginal(data, order), rel=1e-12)
            totals.append(total)
        spread = max(totals) - min(totals)
        if combine == "sum":
            assert spread < 1e-9
        else:
            assert spread > 1e-3


def test_sensor_input_errors():
    with pytest.raises(ValueError, match="combine"):
        LaserSensor(combine="max")
    with pytest.raises(ValueError, match="scale"):
        LaserSensor(scale="median")
    with pytest.raises(ValueError, match="square"):
        LaserSensor().prepare(np.zeros((3, 2)))
    bad = np.zeros((3, 3))
    bad[0, 1] = -1
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        LaserSensor().prepare(bad)
    with pytest.raises(NotImplementedError):
        LaserSensor().sample_parameters(torch.Generator())


def test_real_scans_of_one_place_match_better_than_scans_of_different_places(robot_dir):
    """Three ACES scans at each of two places (taken on different passes, so with different
    headings): correlative matching gives every within-place pair a lower error than every
    between-place pair."""
    from ignota.models.robot_data import austin_dataset

    d = austin_dataset(robot_dir, walk="log")
    by_place = {k: [i for i in range(len(d)) if d.labels[i] == k] for k in (0, 1)}
    idx = by_place[0][:2] + by_place[1][:2]
    pts = [d.scans[i].points() for i in idx]
    # each order searched on its own: the one-search-per-pair default (symmetric_search) scores the
    # reverse order under the inverse transform, which for the first pair here is 0.13 worse
    E = pairwise_match_errors(pts, "correlative", resolution=0.1, sigma=0.15, translation_window=2.5,
                              rotation_step=math.radians(3.0), symmetric_search=False)
    S = E.symmetric()
    within = [S[0, 1], S[2, 3]]
    between = [S[a, b] for a in (0, 1) for b in (2, 3)]
    assert max(within) < min(between), (within, between)


@pytest.fixture(scope="module")
def austin_small():
    """The first 6 observations of the Austin log walk and their IDC match errors."""
    from ignota.models.robot_data import austin_dataset
    from tests.conftest import ROBOT_DIR, require_shared

    d = austin_dataset(require_shared(ROBOT_DIR), walk="log")
    idx = list(range(6))
    errors = pairwise_match_errors([d.scans[i].points() for i in idx], "idc")
    return d, idx, errors


@pytest.mark.parametrize("combine", ["mean", "sum"])
def test_austin_runs_through_the_itm_and_ptm_samplers(austin_small, combine):
    """The laser sensor (with odometry) drives the Pyro-kernel Gibbs samplers on real scans:
    fixed-shape samples, finite log-likelihood traces, same seed same samples, and the
    sampler's log-likelihood is the sum of the sensor's marginals over the places."""
    from ignota.inference.gibbs_itm import ITMGibbs
    from ignota.inference.gibbs_ptm import PTMGibbs
    from ignota.inference.map_gibbs import log_joint_parts, run_mcmc
    from ignota.models.sensors import OdometrySensor, ProductSensor

    d, idx, errors = austin_small
    odo = d.odometry[idx, :2]
    sensor = ProductSensor(LaserSensor(combine=combine), OdometrySensor(odo.mean(0), 100.0, 9.0))
    for make in (lambda s: ITMGibbs(sensor, (errors, odo), g=0.5, seed=s),
                 lambda s: PTMGibbs(sensor, (errors, odo), alpha=5.0, seed=s)):
        k1, k2 = make(3), make(3)
        z1, z2 = run_mcmc(k1, 15), run_mcmc(k2, 15)
        assert z1.shape == (15, 6) and torch.equal(z1, z2)
        ll = np.array(k1.history["log_likelihood"])
        assert ll.shape == (15,) and np.all(np.isfinite(ll))
        z = z1[-1].numpy()
        want = 0.0
        for place in np.unique(z):
            members = np.flatnonzero(z == place).tolist()
            want += sensor.log_marginal(k1.data.data, members)
        assert log_joint_parts(z1[-1], k1.data)[0] == pytest.approx(want, rel=1e-10)


def test_ptm_sampler_with_the_sum_laser_model_matches_the_exact_posterior():
    """combine="sum" defines a joint, so the PTM Gibbs kernel's samples follow its exact
    posterior by enumeration (5 observations; 4000 thinned samples; failure rate 1e-3 by
    tests/inference/map_exact.tv_bound)."""
    from ignota.inference.gibbs_ptm import PTMGibbs
    from tests.inference.map_exact import empirical, exact_partition_posterior, sample_partitions, sampled_within_bound, tv

    rng = np.random.default_rng(7)
    e = _random_errors(rng, 5)
    e[0, 1] = e[1, 0] = e[2, 3] = e[3, 2] = 0.01  # two likely pairs
    sensor = LaserSensor(combine="sum")
    kernel = PTMGibbs(sensor, e, alpha=1.0, seed=5)
    exact = exact_partition_posterior(kernel.data, 5, labelled=False)
    n = 4000
    emp, bound = sampled_within_bound(kernel, exact, n)
    # negative control: the thesis' "mean" model samples something else (TV about 0.27)
    other = PTMGibbs(LaserSensor(combine="mean"), e, alpha=1.0, seed=5)
    assert tv(empirical(sample_partitions(other, n)), exact) > bound
