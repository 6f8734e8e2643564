"""CARMEN log reader and the Austin subset reader (models/carmen.py)."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest

from ignota.models.carmen import CarmenFormatError, default_bearings, read_austin_points, read_carmen

FLASER = "FLASER 4 1.0 2.0 50.0 3.0 0.5 0.25 0.1 0.4 0.2 0.05 12.5 host 12.5\n"
ODOM = "ODOM 1.0 2.0 0.3 0.1 0.0 0.0 12.0 host 12.0\n"


def test_plain_and_gzip_logs_read_the_same(tmp_path):
    text = "# comment\nPARAM robot_front_laser_max 40 nohost 0\n" + ODOM + FLASER + "NEFF 3\n"
    plain = tmp_path / "a.log"
    plain.write_text(text)
    packed = tmp_path / "a.log.gz"
    with gzip.open(packed, "wt") as f:
        f.write(text)
    for path in (plain, packed):
        log = read_carmen(path)
        assert len(log.scans) == 1 and log.odometry.shape == (1, 3)
        s = log.scans[0]
        np.testing.assert_allclose(s.ranges, [1, 2, 50, 3])
        np.testing.assert_allclose(s.pose, [0.5, 0.25, 0.1])
        np.testing.assert_allclose(s.odometry, [0.4, 0.2, 0.05])
        assert s.timestamp == 12.5 and s.max_range == 40.0 and s.line == 4
        assert s.valid.tolist() == [True, True, False, True]
        assert s.points().shape == (3, 2)
        assert log.skipped == {"NEFF": 1}
        np.testing.assert_allclose(log.odometry_velocity[0], [0.1, 0.0, 0.0])


def test_robotlaser1_and_rawlaser1(tmp_path):
    rl = ("ROBOTLASER1 0 -1.5707963 3.1415926 1.5707963 80 0.01 0 3 1.0 2.0 3.0 0 "
          "1 2 0.5 1 2 0.5 0 0 0 0 0 7.0 host 7.0\n")
    raw = "RAWLASER1 0 -1.0 2.0 1.0 80 0.01 0 3 4.0 5.0 6.0 2 0.1 0.2 8.0 host 8.0\n"
    path = tmp_path / "b.log"
    path.write_text(rl + raw)
    log = read_carmen(path)
    a, b = log.scans
    np.testing.assert_allclose(a.bearings, [-math.pi / 2, 0.0, math.pi / 2], atol=1e-6)
    np.testing.assert_allclose(a.pose, [1, 2, 0.5])
    assert a.timestamp == 7.0 and a.max_range == 80
    np.testing.assert_allclose(b.bearings, [-1.0, 0.0, 1.0])
    assert np.all(np.isnan(b.pose)) and b.timestamp == 8.0


@pytest.mark.parametrize(
    "line, needle",
    [
        ("FLASER 4 1.0 2.0\n", "expected at least"),
        ("FLASER x 1.0\n", "integer number of readings"),
        ("FLASER 1 1.0 0.5 0.25 zz 0.4 0.2 0.05 12.5 h 12.5\n", "expected numbers"),
        ("ODOM 1 2\n", "ODOM line has 3 fields"),
    ],
)
def test_errors_name_file_and_line(tmp_path, line, needle):
    path = tmp_path / "bad.log"
    path.write_text(ODOM + line)
    with pytest.raises(CarmenFormatError, match=needle) as info:
        read_carmen(path)
    assert f"{path}:2" in str(info.value)


def test_empty_and_missing(tmp_path):
    path = tmp_path / "empty.log"
    path.write_text("# nothing\nSYNC 1\n")
    with pytest.raises(CarmenFormatError, match="no laser"):
        read_carmen(path)
    with pytest.raises(FileNotFoundError):
        read_carmen(tmp_path / "nope.log")


def test_austin_points_errors(tmp_path):
    path = tmp_path / "p.txt"
    path.write_text("SCAN 0 POSE 1 2 3 READINGS 2 1.0 0.1 2.0\n")
    with pytest.raises(CarmenFormatError, match=r"p.txt:1: READINGS 2 needs 4"):
        read_austin_points(path)
    path.write_text("SCAN 0 POS 1 2 3 READINGS 1 1.0 0.1\n")
    with pytest.raises(CarmenFormatError, match="expected 'SCAN i POSE"):
        read_austin_points(path)


def test_real_aces_log(robot_dir):
    log = read_carmen(robot_dir / "aces-corrected.log.gz")
    assert len(log.front_scans()) == 440  # as the data README states
    assert log.odometry.shape == (7814, 3)
    assert all(len(s.ranges) == 180 for s in log.scans)
    # corrected logs carry the same pose as laser pose and odometry pose
    np.testing.assert_array_equal(log.poses(), np.array([s.odometry for s in log.scans]))
    csail = read_carmen(robot_dir / "csail-corrected.log.gz")
    assert len(csail.front_scans()) == 406


def test_bearing_convention_matches_the_author_subset(robot_dir):
    """The author's extraction puts reading i at -pi/2 + (i + 1/2) degrees; so does ours."""
    scans = read_austin_points(robot_dir / "austin-laser-points.txt")
    assert len(scans) == 31
    full = [s for s in scans if len(s.ranges) == 180]
    assert len(full) == 30  # scan 26 has 179 readings
    for s in full:
        np.testing.assert_allclose(s.bearings, default_bearings(180), atol=1e-5)
