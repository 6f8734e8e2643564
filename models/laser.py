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
from typing import Sequence

import numpy as np
import torch

from .atomic import atomic_path
from .scan_matching import (
    CorrelativeTable,
    _pad,
    correlative_match,
    idc_batch,
    match_error,
)
from .sensors import Sensor

__all__ = ["LaserSensor", "MatchErrors", "default_cache_dir", "pairwise_match_errors"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
METHODS = ("idc", "correlative")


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
    **options,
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
    **options
        Passed to :func:`~ignota.models.scan_matching.idc_batch` or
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
    settings = dict(options, max_distance=max_distance)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"match-{method}-{_key(sets, method, settings, initial)}.npz"
        if path.exists():
            with np.load(path) as z:
                return MatchErrors(z["errors"], z["transforms"], z["matched_fraction"], method, settings)
    errors = np.zeros((T, T))
    transforms = np.zeros((T, T, 3))
    frac = np.ones((T, T))
    pairs = [(i, j) for i in range(T) for j in range(T) if i != j]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(pairs), desc=f"{method} matches", leave=False)
    if method == "idc":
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
                if i == j:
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

    def prepare(self, observations) -> dict:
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

    def num_observations(self, data) -> int:
        return int(len(data["d"]))

    def empty_stats(self, data, capacity: int) -> dict:
        T = len(data["d"])
        return {"sum": np.zeros((capacity, T)), "sum_sq": np.zeros((capacity, T)), "n": np.zeros(capacity)}

    def add(self, stats, data, place, t):
        row = data["d"][t]  # e_{t m} for every m: symmetric, or the row of matches against t
        stats["sum"][place] += row
        stats["sum_sq"][place] += row * row
        stats["n"][place] += 1.0

    def remove(self, stats, data, place, t):
        row = data["d"][t]
        stats["sum"][place] -= row
        stats["sum_sq"][place] -= row * row
        stats["n"][place] -= 1.0

    def _log_normal(self, e, s):
        return -_LOG_SQRT_2PI - math.log(s) - 0.5 * (e / s) ** 2

    def log_predictive(self, stats, data, t) -> np.ndarray:
        s = data["s"]
        n = stats["n"]
        empty = self._log_normal(s, s)
        if self.combine == "mean":
            avg = stats["sum"][:, t] / np.maximum(n, 1.0)
            return np.where(n > 0.5, self._log_normal(avg, s), empty)
        return empty - 0.5 * (stats["sum_sq"][:, t] - n * s * s) / (s * s)

    def log_marginal(self, data, indices) -> float:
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
