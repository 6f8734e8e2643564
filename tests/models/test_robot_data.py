"""Robot data sets (models/robot_data.py): Algorithm 7.1 odometry against its noise model,
place selection on synthetic trajectories, and the Austin/CSAIL data sets from the shared logs,
cross-checked against the author's subset."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ignota.models.robot_data import (
    austin_dataset,
    austin_subset_check,
    carmen_dataset,
    csail_dataset,
    select_places,
    synthesise_odometry,
)


pytestmark = pytest.mark.usefixtures("one_thread")


def test_odometry_without_noise_is_exact():
    p = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [3.0, 4.0], [0.0, 0.0]])
    odo = synthesise_odometry(p, np.random.default_rng(0), turn_sd=0, forward_sd=0, side_sd=0)
    np.testing.assert_allclose(odo[:, :2], p, atol=1e-12)
    assert odo[2, 2] == pytest.approx(math.pi / 2)


def test_odometry_noise_moments():
    """One straight leg of length s: the reading's along-track and sideways errors have standard
    deviations s * 0.1 and s * 0.05 (Algorithm 7.1, sideways direction corrected). With 4000
    draws the sample sd is within 5% of the truth except with probability < 1e-4 each."""
    s, n = 2.0, 4000
    g = torch.Generator().manual_seed(5)
    along, side = [], []
    for _ in range(n):
        o = synthesise_odometry(np.array([[0.0, 0.0], [s * math.cos(0.7), s * math.sin(0.7)]]), g,
                                initial_heading=0.7)
        d = o[1, :2]
        along.append(d @ [math.cos(0.7), math.sin(0.7)] - s)
        side.append(d @ [-math.sin(0.7), math.cos(0.7)])
    assert np.std(along) == pytest.approx(0.1 * s, rel=0.05)
    assert np.std(side) == pytest.approx(0.05 * s, rel=0.05)
    assert abs(np.mean(side)) < 4 * 0.05 * s / math.sqrt(n)


def test_odometry_is_seeded():
    p = np.random.default_rng(1).normal(size=(10, 2)) * 5
    a = synthesise_odometry(p, torch.Generator().manual_seed(3))
    b = synthesise_odometry(p, torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(a, b)
    with pytest.raises(TypeError, match="generator"):
        synthesise_odometry(p, 3)


def _plus_trajectory():
    """A robot driving a '+' : west->east through the origin, back, then south->north; scans
    every 0.5 m with heading along the motion."""
    pts = []
    for x in np.arange(-10, 10.01, 0.5):
        pts.append((x, 0.0, 0.0))
    for x in np.arange(10, -10.01, -0.5):
        pts.append((x, 0.0, math.pi))
    for y in np.arange(-10, 10.01, 0.5):
        pts.append((0.0, y, math.pi / 2))
    return np.array(pts)


def test_select_places_picks_the_crossing_only():
    sel = select_places(_plus_trajectory(), radius=1.0, min_separation=4.0)
    # the crossing (two axes) is the only junction; the straight corridors never qualify, and
    # the dead end at x = 10 is a turn on one axis (score 0)
    assert len(sel.centres) == 1
    np.testing.assert_allclose(sel.centres[0], [0.0, 0.0], atol=0.3)
    assert sel.visits.tolist() == [1]  # a visit lasts until another place is reached
    with pytest.raises(ValueError, match="min_separation"):
        select_places(_plus_trajectory(), radius=2.0, min_separation=3.0)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        select_places(np.zeros((4, 2)))


@pytest.fixture(scope="module")
def austin(request):
    from tests.conftest import ROBOT_DIR, require_shared

    return austin_dataset(require_shared(ROBOT_DIR))


def test_austin_nine_places_are_the_corridor_crossings(austin):
    """ACES is a 2 x 2 grid of corridors about 40 m square; its nine crossings and corners lie
    on x in {-20, 0, 22}, y in {0, -19, -38} (read off the corrected trajectory)."""
    assert austin.num_places == 9
    xs, ys = [-19.5, -0.3, 22.5], [-0.3, -18.8, -38.2]
    for x, y in austin.place_positions:
        assert min(abs(x - v) for v in xs) < 1.5 and min(abs(y - v) for v in ys) < 1.5, (x, y)
    grid = {(int(np.argmin([abs(x - v) for v in xs])), int(np.argmin([abs(y - v) for v in ys])))
            for x, y in austin.place_positions}
    assert len(grid) == 9
    # the place graph is the grid's: each corridor segment joins neighbouring crossings
    E = austin.place_edges
    assert np.array_equal(E, E.T) and not E.diagonal().any()
    for i, j in zip(*np.nonzero(E)):
        d = austin.place_positions[i] - austin.place_positions[j]
        assert min(abs(d[0]), abs(d[1])) < 3.0  # along one axis


def test_austin_observations(austin):
    T = len(austin)
    assert T == 31 and austin.odometry.shape == (T, 3) and austin.labels.shape == (T,)
    assert set(austin.labels.tolist()) == set(range(9))
    # each scan lies within the radius of its place, and consecutive places are connected
    d = np.linalg.norm(austin.poses[:, :2] - austin.place_positions[austin.labels], axis=1)
    assert d.max() <= 1.5
    assert all(austin.place_edges[a, b] for a, b in zip(austin.labels[:-1], austin.labels[1:]))
    assert len(set(austin.log_indices.tolist())) == T  # no scan used twice
    # odometry starts at the truth and drifts (31 legs of about 20 m: metres, not tens of metres)
    drift = np.linalg.norm(austin.odometry[:, :2] - austin.poses[:, :2], axis=1)
    assert drift[0] == 0.0 and drift.max() < 40.0
    again = austin_dataset(austin.metadata["source"].rsplit("/", 1)[0])
    np.testing.assert_array_equal(again.odometry, austin.odometry)


def test_austin_log_walk(robot_dir):
    d = austin_dataset(robot_dir, walk="log")
    assert len(d) == 15 and np.all(d.labels[1:] != d.labels[:-1])
    assert d.metadata["log_visits_per_place"] == np.bincount(d.labels, minlength=9).tolist()


def test_austin_subset_cross_check(austin, robot_dir):
    check = austin_subset_check(austin, robot_dir / "austin-laser-points.txt")
    # the author's subset also has nine places (clusters of 2-5 scans) besides 4 single scans
    assert check["subset_places"] == 9 and sum(check["cluster_sizes"]) == 27
    assert sorted(check["assignment"].values()) == list(range(9))


def test_csail_and_a_user_log(robot_dir, tmp_path):
    d = csail_dataset(robot_dir)
    assert d.num_places >= 5 and len(d) >= 20
    assert set(d.labels.tolist()) == set(range(d.num_places))
    with pytest.raises(FileNotFoundError):
        carmen_dataset(tmp_path / "missing.log")
    bad = tmp_path / "one.log"
    bad.write_text("ODOM 0 0 0 0 0 0 1 h 1\n")
    with pytest.raises(ValueError, match="no front-laser scans"):
        carmen_dataset(bad)


def test_match_errors_cache(austin, tmp_path, monkeypatch):
    """RobotDataset.match_errors caches under $IGNOTA_CACHE by default."""
    monkeypatch.setenv("IGNOTA_CACHE", str(tmp_path))
    from ignota.models.robot_data import RobotDataset

    small = RobotDataset(austin.name, austin.scans[:2], austin.odometry[:2], austin.labels[:2],
                         austin.place_positions, austin.poses[:2], austin.log_indices[:2], austin.place_edges)
    errors, odo = small.observations("idc", max_iterations=10)
    assert errors.errors.shape == (2, 2) and odo.shape == (2, 2)
    assert len(list((tmp_path / "scan_matching").glob("match-idc-*.npz"))) == 1
