"""Scan matching (models/scan_matching.py): IDC and correlative matching recover known rigid
transforms, of a real ACES scan and of ray-cast scans of a synthetic room; the correlative
branch and bound finds the same optimum as brute force over the grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ignota.models.carmen import default_bearings, read_carmen
from ignota.models.scan_matching import (
    CorrelativeTable,
    compose,
    correlative_batch,
    correlative_match,
    decimate,
    idc,
    match_error,
    match_error_batch,
    relative_pose,
    transform_points,
)


pytestmark = pytest.mark.usefixtures("one_thread")


def _inverse(T):
    c, s = math.cos(T[2]), math.sin(T[2])
    return np.array([-(c * T[0] + s * T[1]), s * T[0] - c * T[1], -T[2]])


def _moved_copy(points, T, rng, noise=0.01):
    """The points seen from a frame in which p_ref = R p + t: every other point, jittered,
    ordered by bearing (as a scan would be)."""
    q = transform_points(points, _inverse(T))[::2]
    q = q + rng.normal(0.0, noise, q.shape)
    return q[np.argsort(np.arctan2(q[:, 1], q[:, 0]))]


ROOM = [  # walls of an L-shaped room with a pillar, segments (x0, y0, x1, y1)
    (0, 0, 12, 0), (12, 0, 12, 5), (12, 5, 6, 5), (6, 5, 6, 9), (6, 9, 0, 9), (0, 9, 0, 0),
    (3, 3, 4, 3), (4, 3, 4, 4), (4, 4, 3, 4), (3, 4, 3, 3),
]


def _raycast(pose, n=180, max_range=50.0):
    """A 180-degree scan of ROOM from ``pose``; returns the valid end points in the laser frame."""
    x, y, th = pose
    b = default_bearings(n)
    d = np.stack([np.cos(th + b), np.sin(th + b)], -1)
    best = np.full(n, max_range)
    for x0, y0, x1, y1 in ROOM:
        e = np.array([x1 - x0, y1 - y0], float)
        w = np.array([x0 - x, y0 - y], float)
        den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[0] * (-e[1]) - w[1] * (-e[0])) / den
            u = (d[:, 0] * w[1] - d[:, 1] * w[0]) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    keep = best < max_range
    return np.stack([best * np.cos(b), best * np.sin(b)], -1)[keep]


def test_pose_algebra():
    a, b = np.array([1.0, 2.0, 0.7]), np.array([-0.5, 3.0, -2.0])
    T = relative_pose(a, b)
    p = np.array([[1.0, 0.5], [2.0, -1.0]])
    # a point seen from b, taken to the world directly and through a's frame, agrees
    np.testing.assert_allclose(transform_points(transform_points(p, T), a), transform_points(p, b), atol=1e-12)
    np.testing.assert_allclose(compose(T, _inverse(T)), 0.0, atol=1e-12)


@pytest.mark.parametrize(
    "ref_pose, new_pose, matcher",
    [
        ((2.0, 1.5, 0.2), (2.3, 2.0, 0.35), "idc"),
        ((2.0, 1.5, 0.2), (2.8, 1.6, -0.3), "idc"),
        ((8.0, 2.5, 0.0), (9.0, 2.0, 0.6), "idc"),
        ((2.0, 1.5, 0.2), (3.0, 2.2, 0.9), "correlative"),
        ((8.0, 2.5, 0.0), (9.0, 2.0, 0.6), "correlative"),
    ],
)
def test_synthetic_room(ref_pose, new_pose, matcher):
    """Ray-cast scans of an L-shaped room from two poses (occlusions, different wall samples);
    the matcher returns their relative pose within 5 cm and 1 degree. IDC starts from the
    identity; correlative searches the whole circle."""
    ref, new = _raycast(ref_pose), _raycast(new_pose)
    truth = relative_pose(ref_pose, new_pose)
    if matcher == "idc":
        r = idc(ref, new)
    else:
        r = correlative_match(ref, new, translation_window=2.0)
    assert np.linalg.norm(r.transform[:2] - truth[:2]) < 0.05, (r.transform, truth)
    assert abs((r.transform[2] - truth[2] + math.pi) % (2 * math.pi) - math.pi) < math.radians(1.0)
    assert r.matched_fraction > 0.7


def test_bad_input():
    with pytest.raises(ValueError, match="shape"):
        idc(np.zeros((5, 3)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="at least 3"):
        correlative_match(np.zeros((2, 2)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="initial"):
        idc(np.random.default_rng(0).normal(size=(5, 2)), np.random.default_rng(1).normal(size=(5, 2)), initial=(1, 2))


@pytest.mark.parametrize("levels", [2, 3])
def test_branch_and_bound_equals_brute_force(levels):
    """The multi-level search returns the best score over the whole (dtheta, dx, dy) grid."""
    rng = np.random.default_rng(3)
    ref = _raycast((2.0, 1.5, 0.2))
    new = _moved_copy(ref, (0.4, -0.3, 0.25), rng, noise=0.03)
    table = CorrelativeTable(ref, resolution=0.1, sigma=0.15, max_shift=0.6, coarse_factor=3, levels=levels)
    r = correlative_match(ref, new, table=table, translation_window=0.6, rotation_window=0.3,
                          rotation_step=0.05, refine=False)
    best = -math.inf
    W = table.shape[1]
    for th in 0.05 * np.arange(-6, 7):
        q = torch.as_tensor(transform_points(new, (0.0, 0.0, th)))
        cells = table.cells(q)
        shifts = torch.as_tensor([i * W + j for i in range(-6, 7) for j in range(-6, 7)])
        best = max(best, float(table.score(cells, shifts).max()))
    assert r.score == pytest.approx(best, rel=1e-6)


@pytest.fixture(scope="module")
def aces_scan():
    from tests.conftest import ROBOT_DIR, require_shared

    log = read_carmen(require_shared(ROBOT_DIR) / "aces-corrected.log.gz")
    return log.scans[100].points()


@pytest.mark.parametrize("T", [(0.3, -0.2, 0.1), (0.8, 0.5, -0.3), (-0.5, 0.6, 0.2)])
def test_idc_recovers_transforms_of_a_real_scan(aces_scan, T):
    """Tolerance: 3 cm and 0.5 degree (the copy is jittered by 1 cm and half its points dropped)."""
    new = _moved_copy(aces_scan, T, np.random.default_rng(0))
    r = idc(aces_scan, new)
    assert r.converged
    assert np.linalg.norm(r.transform[:2] - T[:2]) < 0.03 and abs(r.transform[2] - T[2]) < math.radians(0.5)


@pytest.mark.parametrize("T", [(0.3, -0.2, 0.1), (1.5, -1.0, 2.0), (-1.2, 0.7, -2.9)])
def test_correlative_recovers_transforms_of_a_real_scan(aces_scan, T):
    """Any heading (the search covers the circle); tolerance 3 cm and 0.5 degree."""
    new = _moved_copy(aces_scan, T, np.random.default_rng(1))
    r = correlative_match(aces_scan, new)
    assert np.linalg.norm(r.transform[:2] - T[:2]) < 0.03
    assert abs((r.transform[2] - T[2] + math.pi) % (2 * math.pi) - math.pi) < math.radians(0.5)
    err, frac = match_error(aces_scan, new, T)
    assert r.error <= err * 1.5 + 1e-4 and frac > 0.9


def test_idc_is_trapped_by_a_large_rotation(aces_scan):
    """The thesis' observation (7.3.1, 7.6): from the identity, IDC does not recover a large
    rotation that correlative matching finds; its error then stays large."""
    T = (1.5, -1.0, 2.0)
    new = _moved_copy(aces_scan, T, np.random.default_rng(2))
    r = idc(aces_scan, new)
    assert abs(r.transform[2] - T[2]) > 0.5 and r.error > 10 * correlative_match(aces_scan, new).error


def test_bound_tables_are_block_maxima():
    """Each pyramid level holds the k x k sliding maximum of the fine table (direct pooling)."""
    ref = _raycast((2.0, 1.5, 0.2))
    table = CorrelativeTable(ref, resolution=0.1, sigma=0.15, max_shift=1.0, coarse_factor=3, levels=3)
    f = table.fine[None, None]
    for k, level in zip(table.blocks, table.tables):
        direct = torch.nn.functional.max_pool2d(torch.nn.functional.pad(f, (0, k - 1, 0, k - 1)), k, stride=1)[0, 0]
        assert torch.equal(direct, level)


def test_dual_correspondence_recovers_a_rotation_that_plain_icp_does_not():
    """Lu and Milios' reason for the second rule: closest-point pairs pull a rotated scan round
    only slowly (each point's pair lies beside it, not where it came from). Two ray-cast scans of
    the room from poses 29 degrees apart: in 10 iterations IDC is within a fraction of a degree,
    plain point-to-polyline ICP (the same code with the matching-range-point rule off) is still
    more than 5 degrees short. Replacing IDC's rotation by the closest-point one fails the first
    assertion."""
    ref_pose, new_pose = (8.0, 2.5, 0.0), (8.5, 2.0, 0.5)
    ref, new = _raycast(ref_pose), _raycast(new_pose)
    T = relative_pose(ref_pose, new_pose)
    r = idc(ref, new, max_iterations=10, tol=1e-9)
    assert abs(r.transform[2] - T[2]) < math.radians(1.0) and np.linalg.norm(r.transform[:2] - T[:2]) < 0.15
    icp = idc(ref, new, max_iterations=10, tol=1e-9, dual=False)
    assert abs(icp.transform[2] - T[2]) > math.radians(5.0)


def test_batched_correlative_equals_branch_and_bound_on_real_scans(aces_scan):
    """correlative_batch with its bounds run to the end returns, for every pair at once, the
    grid optimum correlative_match's three-level branch and bound finds (same grid, tables)."""
    from tests.conftest import ROBOT_DIR

    log = read_carmen(ROBOT_DIR / "aces-corrected.log.gz")
    pts = [log.scans[k].points() for k in (100, 104, 110, 300)]
    pairs = [(0, 1), (1, 0), (0, 2), (3, 0), (2, 3)]
    grid = dict(translation_window=0.8, rotation_window=math.radians(30), rotation_step=math.radians(2.0),
                resolution=0.1, sigma=0.15)
    T, score, exact = correlative_batch(pts, pts, pairs, block=4, candidates=8, **grid)
    assert exact.all()
    for (i, j), t, sc in zip(pairs, T, score):
        r = correlative_match(pts[i], pts[j], refine=False, coarse_factor=4, levels=3, **grid)
        assert sc == pytest.approx(r.score, rel=1e-5)
    # stopped after one round the bound may not be met, and the flag says so
    _, s1, x1 = correlative_batch(pts, pts, pairs, block=4, candidates=1, max_rounds=1, **grid)
    assert np.all(s1 <= score + 1e-4) and np.all(~x1 | (np.abs(s1 - score) <= 1e-4 * score))
    assert not x1.all()


@pytest.mark.parametrize("T", [(0.3, -0.2, 0.1), (1.5, -1.0, 2.0), (-1.2, 0.7, -2.9)])
def test_batched_correlative_recovers_transforms_of_a_real_scan(aces_scan, T):
    """The pairwise front end's settings (coarse rotations every 4 degrees, decimated scans,
    0.1 m / 1 degree grid): within a grid cell and a step of every transform, any heading."""
    from ignota.models.laser import BATCH_DEFAULTS

    new = _moved_copy(aces_scan, T, np.random.default_rng(1))
    search = {k: v for k, v in BATCH_DEFAULTS.items() if k != "refine"}  # refine is pairwise_match_errors'
    out, _, exact = correlative_batch([aces_scan], [new], [(0, 0)], **search)
    assert not exact.any()  # a coarse rotation step proves nothing
    assert np.abs(out[0, :2] - T[:2]).max() <= 0.1 + 1e-9
    assert abs((out[0, 2] - T[2] + math.pi) % (2 * math.pi) - math.pi) <= math.radians(1.0) + 1e-9


def test_batched_match_error_equals_match_error(aces_scan):
    """match_error_batch on padded scans of different lengths (a short one near the laser, where
    padding would sit) against the pair-by-pair match_error, in one chunk and one pair per chunk."""
    rng = np.random.default_rng(5)
    ring = 0.3 * np.stack([np.cos(np.linspace(0, 3, 12)), np.sin(np.linspace(0, 3, 12))], 1)
    scans = [aces_scan, _moved_copy(aces_scan, (0.5, 0.2, 1.0), rng), ring + 0.4, ring]
    pairs = [(0, 1), (1, 0), (2, 3), (3, 2), (0, 2), (1, 1)]
    T = np.concatenate([rng.normal(0.0, 0.5, (2, 3)), np.zeros((2, 3)), rng.normal(0.0, 0.5, (2, 3))])
    for budget in (1, 10**7):
        err, frac = match_error_batch(scans, scans, pairs, T, max_distance=0.7, budget=budget)
        for (i, j), t, e, f in zip(pairs, T, err, frac):
            want = match_error(scans[i], scans[j], t, max_distance=0.7)
            assert e == pytest.approx(want[0], abs=1e-12) and f == pytest.approx(want[1], abs=1e-12)
        assert frac.min() < 1.0 and frac.max() > 0.0


def test_decimate_keeps_points_apart():
    p = np.stack([np.linspace(0, 1, 101), np.zeros(101)], 1)
    q = decimate(p, 0.095)  # points 0.01 apart: every tenth is kept
    assert len(q) == 11 and np.all(np.diff(q[:, 0]) >= 0.095)
    assert len(decimate(p, 0.0)) == 101


@pytest.mark.gpu
def test_batched_correlative_on_cuda_equals_cpu(aces_scan):
    new = _moved_copy(aces_scan, (0.5, 0.2, 1.0), np.random.default_rng(4))
    a = correlative_batch([aces_scan], [new], [(0, 0)], device="cpu", block=4, resolution=0.1, sigma=0.15)
    b = correlative_batch([aces_scan], [new], [(0, 0)], device="cuda", block=4, resolution=0.1, sigma=0.15)
    np.testing.assert_allclose(a[0], b[0], atol=1e-9)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-5)
