"""The laser range-finder sensor model of thesis 7.3.1, built on scan matching.

The thesis turns scan matches into a probability thus: the squared error of a match is
normalised by the number of corresponding points; the normalised error is modelled as a
zero-mean Gaussian whose standard deviation is computed from all inter-scan errors; the
probability of a scan belonging to a place is that Gaussian's density at the *average* error
between the scan and the scans already at the place, and an empty place uses the standard
deviation itself as the error. :class:`LaserSensor` implements this against the
:class:`~ignota.models.sensors.Sensor` interface, with the matcher selectable
(:func:`pairwise_match_errors`: ``"idc"``, the thesis' Iterative Dual Correspondence, or
``"correlative"``, Olson's correlative matching, the thesis' "better choice").

Every Gibbs step asks for the match errors between one scan and the scans at each place, so
the full pairwise matrix is computed once per data set (:func:`pairwise_match_errors`,
optionally cached on disk) and the sensor keeps, per place, the sums of the errors from each
scan to the place's members: adding or removing a scan is O(T), a predictive O(places).

This predictive is *not* the chain-rule increment of any marginal likelihood (it depends on
the order in which scans arrive only through an average, and is a density of an error, not of
a scan), so a Gibbs sampler using it targets no well-defined joint distribution; that is the
thesis' model, kept as the default (``combine="mean"``). ``combine="sum"`` is a consistent
alternative: the place's factor is ``exp(sum over pairs of psi(e_ij))`` with ``psi(e) =
log N(e; 0, s) - log N(s; 0, s)``, whose increments are the thesis' comparison of an error with
``s`` summed over members instead of averaged, and for which the sampler is exact (see
docs/deviations.md, Chapter 7).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

from .atomic import atomic_path
from .scan_matching import (
    CorrelativeTable,
    _pad,
    correlative_batch,
    correlative_match,
    idc_batch,
    match_error,
    match_error_batch,
)
from .sensors import Sensor

__all__ = ["LaserSensor", "MatchErrors", "default_cache_dir", "odometry_candidates", "pairwise_match_errors"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
METHODS = ("idc", "correlative")

#: settings of the batched correlative matcher (:func:`~ignota.models.scan_matching.correlative_batch`)
#: used by :func:`pairwise_match_errors` unless overridden: a 0.1 m / 1 degree grid over
#: +-2 m and the whole circle, blocks scored every 4 degrees, scans decimated to 0.1 m, tables
#: of the reference points within 15 m; ``refine=True`` polishes each grid optimum by IDC on the
#: full scans, batched (on the Austin set it doubled the time and moved the mean within- and
#: between-place errors by 0.001; docs/deviations.md, Chapter 7: the batched front end)
BATCH_DEFAULTS = {
    "translation_window": 2.0,
    "rotation_step": math.radians(1.0),
    "coarse_rotation_step": math.radians(4.0),
    "resolution": 0.1,
    "sigma": 0.15,
    "block": 4,
    "candidates": 32,
    "spacing": 0.1,
    "max_range": 15.0,
    "refine": False,
}

#: the IDC polish of a grid optimum (as :func:`~ignota.models.scan_matching.correlative_match`'s)
_POLISH = dict(max_iterations=20, tol=1e-3, window=0.05, min_window=0.01, outlier=0.5, min_outlier=0.2)


@dataclass(frozen=True)
class MatchErrors:
    """Pairwise scan-match results of a data set.

    Attributes
    ----------
    errors : numpy.ndarray, shape ``(T, T)``
        ``errors[i, j]``: match error (m^2) of scan ``j`` matched against reference scan ``i``
        (0 on the diagonal).
    transforms : numpy.ndarray, shape ``(T, T, 3)``
        The transforms found, scan ``j``'s frame to scan ``i``'s.
    matched_fraction : numpy.ndarray, shape ``(T, T)``
    method : str
    options : dict
        The matcher's settings.
    """

    errors: np.ndarray
    transforms: np.ndarray
    matched_fraction: np.ndarray
    method: str
    options: dict = field(default_factory=dict)

    def symmetric(self) -> np.ndarray:
        """``(errors + errors.T) / 2``, shape ``(T, T)``."""
        return 0.5 * (self.errors + self.errors.T)


def _load_cached_matches(path: Path, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The cached ``(errors, transforms, matched_fraction)`` of ``T`` scans, or None (and the
    entry is recomputed) when the file is damaged, truncated or holds the wrong shapes or
    non-finite values. Never unpickles (``allow_pickle=False``)."""
    import zipfile

    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:  # our handle: closed even when np.load fails
            arrays = (np.asarray(z["errors"], dtype=np.float64), np.asarray(z["transforms"], dtype=np.float64),
                      np.asarray(z["matched_fraction"], dtype=np.float64))
    except (OSError, ValueError, KeyError, EOFError, TypeError, AttributeError, zipfile.BadZipFile) as error:
        import logging

        logging.getLogger(__name__).warning("scan-match cache %s is unreadable (%s); recomputing", path, error)
        return None
    errors, transforms, frac = arrays
    ok = (errors.shape == (T, T) and transforms.shape == (T, T, 3) and frac.shape == (T, T)
          and all(np.isfinite(a).all() for a in arrays) and bool(((frac >= 0) & (frac <= 1)).all()))
    if not ok:
        import logging

        logging.getLogger(__name__).warning("scan-match cache %s holds wrong shapes or values; recomputing", path)
        return None
    return errors, transforms, frac


def default_cache_dir() -> Path:
    """Where match matrices are cached by default: ``$IGNOTA_CACHE/scan_matching``, else
    ``~/.cache/ignota/scan_matching``."""
    root = os.environ.get("IGNOTA_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "ignota") / "scan_matching"


def _key(point_sets, method, options, initial) -> str:
    h = hashlib.sha1()
    h.update(method.encode())
    h.update(json.dumps(options, sort_keys=True).encode())
    for p in point_sets:
        h.update(np.ascontiguousarray(p, dtype=np.float64).tobytes())
        h.update(b"|")
    if initial is not None:
        h.update(np.ascontiguousarray(initial, dtype=np.float64).tobytes())
    return h.hexdigest()[:20]


def pairwise_match_errors(
    point_sets: Sequence[np.ndarray],
    method: str = "idc",
    *,
    initial: np.ndarray | None = None,
    max_distance: float = 1.0,
    cache_dir: str | Path | None = None,
    progress: bool = False,
    device: str | torch.device = "cpu",
    batch: int = 128,
    batched: bool = True,
    symmetric_search: bool = True,
    candidates: np.ndarray | None = None,
    **options: Any,
) -> MatchErrors:
    """Match every ordered pair of scans (thesis 7.3.1: the author also computed the full,
    asymmetric matrix).

    Parameters
    ----------
    point_sets : sequence of T arrays, each ``(n_t, 2)``
        Scan end points in their laser frames, ordered by bearing (``LaserScan.points()``).
    method : {"idc", "correlative"}
    initial : numpy.ndarray, shape ``(T, T, 3)``, optional
        Initial guesses (IDC) or search-window centres (correlative), e.g. from odometry;
        default the identity.
    max_distance : float
        Truncation distance of the match error (:func:`~ignota.models.scan_matching.match_error`).
    cache_dir : path, optional
        Store the result there (``npz``, keyed by a hash of the scans and settings) and reuse it.
    progress : bool
        Show a tqdm bar.
    device : torch device
    batch : int
        Pairs per IDC batch.
    batched : bool
        Correlative only: match all pairs together with
        :func:`~ignota.models.scan_matching.correlative_batch` (settings :data:`BATCH_DEFAULTS`,
        overridden by ``options``); ``False`` runs :func:`correlative_match` pair by pair (the
        earlier front end, kept as the benchmarks' baseline).
    candidates : numpy.ndarray of bool, shape ``(T, T)``, optional
        A candidate filter: only pairs ``(i, j)`` with ``candidates[i, j]`` (or, under
        ``symmetric_search``, ``candidates[j, i]``) are matched; every other pair gets the
        largest error the truncation allows, ``max_distance**2`` ("no correspondence"),
        matched fraction 0 and a zero transform. :func:`odometry_candidates` builds one.
        Matched pairs get exactly the values of the unfiltered matrix.
    symmetric_search : bool
        Batched correlative only: search each unordered pair once, scan ``j`` against reference
        ``i < j``, and take the reverse transform as its inverse; the directed errors of both
        orders are still computed, each against its own reference.
    **options
        Passed to :func:`~ignota.models.scan_matching.idc_batch`,
        :func:`~ignota.models.scan_matching.correlative_batch` or
        :func:`~ignota.models.scan_matching.correlative_match`.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    sets = [np.asarray(p, dtype=np.float64) for p in point_sets]
    T = len(sets)
    if T == 0:
        raise ValueError("pairwise_match_errors needs at least one scan")
    for t, p in enumerate(sets):
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
            raise ValueError(f"scan {t}: points must have shape (n, 2) with n >= 3, got {p.shape}")
    if initial is not None:
        initial = np.asarray(initial, dtype=np.float64)
        if initial.shape != (T, T, 3):
            raise ValueError(f"initial must have shape ({T}, {T}, 3), got {initial.shape}")
    if method == "correlative" and batched:
        options = {**BATCH_DEFAULTS, **options}
    settings = dict(options, max_distance=max_distance)
    if candidates is not None:
        candidates = np.asarray(candidates, dtype=bool)
        if candidates.shape != (T, T):
            raise ValueError(f"candidates must be a ({T}, {T}) boolean matrix, got shape {candidates.shape}")
        candidates = candidates | candidates.T
        settings["candidates"] = hashlib.sha1(np.packbits(candidates).tobytes()).hexdigest()[:16]
    if method == "correlative":
        settings.update(batched=bool(batched), symmetric_search=bool(symmetric_search and batched))
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"match-{method}-{_key(sets, method, settings, initial)}.npz"
        if path.exists():
            cached = _load_cached_matches(path, T)
            if cached is not None:
                return MatchErrors(*cached, method, settings)
    errors = np.zeros((T, T))
    transforms = np.zeros((T, T, 3))
    frac = np.ones((T, T))
    pairs = [(i, j) for i in range(T) for j in range(T) if i != j and (candidates is None or candidates[i, j])]
    if candidates is not None:
        skipped = ~candidates & ~np.eye(T, dtype=bool)
        errors[skipped], frac[skipped] = max_distance * max_distance, 0.0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(pairs), desc=f"{method} matches", leave=False)
    if method == "correlative" and batched:
        search = pairs if not symmetric_search else [(i, j) for i, j in pairs if i < j]
        init = None if initial is None else np.array([initial[i, j] for i, j in search]).reshape(len(search), 3)
        if bar is not None and symmetric_search:
            bar.total = len(search)
            bar.refresh()
        search_opts = {k: v for k, v in options.items() if k != "refine"}
        out, _, _ = correlative_batch(sets, sets, search, init, device=device,
                                      progress=None if bar is None else bar.update, **search_opts)
        if options.get("refine", False):
            for s in range(0, len(search), batch):
                chunk = search[s : s + batch]
                R, Rm = _pad([sets[i] for i, _ in chunk], device, torch.float64)
                S, Sm = _pad([sets[j] for _, j in chunk], device, torch.float64)
                T0 = torch.as_tensor(out[s : s + batch], dtype=torch.float64, device=device)
                out[s : s + batch] = idc_batch(R, Rm, S, Sm, T0, **_POLISH)[0].cpu().numpy()
        directed = list(search) + ([(j, i) for i, j in search] if symmetric_search else [])
        found = np.concatenate([out, np.array([_inverse(tr) for tr in out]).reshape(-1, 3)]) if symmetric_search else out
        err, fr = match_error_batch(sets, sets, directed, found, max_distance, device=device)
        for (i, j), tr, e, f in zip(directed, found, err, fr):
            transforms[i, j], errors[i, j], frac[i, j] = tr, e, f
    elif method == "idc":
        for s in range(0, len(pairs), batch):
            chunk = pairs[s : s + batch]
            R, Rm = _pad([sets[i] for i, _ in chunk], device, torch.float64)
            S, Sm = _pad([sets[j] for _, j in chunk], device, torch.float64)
            init = None
            if initial is not None:
                init = torch.as_tensor(np.array([initial[i, j] for i, j in chunk]), device=device)
            out, _, _ = idc_batch(R, Rm, S, Sm, init, **options)
            out = out.cpu().numpy()
            for (i, j), tr in zip(chunk, out):
                transforms[i, j] = tr
                errors[i, j], frac[i, j] = match_error(sets[i], sets[j], tr, max_distance)
            if bar is not None:
                bar.update(len(chunk))
    else:
        table_keys = ("resolution", "sigma", "coarse_factor", "levels")
        table_opts = {k: options[k] for k in table_keys if k in options}
        search = {k: v for k, v in options.items() if k not in table_keys}
        window = float(search.get("translation_window", 2.0))
        for i in range(T):
            table = CorrelativeTable(sets[i], max_shift=window, device=device, **table_opts)
            for j in range(T):
                if i == j or (candidates is not None and not candidates[i, j]):
                    continue
                init = (0.0, 0.0, 0.0) if initial is None else initial[i, j]
                r = correlative_match(
                    sets[i], sets[j], init, table=table, max_distance=max_distance, device=device, **search
                )
                transforms[i, j], errors[i, j], frac[i, j] = r.transform, r.error, r.matched_fraction
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    result = MatchErrors(errors, transforms, frac, method, settings)
    if path is not None:
        with atomic_path(path, suffix=".npz", make_parents=True) as tmp:
            np.savez(tmp, errors=errors, transforms=transforms, matched_fraction=frac)
    return result


def odometry_candidates(odometry: ArrayLike, gate: float) -> np.ndarray:
    """The odometry-consistent candidate filter: pairs whose odometry positions ``(T, 2)`` lie
    within ``gate`` metres of each other, a ``(T, T)`` boolean matrix for
    :func:`pairwise_match_errors`. Odometry drifts, so the gate must exceed the drift between
    visits (on the shared logs' simulated walks the farthest same-place pair is 18 m apart on
    ACES and 9 m on CSAIL)."""
    p = np.asarray(odometry, dtype=np.float64)[:, :2]
    if not gate > 0:
        raise ValueError(f"odometry_candidates: gate must be positive, got {gate}")
    return np.linalg.norm(p[:, None] - p[None], axis=-1) <= gate


def _inverse(T) -> np.ndarray:
    """The inverse rigid transform of ``(dx, dy, dtheta)``."""
    c, s = math.cos(T[2]), math.sin(T[2])
    return np.array([-(c * T[0] + s * T[1]), s * T[0] - c * T[1], -T[2]])


class LaserSensor(Sensor):
    """Laser range finder via scan matching (thesis 7.3.1), on precomputed match errors.

    Observations are a :class:`MatchErrors` (or a ``(T, T)`` error matrix) for the data set's
    ``T`` scans; ``prepare`` symmetrises it and fixes the Gaussian's scale ``s``.

    Parameters
    ----------
    combine : {"mean", "sum"}
        ``"mean"`` (thesis): ``log p(x_t | place) = log N(mean_m e_mt; 0, s)`` over the place's
        members ``m``, and ``log N(s; 0, s)`` for an empty place. ``"sum"``: ``log N(s; 0, s) +
        sum_m psi(e_mt)`` with ``psi(e) = -(e^2 - s^2) / (2 s^2)``, the chain-rule increment of
        a well-defined joint (module docstring).
    scale : {"std", "rms", "mean"} or float
        ``s``: the standard deviation of the off-diagonal errors (the thesis' text), their root
        mean square (the zero-mean Gaussian's maximum-likelihood scale), the mean of all
        entries including the diagonal (the author's code, ``error-cache.ss``), or a number.
    symmetric : bool
        Use ``(e_ij + e_ji) / 2`` (default) instead of the directed error ``e_mt`` of scan ``t``
        matched against member ``m``.
    """

    name = "laser"

    def __init__(self, combine: str = "mean", scale: str | float = "std", symmetric: bool = True):
        if combine not in ("mean", "sum"):
            raise ValueError(f"LaserSensor: combine must be 'mean' or 'sum', got {combine!r}")
        if isinstance(scale, str):
            if scale not in ("std", "rms", "mean"):
                raise ValueError(f"LaserSensor: scale must be 'std', 'rms', 'mean' or a number, got {scale!r}")
        elif not (float(scale) > 0):
            raise ValueError(f"LaserSensor: a numeric scale must be positive, got {scale!r}")
        self.combine, self.scale, self.symmetric = combine, scale, bool(symmetric)

    def prepare(self, observations: MatchErrors | np.ndarray | torch.Tensor) -> dict[str, Any]:
        if isinstance(observations, MatchErrors):
            e = observations.errors
        else:
            e = np.asarray(observations.cpu().numpy() if isinstance(observations, torch.Tensor) else observations,
                           dtype=np.float64)
        if e.ndim != 2 or e.shape[0] != e.shape[1]:
            raise ValueError(f"LaserSensor: observations must be a square (T, T) match-error matrix, got {e.shape}")
        if not np.all(np.isfinite(e)) or np.any(e < 0):
            bad = np.argwhere(~np.isfinite(e) | (e < 0))[0]
            raise ValueError(f"LaserSensor: match error [{bad[0]}, {bad[1]}] = {e[tuple(bad)]} is not a finite non-negative number")
        d = 0.5 * (e + e.T) if self.symmetric else e.copy()
        np.fill_diagonal(d, 0.0)
        T = len(d)
        off = d[~np.eye(T, dtype=bool)]
        if isinstance(self.scale, str):
            if T < 2:
                raise ValueError("LaserSensor: a data-derived scale needs at least two scans")
            s = {"std": off.std(), "rms": math.sqrt(float((off**2).mean())), "mean": d.mean()}[self.scale]
        else:
            s = float(self.scale)
        if not s > 0:
            raise ValueError(f"LaserSensor: the scale computed from the errors is {s}; all scans match perfectly?")
        return {"d": d, "s": float(s)}

    def num_observations(self, data: dict[str, Any]) -> int:
        return int(len(data["d"]))

    def empty_stats(self, data: dict[str, Any], capacity: int) -> dict[str, np.ndarray]:
        T = len(data["d"])
        return {"sum": np.zeros((capacity, T)), "sum_sq": np.zeros((capacity, T)), "n": np.zeros(capacity)}

    def add(self, stats: dict[str, np.ndarray], data: dict[str, Any], place: int, t: int) -> None:
        row = data["d"][t]  # e_{t m} for every m: symmetric, or the row of matches against t
        stats["sum"][place] += row
        stats["sum_sq"][place] += row * row
        stats["n"][place] += 1.0

    def remove(self, stats: dict[str, np.ndarray], data: dict[str, Any], place: int, t: int) -> None:
        row = data["d"][t]
        stats["sum"][place] -= row
        stats["sum_sq"][place] -= row * row
        stats["n"][place] -= 1.0

    def _log_normal(self, e, s):
        return -_LOG_SQRT_2PI - math.log(s) - 0.5 * (e / s) ** 2

    def log_predictive(self, stats: dict[str, np.ndarray], data: dict[str, Any], t: int) -> np.ndarray:
        s = data["s"]
        n = stats["n"]
        empty = self._log_normal(s, s)
        if self.combine == "mean":
            avg = stats["sum"][:, t] / np.maximum(n, 1.0)
            return np.where(n > 0.5, self._log_normal(avg, s), empty)
        return empty - 0.5 * (stats["sum_sq"][:, t] - n * s * s) / (s * s)

    def log_marginal(self, data: dict[str, Any], indices: Sequence[int]) -> float:
        """``"sum"``: the joint factor of a place (order-free). ``"mean"``: the product of the
        thesis' predictives with the scans added in the given order (order-dependent: the
        thesis' model has no marginal)."""
        idx = [int(i) for i in indices]
        s, d = data["s"], data["d"]
        total = 0.0
        for k, t in enumerate(idx):
            if k == 0:
                total += self._log_normal(s, s)
            elif self.combine == "mean":
                total += self._log_normal(float(d[idx[:k], t].mean()), s)
            else:
                e = d[idx[:k], t]
                total += self._log_normal(s, s) - 0.5 * float((e * e - s * s).sum()) / (s * s)
        return float(total)
