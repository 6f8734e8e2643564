"""Robot data sets for the topological-map experiments (thesis 7.5.2): places, the laser scans
observed at them, synthesised odometry and the ground-truth place of every observation.

The thesis selected nine places of the Austin (ACES) log and the scans "from a small area about
each place" by hand, and generated odometry with Algorithm 7.1 "since the odometry covered
only a single traversal". ignota writes that procedure down so that it runs on any CARMEN log
with corrected poses (:func:`carmen_dataset`; :func:`austin_dataset` and :func:`csail_dataset`
are it applied to the shared logs):

1. **Candidate places.** For every scan pose ``p_i`` (front laser, in log order) take the
   scans within ``radius`` of it and count its *visits* (separate passes of the trajectory
   through that disc: maximal runs of consecutive scans inside it) and its *junction score*
   ``1 - |mean_j exp(2 i theta_j)|`` over the headings ``theta_j`` of the scans in the disc:
   0 where the robot only ever drives along one axis (a corridor, in either direction), up to 1
   where it drives along, or turns between, two perpendicular axes (corners, T-junctions,
   crossings: the decision points a topological map is made of).
2. **Choosing places.** Poses with junction score ``>= min_junction`` and ``>= min_visits``
   visits are candidates; greedily, in decreasing order of visits (ties: higher junction score,
   then more scans in the disc, then earlier scans), a candidate becomes a place centre if it
   lies at least ``min_separation`` from every centre accepted so far; stop after ``n_places``
   centres (all qualifying ones when ``n_places`` is None). Each centre is then moved to the
   mean position of the scans in its disc (one mean-shift step). In ACES this picks the nine
   corridor crossings and corners of its 2 x 2 grid of corridors (the thesis: nine places in a
   40 m x 40 m building; its figures are not in our copy of the text).
3. **Observations.** A scan belongs to a place when it lies within ``radius`` of its centre
   (``min_separation >= 2 radius`` makes that unique). A visit to a place lasts from the robot's
   arrival until it reaches a different place (so consecutive visits are to different places),
   and each visit contributes its scan nearest the centre (``per_visit="closest"``) or all its
   scans (``"all"``; consecutive observations of one place then need self-transitions).
   The observations in log order form the walk; the ground-truth label of an observation is
   its place.
3'. **Simulated walk** (the default; the thesis' reason for synthesising odometry, "the
   odometry covered only a single traversal", suggests its walk was synthetic too): the place
   graph joins places the log goes between directly; a random walk on it, starting at the
   log's first place and redrawn until it visits every place and no place more often than it
   has scans, observes at each step a real scan drawn without replacement from the place's
   disc, so that a longer data set than the single traversal is available. The log walk
   (step 3) is kept as ``walk="log"``.
4. **Odometry** is synthesised with Algorithm 7.1 (:func:`synthesise_odometry`) as the robot
   moving exactly between the true positions of consecutive observations (the corrected
   scan poses), its readings corrupted by turn, forward and sideways noise.

The author's own 31-scan Austin subset (``austin-laser-points.txt``) is the cross-check: its
poses are in a different frame (apparently drifting raw odometry), so
:func:`austin_subset_check` clusters them (nine clusters of 2-5 scans, as we have nine places)
and aligns the cluster centres rigidly to our places, or, with ``match_scans``, matches the
clusters' scans against ours by content; docs/deviations.md reports what agrees and what not.
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .carmen import LaserScan, read_austin_points, read_carmen

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from .laser import MatchErrors

__all__ = [
    "PlaceSelection",
    "RobotDataset",
    "austin_dataset",
    "austin_subset_check",
    "carmen_dataset",
    "csail_dataset",
    "select_places",
    "synthesise_odometry",
]


def _shared_robot_dir() -> Path:
    env = os.environ.get("IGNOTA_SHARED")
    root = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared"
    return root / "data" / "robot"


def _normal(generator, size: int) -> np.ndarray:
    if isinstance(generator, torch.Generator):
        return torch.randn(size, generator=generator, dtype=torch.float64).numpy()
    if isinstance(generator, np.random.Generator):
        return generator.standard_normal(size)
    raise TypeError(f"generator must be a torch.Generator or numpy.random.Generator, got {type(generator).__name__}")


def synthesise_odometry(
    positions: ArrayLike,
    generator: torch.Generator | np.random.Generator,
    *,
    initial_heading: float | None = None,
    turn_sd: float = 0.01,
    forward_sd: float = 0.1,
    side_sd: float = 0.05,
) -> np.ndarray:
    """Odometry readings of a robot driving straight between ``positions`` (Algorithm 7.1).

    The odometry starts at ``positions[0]`` with the true heading; before each leg the robot
    turns by the true angle ``a`` to the next position and drives the true distance ``s``; the
    reading turns by ``a + a N(0, turn_sd)`` and moves ``s + s N(0, forward_sd)`` along its
    (noisy) heading plus ``s N(0, side_sd)`` perpendicular to it. Algorithm 7.1 writes the
    sideways offset as ``nNoise (sin b, cos b)``, which is not perpendicular to the heading
    ``(cos b, sin b)``; ignota uses ``(-sin b, cos b)`` (docs/deviations.md, Chapter 7).

    Parameters
    ----------
    positions : array_like, shape ``(T, 2)``
    generator : torch.Generator or numpy.random.Generator
    initial_heading : float, optional
        True heading at the start (default: towards the first different position).

    Returns
    -------
    numpy.ndarray, shape ``(T, 3)``
        Odometry ``(x, y, heading)`` at each position.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0:
        raise ValueError(f"positions must have shape (T, 2) with T >= 1, got {p.shape}")
    T = len(p)
    noise = _normal(generator, 3 * T).reshape(T, 3)
    heading = initial_heading
    if heading is None:
        heading = 0.0
        for t in range(1, T):
            d = p[t] - p[0]
            if np.hypot(*d) > 1e-12:
                heading = math.atan2(d[1], d[0])
                break
    out = np.zeros((T, 3))
    x, y, b = p[0, 0], p[0, 1], float(heading)
    true_b = float(heading)
    out[0] = (x, y, b)
    for t in range(1, T):
        d = p[t] - p[t - 1]
        s = float(np.hypot(*d))
        if s > 1e-12:
            target = math.atan2(d[1], d[0])
            a = (target - true_b + math.pi) % (2 * math.pi) - math.pi
            true_b = target
            b = b + a + a * turn_sd * noise[t, 0]
            f = s + s * forward_sd * noise[t, 1]
            side = s * side_sd * noise[t, 2]
            x += f * math.cos(b) - side * math.sin(b)
            y += f * math.sin(b) + side * math.cos(b)
        out[t] = (x, y, b)
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs ``[start, stop)`` of True in a boolean vector."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return list(zip(edges[0::2], edges[1::2]))


def _visits(membership: np.ndarray) -> list[tuple[int, list[int]]]:
    """Visits in log order: ``(place, scan indices)``. A visit to place ``k`` lasts until the
    robot reaches a different place; scans outside every disc in between are skipped."""
    out: list[tuple[int, list[int]]] = []
    for i, k in enumerate(membership.tolist()):
        if k < 0:
            continue
        if out and out[-1][0] == k:
            out[-1][1].append(i)
        else:
            out.append((k, [i]))
    return out


@dataclass(frozen=True)
class PlaceSelection:
    """Places chosen from a trajectory (module docstring, steps 1-2).

    Attributes
    ----------
    centres : numpy.ndarray, shape ``(P, 2)``
    seed_indices : numpy.ndarray, shape ``(P,)``
        The scan whose pose seeded each place.
    visits : numpy.ndarray, shape ``(P,)``
        Visits of each place (module docstring, step 3).
    membership : numpy.ndarray, shape ``(N,)``
        Place of every scan of the trajectory, -1 for none.
    junction : numpy.ndarray, shape ``(P,)``
        Junction score of each seed pose.
    """

    centres: np.ndarray
    seed_indices: np.ndarray
    visits: np.ndarray
    membership: np.ndarray
    junction: np.ndarray


def select_places(
    poses: ArrayLike,
    *,
    n_places: int | None = None,
    radius: float = 1.5,
    min_separation: float = 5.0,
    min_visits: int = 1,
    min_junction: float = 0.3,
) -> PlaceSelection:
    """Choose places from scan poses in log order (module docstring, steps 1-3).

    Parameters
    ----------
    poses : array_like, shape ``(N, 3)``
        ``(x, y, theta)`` of each scan.
    n_places : int, optional
        How many places (at most); default every qualifying one.
    radius : float
        Disc radius (m) defining a visit and a place's scans.
    min_separation : float
        Least distance (m) between centres; must be at least ``2 radius``.
    min_visits : int
        Least number of visits of a place.
    min_junction : float
        Least junction score, in ``[0, 1]``.
    """
    q = np.asarray(poses, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"poses must have shape (N, 3), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("poses contain NaN (does the log carry poses for every scan?)")
    if radius <= 0 or min_separation < 2 * radius:
        raise ValueError(f"need radius > 0 and min_separation >= 2 radius, got {radius}, {min_separation}")
    if n_places is not None and n_places < 1:
        raise ValueError(f"n_places must be positive, got {n_places}")
    if not 0.0 <= min_junction <= 1.0:
        raise ValueError(f"min_junction must lie in [0, 1], got {min_junction}")
    p = q[:, :2]
    N = len(p)
    d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    inside = d2 <= radius * radius
    visits = np.array([len(_runs(inside[i])) for i in range(N)])
    count = inside.sum(1)
    z = np.exp(2j * q[:, 2])
    junction = np.array([1.0 - abs(z[inside[i]].mean()) for i in range(N)])
    candidates = [i for i in range(N) if visits[i] >= min_visits and junction[i] >= min_junction]
    order = sorted(candidates, key=lambda i: (-visits[i], -junction[i], -count[i], i))
    seeds: list[int] = []
    for i in order:
        if n_places is not None and len(seeds) >= n_places:
            break
        if all(d2[i, j] >= min_separation**2 for j in seeds):
            seeds.append(i)
    centres = np.array([p[inside[i]].mean(0) for i in seeds]).reshape(len(seeds), 2)
    membership = np.full(N, -1)
    if len(seeds):
        dc = ((p[:, None, :] - centres[None]) ** 2).sum(-1)
        near = dc.argmin(1)
        ok = dc[np.arange(N), near] <= radius * radius
        membership[ok] = near[ok]
    place_visits = np.bincount([k for k, _ in _visits(membership)], minlength=len(seeds)).astype(np.int64)
    return PlaceSelection(centres, np.array(seeds, dtype=np.int64), place_visits, membership,
                          junction[seeds] if seeds else np.zeros(0))


@dataclass(frozen=True)
class RobotDataset:
    """A topological-map data set from a robot log (module docstring).

    Attributes
    ----------
    name : str
    scans : tuple of LaserScan, length ``T``
        The observed scans, in walk order.
    odometry : numpy.ndarray, shape ``(T, 3)``
        Synthesised odometry ``(x, y, heading)``; ``odometry[:, :2]`` is what the odometry
        sensor observes.
    labels : numpy.ndarray of int, shape ``(T,)``
        Ground-truth place of each observation (index into ``place_positions``).
    place_positions : numpy.ndarray, shape ``(P, 2)``
    poses : numpy.ndarray, shape ``(T, 3)``
        Corrected poses of the observed scans.
    log_indices : numpy.ndarray of int, shape ``(T,)``
        Index of each observed scan among the log's front-laser scans.
    place_edges : numpy.ndarray of bool, shape ``(P, P)``
        Ground-truth connections: places the log goes between directly (symmetric).
    metadata : dict
        Source, procedure settings and counts (JSON-ready).
    """

    name: str
    scans: tuple[LaserScan, ...]
    odometry: np.ndarray
    labels: np.ndarray
    place_positions: np.ndarray
    poses: np.ndarray
    log_indices: np.ndarray
    place_edges: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.scans)

    @property
    def num_places(self) -> int:
        return len(self.place_positions)

    def points(self) -> list[np.ndarray]:
        """Each scan's valid end points in its laser frame, ``(n_t, 2)`` each."""
        return [s.points() for s in self.scans]

    def match_errors(self, method: str = "correlative", cache_dir: str | os.PathLike | None = None,
                     **options: Any) -> MatchErrors:
        """Pairwise match errors of the scans (:func:`ignota.models.laser.pairwise_match_errors`),
        cached in ``cache_dir`` (default :func:`ignota.models.laser.default_cache_dir`; ``False``
        for no cache). The laser sensor's observations for this data set."""
        from .laser import default_cache_dir, pairwise_match_errors

        if cache_dir is None:
            cache_dir = default_cache_dir()
        return pairwise_match_errors(self.points(), method, cache_dir=cache_dir or None, **options)

    def observations(self, method: str = "correlative", cache_dir: str | os.PathLike | None = None,
                     **options: Any) -> tuple:
        """``(match errors, odometry (T, 2))``: the observations of
        ``ProductSensor(LaserSensor(...), OdometrySensor(...))``."""
        return self.match_errors(method, cache_dir, **options), self.odometry[:, :2].copy()


def carmen_dataset(
    path: str | os.PathLike,
    *,
    name: str | None = None,
    n_places: int | None = None,
    radius: float = 1.5,
    min_separation: float = 8.0,
    min_visits: int = 1,
    min_junction: float = 0.3,
    walk: str = "simulated",
    n_observations: int | None = None,
    per_visit: str = "closest",
    seed: int = 0,
    min_points: int = 20,
) -> RobotDataset:
    """Topological-map data set from a CARMEN log with corrected poses (module docstring).

    Parameters
    ----------
    path : path of the log (plain or gzip)
    name : str, optional (default the file name)
    n_places, radius, min_separation, min_visits, min_junction
        See :func:`select_places`.
    walk : {"simulated", "log"}
        ``"log"``: the log's own visits in order (step 3). ``"simulated"`` (step 3'): a random
        walk of ``n_observations`` steps on the place graph (places joined when the log goes
        from one to the other), each step to a neighbour chosen uniformly (eq. 7.6), redrawn
        until it visits every place and no place more often than it has scans, observing a scan
        drawn uniformly from the place's scans not yet used (if no such walk turns up in 2000
        draws, the first that visits every place, reusing scans; ``metadata["scans_reused"]``).
    n_observations : int, optional
        Length of a simulated walk (default ``3 * places``, at least 20).
    per_visit : {"closest", "all"}
        ``walk="log"`` only: a visit's scan nearest the centre, or all its scans.
    seed : int
        Seeds a ``torch.Generator`` for the walk and the odometry noise.
    min_points : int
        Scans with fewer valid readings are not used.
    """
    if per_visit not in ("closest", "all"):
        raise ValueError(f"per_visit must be 'closest' or 'all', got {per_visit!r}")
    if walk not in ("simulated", "log"):
        raise ValueError(f"walk must be 'simulated' or 'log', got {walk!r}")
    if n_observations is not None and n_observations < 1:
        raise ValueError(f"n_observations must be positive, got {n_observations}")
    log = read_carmen(path)
    front = log.front_scans()
    if not front:
        raise ValueError(f"{path}: the log has no front-laser scans")
    usable = [i for i, s in enumerate(front) if int(s.valid.sum()) >= min_points]
    poses = np.array([front[i].pose for i in usable]).reshape(len(usable), 3)
    if len(usable) == 0:
        raise ValueError(f"{path}: no laser scan has {min_points} valid readings")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{path}: some laser scans have no pose (RAWLASER lines); a corrected log is needed")
    sel = select_places(poses, n_places=n_places, radius=radius, min_separation=min_separation,
                        min_visits=min_visits, min_junction=min_junction)
    P = len(sel.centres)
    if P == 0:
        raise ValueError(
            f"{path}: no scan pose qualifies as a place (min_visits={min_visits}, min_junction={min_junction}, "
            f"radius={radius} m); lower them or raise the radius"
        )
    visits = _visits(sel.membership)
    edges = np.zeros((P, P), dtype=bool)
    for (k, _), (l, _) in zip(visits[:-1], visits[1:]):
        edges[k, l] = edges[l, k] = True
    generator = torch.Generator().manual_seed(int(seed))
    chosen: list[int] = []
    if walk == "log":
        for k, grp in visits:
            if per_visit == "all":
                chosen.extend(grp)
            else:
                dist = [np.hypot(*(poses[i, :2] - sel.centres[k])) for i in grp]
                chosen.append(grp[int(np.argmin(dist))])
    else:
        T = n_observations if n_observations is not None else max(20, 3 * P)
        if T < P:
            raise ValueError(f"n_observations={T} cannot visit all {P} places")
        pool = {k: [i for i in range(len(usable)) if sel.membership[i] == k] for k in range(P)}
        sizes = np.array([len(pool[k]) for k in range(P)])
        fallback = None
        for attempt in range(2000):
            places = [visits[0][0]]
            for t in range(1, T):
                nbrs = np.flatnonzero(edges[places[-1]])
                if len(nbrs) == 0:
                    raise ValueError(f"{path}: place {places[-1]} has no neighbour; the log visits only one place")
                places.append(int(nbrs[int(torch.randint(len(nbrs), (1,), generator=generator))]))
            if len(set(places)) == P:
                if np.all(np.bincount(places, minlength=P) <= sizes):
                    break
                fallback = fallback or places
        else:
            if fallback is None:
                raise ValueError(f"{path}: no walk of {T} steps in 2000 tries visits all {P} places; raise n_observations "
                                 f"or select fewer places (ignota map: --places N, or --walk log for the log's own visits)")
            places = fallback
        unused = {k: list(v) for k, v in pool.items()}
        for place in places:
            if not unused[place]:
                unused[place] = list(pool[place])
            j = int(torch.randint(len(unused[place]), (1,), generator=generator))
            chosen.append(unused[place].pop(j))
    chosen_arr = np.array(chosen, dtype=np.int64)
    labels = sel.membership[chosen_arr].astype(np.int64)
    obs_poses = poses[chosen_arr]
    odometry = synthesise_odometry(obs_poses[:, :2], generator, initial_heading=float(obs_poses[0, 2]))
    log_idx = np.array([usable[i] for i in chosen_arr], dtype=np.int64)
    meta = {
        "source": str(path),
        "walk": walk,
        "n_places_requested": n_places,
        "radius": radius,
        "min_separation": min_separation,
        "min_visits": min_visits,
        "min_junction": min_junction,
        "per_visit": per_visit if walk == "log" else None,
        "seed": int(seed),
        "scans_in_log": len(front),
        "observations": int(len(chosen_arr)),
        "places": int(P),
        "log_visits_per_place": sel.visits.tolist(),
        "scans_reused": bool(len(set(chosen)) < len(chosen)),
        "scans_per_place": np.bincount(sel.membership[sel.membership >= 0], minlength=P).tolist(),
        "odometry": "Algorithm 7.1 (turn sd 0.01/rad, forward sd 0.1/m, side sd 0.05/m)",
    }
    return RobotDataset(
        name=name or Path(path).name,
        scans=tuple(front[i] for i in log_idx),
        odometry=odometry,
        labels=labels,
        place_positions=sel.centres,
        poses=obs_poses,
        log_indices=log_idx,
        place_edges=edges,
        metadata=meta,
    )


def austin_dataset(robot_dir: str | os.PathLike | None = None, *, seed: int = 0, walk: str = "simulated", n_observations: int = 31,
                   radius: float = 1.5, n_places: int | None = 9, min_separation: float = 8.0) -> RobotDataset:
    """The Austin (ACES) data set of thesis 7.5.2: nine places chosen by :func:`select_places`
    from ``aces-corrected.log.gz`` (its corridor crossings and corners, 8 m apart), a simulated
    walk of 31 observations (the size of the author's subset) drawing real scans near each
    place, odometry by Algorithm 7.1. ``walk="log"`` uses the log's own 15 visits instead."""
    root = Path(robot_dir) if robot_dir is not None else _shared_robot_dir()
    return carmen_dataset(root / "aces-corrected.log.gz", name="austin", n_places=n_places, radius=radius,
                          min_separation=min_separation, walk=walk, n_observations=n_observations, seed=seed)


def csail_dataset(robot_dir: str | os.PathLike | None = None, *, seed: int = 0, walk: str = "simulated", n_observations: int | None = None,
                  n_places: int | None = None, radius: float = 1.5, min_separation: float = 8.0) -> RobotDataset:
    """The MIT CSAIL log through the same procedure (every qualifying place, 8 m apart)."""
    root = Path(robot_dir) if robot_dir is not None else _shared_robot_dir()
    return carmen_dataset(root / "csail-corrected.log.gz", name="csail", n_places=n_places, radius=radius,
                          min_separation=min_separation, walk=walk, n_observations=n_observations, seed=seed)


def _rigid_fit_2d(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Least-squares rotation angle and translation with ``dst ~ R src + t``; returns
    ``(angle, t, rms residual)``."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    ang = math.atan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a * b).sum())
    c, s = math.cos(ang), math.sin(ang)
    R = np.array([[c, -s], [s, c]])
    t = md - R @ ms
    res = dst - (src @ R.T + t)
    return ang, t, float(np.sqrt((res**2).sum(1).mean()))


def austin_subset_check(dataset: RobotDataset, subset_path: str | os.PathLike | None = None, *, cluster_radius: float = 4.0,
                        match_scans: bool = False, per_place: int = 2) -> dict:
    """Cross-check the chosen places against the author's 31-scan subset.

    The subset's poses are clustered (single linkage, ``cluster_radius``); the clusters with
    at least two scans are the author's places. Their centres are aligned to the dataset's
    place positions by the rigid transform minimising the squared distances, searched over
    assignments seeded by two anchor pairs (cluster 0 and one other cluster against every two
    places) and refined by optimal re-assignment until stable. Returns a JSON-ready
    dict: ``subset_places`` (clusters with >= 2 scans), ``assignment`` (cluster -> place),
    ``rms_residual`` (m), ``rotation`` (rad), ``translation``, ``cluster_sizes``.

    With ``match_scans`` the check is by content instead, independent of frames: the first scan
    of every cluster is matched (correlative, coarse grid: 0.1 m, 2 degrees) against up to
    ``per_place`` of the data set's scans at each place; ``scan_place`` gives each cluster's
    best-matching place, ``scan_errors`` the ``(clusters, places)`` matrix of least errors and
    ``scan_bijective`` whether distinct clusters found distinct places.
    """
    path = Path(subset_path) if subset_path is not None else _shared_robot_dir() / "austin-laser-points.txt"
    scans = read_austin_points(path)
    P = np.array([s.pose[:2] for s in scans])
    n = len(P)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if np.hypot(*(P[i] - P[j])) <= cluster_radius:
                parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    clusters = [g for g in sorted(groups.values(), key=lambda g: g[0]) if len(g) >= 2]
    centres = np.array([P[g].mean(0) for g in clusters])
    places = dataset.place_positions
    best = None
    a = 0  # the best alignment maps cluster 0 to some place: anchor it, try every other pair
    for b in range(len(places)):
        for c, d in itertools.product(range(len(centres)), range(len(places))):
            if c == a or d == b:
                continue
            assign = {a: b, c: d}
            for _ in range(10):
                src = centres[list(assign)]
                dst = places[list(assign.values())]
                ang, t, _ = _rigid_fit_2d(src, dst)
                R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
                moved = centres @ R.T + t
                cost = ((moved[:, None] - places[None]) ** 2).sum(-1)
                from scipy.optimize import linear_sum_assignment

                r, q = linear_sum_assignment(cost)
                new = dict(zip(r.tolist(), q.tolist()))
                if new == assign:
                    break
                assign = new
            ang, t, rms = _rigid_fit_2d(centres[list(assign)], places[list(assign.values())])
            if best is None or rms < best[0]:
                best = (rms, ang, t, dict(assign))
        if best is not None and best[0] < 1e-9:
            break
    rms, ang, t, assign = best
    extra: dict = {}
    if match_scans:
        from .scan_matching import CorrelativeTable, correlative_match

        errs = np.full((len(clusters), dataset.num_places), np.inf)
        for c, g in enumerate(clusters):
            probe = scans[g[0]].points()
            table = CorrelativeTable(probe, resolution=0.1, sigma=0.15, max_shift=2.5)
            for k in range(dataset.num_places):
                for i in [i for i in range(len(dataset)) if dataset.labels[i] == k][:per_place]:
                    r = correlative_match(probe, dataset.scans[i].points(), table=table, translation_window=2.5,
                                          rotation_step=math.radians(2.0))
                    errs[c, k] = min(errs[c, k], r.error)
        place = errs.argmin(1)
        extra = {"scan_place": place.tolist(), "scan_errors": errs.tolist(),
                 "scan_bijective": bool(len(set(place.tolist())) == len(clusters))}
    return {
        **extra,
        "subset_scans": n,
        "subset_places": len(clusters),
        "cluster_sizes": [len(g) for g in clusters],
        "cluster_members": clusters,
        "assignment": {int(k): int(v) for k, v in sorted(assign.items())},
        "rms_residual": rms,
        "rotation": ang,
        "translation": t.tolist(),
    }
