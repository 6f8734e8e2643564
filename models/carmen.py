"""Readers for CARMEN robot logs and for the dissertation author's Austin scan subset.

CARMEN logs (http://carmen.sourceforge.net/logger_playback.html) hold one message per line.
Read here, plain or gzip-compressed (``.gz``, detected from the magic bytes):

- ``FLASER n r_1 .. r_n laser_x laser_y laser_theta odom_x odom_y odom_theta timestamp host
  logger_timestamp`` (front laser; ``RLASER``, the rear laser, has the same fields),
- ``ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r_1 .. r_n
  m e_1 .. e_m laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv forward_safety
  side_safety turn_axis timestamp host logger_timestamp``,
- ``RAWLASER1`` .. ``RAWLASER4`` (the same fields as ``ROBOTLASER1`` up to the remissions,
  then ``timestamp host logger_timestamp``; no pose, so their poses are NaN),
- ``ODOM x y theta tv rv accel timestamp host logger_timestamp``,
- ``PARAM name value [timestamp host logger_timestamp]``.

Other messages (``SYNC``, ``NEFF``, ``TRUEPOS``, ...) and ``#`` comments are skipped and
counted. A malformed line raises :class:`CarmenFormatError` naming the file and the line.

Old-style ``FLASER`` lines do not carry their angles. A 180-reading scan covers 180 degrees
with one reading per degree; ignota puts reading ``i`` at bearing ``-pi/2 + (i + 1/2) pi/n``
(centred bins, -89.5 .. 89.5 degrees), which is the convention of the author's Austin subset
(``austin-laser-points.txt``, whose bearings run from -1.5621 to 1.5621 rad); a 181-reading
scan gets ``-pi/2 + i pi/180``. Readings at or beyond the laser's maximum range (50 m in these
logs) mean "no return" and are kept in ``ranges`` but flagged by :attr:`LaserScan.valid`.
"""

from __future__ import annotations

import gzip
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "CarmenFormatError",
    "CarmenLog",
    "LaserScan",
    "default_bearings",
    "read_austin_points",
    "read_carmen",
]

#: SICK LMS maximum range used in the Radish logs; FLASER lines do not state it.
DEFAULT_MAX_RANGE = 50.0


class CarmenFormatError(ValueError):
    """A line of a CARMEN log (or of the Austin subset) could not be parsed."""


@dataclass(frozen=True)
class LaserScan:
    """One laser scan in the robot's laser frame.

    Attributes
    ----------
    ranges, bearings : numpy.ndarray, shape ``(n,)``
        Range readings (metres) and their bearings (radians, counter-clockwise, 0 straight
        ahead).
    pose : numpy.ndarray, shape ``(3,)``
        The laser's pose ``(x, y, theta)`` in the world frame (the corrected pose in the
        ``*-corrected`` logs); NaN where the message has none.
    odometry : numpy.ndarray, shape ``(3,)``
        The raw odometry pose given with the scan (NaN where absent).
    timestamp : float
    max_range : float
        Readings ``>= max_range`` are "no return".
    message : str
        The CARMEN message type it came from (``FLASER``, ``ROBOTLASER1``, ...).
    line : int
        1-based line number in the file (0 for scans not read from a file).
    """

    ranges: np.ndarray
    bearings: np.ndarray
    pose: np.ndarray
    odometry: np.ndarray
    timestamp: float = math.nan
    max_range: float = DEFAULT_MAX_RANGE
    message: str = "FLASER"
    line: int = 0

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask, shape ``(n,)``: readings that hit something (finite, positive, below
        the maximum range)."""
        r = self.ranges
        return np.isfinite(r) & (r > 0.0) & (r < self.max_range - 1e-6)

    def points(self) -> np.ndarray:
        """Cartesian end points of the valid readings in the laser frame, shape ``(m, 2)``."""
        keep = self.valid
        r, b = self.ranges[keep], self.bearings[keep]
        return np.stack([r * np.cos(b), r * np.sin(b)], axis=-1)

    def world_points(self) -> np.ndarray:
        """End points of the valid readings in the world frame (via :attr:`pose`), ``(m, 2)``."""
        x, y, th = self.pose
        p = self.points()
        c, s = math.cos(th), math.sin(th)
        return np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]], axis=-1)


@dataclass(frozen=True)
class CarmenLog:
    """The contents of a CARMEN log.

    Attributes
    ----------
    path : pathlib.Path
    scans : list of LaserScan
        Laser messages in file order (front and rear, see ``LaserScan.message``).
    odometry : numpy.ndarray, shape ``(m, 3)``
        ``ODOM`` poses ``(x, y, theta)`` in file order.
    odometry_velocity : numpy.ndarray, shape ``(m, 3)``
        ``(tv, rv, accel)`` of each ``ODOM`` line.
    odometry_time : numpy.ndarray, shape ``(m,)``
    params : dict of str to str
        ``PARAM`` lines (later values override earlier ones).
    skipped : dict of str to int
        Messages that were not read, by type.
    """

    path: Path
    scans: list[LaserScan]
    odometry: np.ndarray
    odometry_velocity: np.ndarray
    odometry_time: np.ndarray
    params: dict[str, str] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)

    def front_scans(self) -> list[LaserScan]:
        """The front-laser scans (``FLASER``, ``ROBOTLASER1``, ``RAWLASER1``)."""
        return [s for s in self.scans if s.message in ("FLASER", "ROBOTLASER1", "RAWLASER1")]

    def poses(self) -> np.ndarray:
        """Poses of the front-laser scans, shape ``(n, 3)``."""
        scans = self.front_scans()
        return np.array([s.pose for s in scans]).reshape(len(scans), 3)


def default_bearings(n: int) -> np.ndarray:
    """Bearings of an old-style ``FLASER`` scan of ``n`` readings over 180 degrees, ``(n,)``.

    181 readings: ``-pi/2 + i pi/180``; otherwise centred bins ``-pi/2 + (i + 1/2) pi/n``."""
    if n <= 0:
        raise ValueError(f"a scan needs at least one reading, got n={n}")
    i = np.arange(n, dtype=np.float64)
    if n == 181:
        return -math.pi / 2 + i * math.pi / 180.0
    return -math.pi / 2 + (i + 0.5) * math.pi / n


def _open_text(path: Path):
    with open(path, "rb") as f:
        magic = f.read(2)
    if magic == b"\x1f\x8b":
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def _numbered(f, path: Path):
    """``enumerate(f, 1)``, with a truncated or corrupt ``.gz`` a ``ValueError`` naming the file and line."""
    import zlib

    lineno = 0
    try:
        for lineno, raw in enumerate(f, start=1):
            yield lineno, raw
    except (EOFError, zlib.error, gzip.BadGzipFile) as error:
        what = "ends early (a truncated .gz)" if isinstance(error, EOFError) else f"is corrupt ({error})"
        raise CarmenFormatError(f"{path}:{lineno + 1}: the compressed log {what}") from None


def _floats(tokens: list[str], where: str) -> np.ndarray:
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as exc:
        raise CarmenFormatError(f"{where}: expected numbers, {exc}") from None


def _count(token: str, where: str, what: str) -> int:
    try:
        n = int(token)
    except ValueError:
        raise CarmenFormatError(f"{where}: expected an integer {what}, got {token!r}") from None
    if n < 0:
        raise CarmenFormatError(f"{where}: {what} is negative ({n})")
    return n


def _need(tokens: list[str], count: int, where: str, message: str) -> None:
    if len(tokens) < count:
        raise CarmenFormatError(
            f"{where}: {message} line has {len(tokens)} fields, expected at least {count}"
        )


_NAN3 = np.full(3, math.nan)


def _parse_flaser(tokens: list[str], where: str, lineno: int, max_range: float) -> LaserScan:
    message = tokens[0]
    _need(tokens, 2, where, message)
    n = _count(tokens[1], where, "number of readings")
    _need(tokens, 2 + n + 7, where, message)
    ranges = _floats(tokens[2 : 2 + n], where)
    rest = _floats(tokens[2 + n : 2 + n + 7], where)
    return LaserScan(
        ranges=ranges,
        bearings=default_bearings(n),
        pose=rest[0:3],
        odometry=rest[3:6],
        timestamp=float(rest[6]),
        max_range=max_range,
        message=message,
        line=lineno,
    )


def _parse_new_laser(tokens: list[str], where: str, lineno: int) -> LaserScan:
    message = tokens[0]
    _need(tokens, 9, where, message)
    head = _floats(tokens[1:8], where)
    start, fov, resolution, max_range = head[1], head[2], head[3], head[4]
    n = _count(tokens[8], where, "number of readings")
    _need(tokens, 9 + n + 1, where, message)
    ranges = _floats(tokens[9 : 9 + n], where)
    m = _count(tokens[9 + n], where, "number of remissions")
    k = 10 + n + m
    if message == "ROBOTLASER1":
        _need(tokens, k + 12, where, message)
        rest = _floats(tokens[k : k + 12], where)
        pose, odometry, timestamp = rest[0:3], rest[3:6], float(rest[11])
    else:
        _need(tokens, k + 1, where, message)
        pose, odometry = _NAN3.copy(), _NAN3.copy()
        timestamp = float(_floats(tokens[k : k + 1], where)[0])
    if not (resolution > 0.0) and n > 1:
        resolution = fov / (n - 1)
    return LaserScan(
        ranges=ranges,
        bearings=start + resolution * np.arange(n, dtype=np.float64),
        pose=pose,
        odometry=odometry,
        timestamp=timestamp,
        max_range=float(max_range) if max_range > 0 else DEFAULT_MAX_RANGE,
        message=message,
        line=lineno,
    )


def read_carmen(path: str | Path, max_range: float | None = None) -> CarmenLog:
    """Read a CARMEN log (plain text or gzip).

    Parameters
    ----------
    path : str or Path
    max_range : float, optional
        Maximum range of old-style ``FLASER``/``RLASER`` scans (their lines do not say); by
        default the log's ``robot_front_laser_max`` parameter when present, else 50 m.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    CarmenFormatError
        A line is malformed (the message names the file and line), or the log holds no laser
        scan and no odometry.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CARMEN log not found: {path}")
    scans: list[LaserScan] = []
    odom: list[np.ndarray] = []
    params: dict[str, str] = {}
    skipped: dict[str, int] = {}
    pending_flaser: list[tuple[list[str], str, int]] = []
    with _open_text(path) as f:
        for lineno, raw in _numbered(f, path):
            tokens = raw.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            kind = tokens[0]
            where = f"{path}:{lineno}"
            if kind in ("FLASER", "RLASER"):
                pending_flaser.append((tokens, where, lineno))
                scans.append(None)  # type: ignore[arg-type]  # filled once max_range is known
            elif kind in ("ROBOTLASER1", "RAWLASER1", "RAWLASER2", "RAWLASER3", "RAWLASER4"):
                scans.append(_parse_new_laser(tokens, where, lineno))
            elif kind == "ODOM":
                _need(tokens, 8, where, kind)
                odom.append(_floats(tokens[1:8], where))
            elif kind == "PARAM":
                if len(tokens) < 3:
                    raise CarmenFormatError(f"{where}: PARAM line needs a name and a value")
                params[tokens[1]] = tokens[2]
            else:
                skipped[kind] = skipped.get(kind, 0) + 1
    if max_range is None:
        try:
            max_range = float(params.get("robot_front_laser_max", DEFAULT_MAX_RANGE))
        except ValueError:
            max_range = DEFAULT_MAX_RANGE
    it = iter(pending_flaser)
    for i, s in enumerate(scans):
        if s is None:
            tokens, where, lineno = next(it)
            scans[i] = _parse_flaser(tokens, where, lineno, max_range)
    if not scans and not odom:
        raise CarmenFormatError(f"{path}: no laser (FLASER/ROBOTLASER1/RAWLASER) or ODOM lines found")
    o = np.array(odom, dtype=np.float64).reshape(len(odom), 7)
    return CarmenLog(
        path=path,
        scans=scans,
        odometry=o[:, 0:3].copy(),
        odometry_velocity=o[:, 3:6].copy(),
        odometry_time=o[:, 6].copy(),
        params=params,
        skipped=skipped,
    )


def read_austin_points(path: str | Path) -> list[LaserScan]:
    """Read the author's Austin subset: lines ``SCAN i POSE x y theta READINGS n`` followed by
    ``n`` pairs ``range bearing`` (metres, radians); ``#`` lines are comments.

    Returns the scans in file order, each with ``pose = (x, y, theta)``, NaN odometry and
    ``line`` set. Raises :class:`CarmenFormatError` naming the file and line on bad input."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Austin scan file not found: {path}")
    scans: list[LaserScan] = []
    with _open_text(path) as f:
        for lineno, raw in _numbered(f, path):
            tokens = raw.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            where = f"{path}:{lineno}"
            if (
                len(tokens) < 8
                or tokens[0] != "SCAN"
                or tokens[2] != "POSE"
                or tokens[6] != "READINGS"
            ):
                raise CarmenFormatError(
                    f"{where}: expected 'SCAN i POSE x y theta READINGS n r_1 b_1 ...', "
                    f"got {' '.join(tokens[:8])!r}"
                )
            n = _count(tokens[7], where, "number of readings")
            if len(tokens) != 8 + 2 * n:
                raise CarmenFormatError(
                    f"{where}: READINGS {n} needs {2 * n} numbers, found {len(tokens) - 8}"
                )
            pose = _floats(tokens[3:6], where)
            pairs = _floats(tokens[8:], where).reshape(n, 2)
            scans.append(
                LaserScan(
                    ranges=pairs[:, 0].copy(),
                    bearings=pairs[:, 1].copy(),
                    pose=pose,
                    odometry=_NAN3.copy(),
                    message="SCAN",
                    line=lineno,
                )
            )
    if not scans:
        raise CarmenFormatError(f"{path}: no SCAN lines found")
    return scans
