"""Laser scan matching: Iterative Dual Correspondence and correlative scan matching (thesis 7.3.1).

Both matchers find the rigid transform ``T = (dx, dy, dtheta)`` that carries the points of a
*new* scan into the frame of a *reference* scan, ``p_ref = R(dtheta) p_new + (dx, dy)``, and
report the match error the laser sensor model uses (:func:`match_error`). Points are the
Cartesian end points of a scan's valid readings in its own laser frame, ordered by bearing,
shape ``(n, 2)`` (``LaserScan.points()``). The pose of scan ``b`` relative to scan ``a``,
:func:`relative_pose`, is the transform a perfect matcher returns.

- :func:`idc` -- Iterative Dual Correspondence (Lu and Milios 1997), as the thesis used it.
  Each iteration pairs every new point with (i) the closest point on the reference polyline
  (closest-point rule; the reference's consecutive points joined by segments unless they are
  more than ``gap`` apart) and (ii) the reference point, within an angular window ``B_w``
  around its bearing, whose range is closest to its own (matching-range-point rule); each set
  of pairs gives a least-squares rigid transform, and the update takes the translation of the
  first and the rotation of the second. Pairs farther apart than an outlier distance that
  shrinks with the iterations are dropped; the window shrinks as
  ``B_w(k) = max(B_w0 exp(-k / tau), B_min)``. It stops when the update is below ``tol``.
  :func:`idc_batch` runs many pairs at once on padded tensors (CPU or CUDA).
- :func:`correlative_match` -- correlative scan matching (Olson 2009): the reference scan is
  rasterised into a lookup table ``L[c] = max_k exp(-|c - p_k|^2 / (2 sigma^2))``; every
  transform on a ``(dtheta, dx, dy)`` grid scores ``sum_i L[cell(T p_i)]``, and the best is
  found exactly by Olson's multi-resolution branch and bound: a coarse table whose cells hold
  the maximum of the fine table over the ``k x k`` block of translations they stand for bounds
  every fine score in that block, so coarse candidates are expanded best-first until no bound
  beats the best fine score (three levels, blocks of 16, 4 and 1 cells, by default).
  Optionally refined by IDC from the grid optimum.

The match error (thesis: "the squared error between scans normalised by the number of
corresponding points") is the mean over the new scan's points of the squared distance to the
closest reference point, each term truncated at ``max_distance**2`` so that points with no
counterpart (seen from one scan only) cost the same fixed amount instead of being dropped;
dropping them would let a match with few correspondences look better than one with many,
which is the bias the thesis' normalisation is meant to remove. The author's own code does
the same with a fixed penalty (see docs/deviations.md, Chapter 7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import torch

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = [
    "CorrelativeTable",
    "MatchResult",
    "compose",
    "correlative_batch",
    "correlative_match",
    "decimate",
    "idc",
    "idc_batch",
    "match_error",
    "match_error_batch",
    "relative_pose",
    "transform_points",
]


@dataclass(frozen=True)
class MatchResult:
    """Result of matching a new scan against a reference scan.

    Attributes
    ----------
    transform : numpy.ndarray, shape ``(3,)``
        ``(dx, dy, dtheta)``, new-scan frame to reference frame.
    error : float
        Truncated mean squared closest-point distance after the match (:func:`match_error`).
    matched_fraction : float
        Fraction of the new scan's points within ``max_distance`` of a reference point.
    iterations : int
        IDC iterations used (0 for correlative matching without refinement).
    converged : bool
        IDC: the update fell below ``tol``. Correlative: always true (the search is exhaustive).
    score : float
        Correlative score of the transform (NaN for IDC).
    """

    transform: np.ndarray
    error: float
    matched_fraction: float
    iterations: int
    converged: bool
    score: float = math.nan


def _wrap(a):
    """Wrap angles to ``[-pi, pi)`` (numpy or torch)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def relative_pose(reference_pose: ArrayLike, new_pose: ArrayLike) -> np.ndarray:
    """The transform ``(dx, dy, dtheta)`` taking points of a scan taken at ``new_pose`` into
    the frame of a scan taken at ``reference_pose`` (world poses ``(x, y, theta)``), ``(3,)``."""
    xr, yr, tr = (float(v) for v in reference_pose)
    xn, yn, tn = (float(v) for v in new_pose)
    c, s = math.cos(tr), math.sin(tr)
    dx, dy = xn - xr, yn - yr
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(_wrap(tn - tr))])


def compose(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Compose transforms: apply ``b`` then ``a`` (``p -> R_a (R_b p + t_b) + t_a``), ``(3,)``."""
    ca, sa = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [a[0] + ca * b[0] - sa * b[1], a[1] + sa * b[0] + ca * b[1], float(_wrap(a[2] + b[2]))]
    )


def transform_points(points: ArrayLike, transform: ArrayLike) -> np.ndarray:
    """``R(dtheta) p + (dx, dy)`` for points ``(n, 2)``; returns ``(n, 2)``."""
    p = np.asarray(points, dtype=np.float64)
    dx, dy, th = (float(v) for v in transform)
    c, s = math.cos(th), math.sin(th)
    return np.stack([c * p[:, 0] - s * p[:, 1] + dx, s * p[:, 0] + c * p[:, 1] + dy], axis=-1)


def _check_points(points, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name} must have shape (n, 2), got {p.shape}")
    if p.shape[0] < 3:
        raise ValueError(f"{name} needs at least 3 points to match, got {p.shape[0]}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return p


def _pad(point_sets: list[np.ndarray], device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(len(p) for p in point_sets)
    out = torch.zeros(len(point_sets), n, 2, dtype=dtype, device=device)
    mask = torch.zeros(len(point_sets), n, dtype=torch.bool, device=device)
    for i, p in enumerate(point_sets):
        out[i, : len(p)] = torch.as_tensor(p, dtype=dtype, device=device)
        mask[i, : len(p)] = True
    return out, mask


def _apply(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Apply transforms ``T (B, 3)`` to points ``p (B, n, 2)``."""
    c, s = torch.cos(T[:, 2])[:, None], torch.sin(T[:, 2])[:, None]
    x, y = p[..., 0], p[..., 1]
    return torch.stack([c * x - s * y + T[:, 0:1], s * x + c * y + T[:, 1:2]], dim=-1)


def _rigid_fit(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least-squares rigid transform ``dst ~ R src + t`` per batch (closed form in 2-D).

    ``src, dst (B, n, 2)``, ``w (B, n)``; returns ``(angle (B,), t (B, 2))`` and the identity
    where no weight is positive."""
    wsum = w.sum(-1)
    safe = wsum.clamp_min(1e-12)[:, None]
    ms = (w[..., None] * src).sum(1) / safe
    md = (w[..., None] * dst).sum(1) / safe
    a, b = src - ms[:, None], dst - md[:, None]
    sxx = (w * (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1])).sum(-1)
    sxy = (w * (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])).sum(-1)
    angle = torch.atan2(sxy, sxx)
    c, s = torch.cos(angle), torch.sin(angle)
    t = md - torch.stack([c * ms[:, 0] - s * ms[:, 1], s * ms[:, 0] + c * ms[:, 1]], -1)
    ok = wsum > 0
    angle = torch.where(ok, angle, torch.zeros_like(angle))
    t = torch.where(ok[:, None], t, torch.zeros_like(t))
    return angle, t


@dataclass(frozen=True)
class _Reference:
    """What IDC needs of a padded batch of reference scans, computed once per match."""

    points: torch.Tensor  # (B, m, 2)
    mask: torch.Tensor  # (B, m)
    sq: torch.Tensor  # (B, m) squared norms (inf where padded)
    ranges: torch.Tensor  # (B, m)
    bearings: torch.Tensor  # (B, m)
    seg_ok: torch.Tensor  # (B, m + 1): segment k joins points k - 1 and k (0 and m never)


def _reference(ref: torch.Tensor, mask: torch.Tensor, gap: float) -> _Reference:
    inf = torch.full_like(ref[..., 0], math.inf)
    sq = torch.where(mask, (ref**2).sum(-1), inf)
    ab = ref[:, 1:] - ref[:, :-1]
    len2 = (ab**2).sum(-1)
    ok = mask[:, :-1] & mask[:, 1:] & (len2 <= gap * gap) & (len2 > 0)
    false = torch.zeros_like(mask[:, :1])
    return _Reference(
        ref, mask, sq, torch.linalg.norm(ref, dim=-1), torch.atan2(ref[..., 1], ref[..., 0]),
        torch.cat([false, ok, false], 1),
    )


def _closest_on_polyline(q: torch.Tensor, R: _Reference) -> tuple[torch.Tensor, torch.Tensor]:
    """Closest-point rule: for each query point ``q (B, n, 2)`` the closest point on the
    reference polyline, searched on the two segments at the nearest reference point (and the
    point itself). Returns ``(closest (B, n, 2), squared distance (B, n))``."""
    d2 = (q**2).sum(-1)[..., None] + R.sq[:, None, :] - 2.0 * torch.bmm(q, R.points.transpose(1, 2))
    best_d2, k = d2.clamp_min(0.0).min(-1)  # nearest vertex (B, n)
    m = R.points.shape[1]
    gather = lambda idx: torch.gather(R.points, 1, idx.clamp(0, m - 1)[..., None].expand(-1, -1, 2))  # noqa: E731
    best = gather(k)
    for lo in (k - 1, k):  # segment (lo, lo + 1)
        ok = torch.gather(R.seg_ok, 1, (lo + 1).clamp(0, m))
        a, b = gather(lo), gather(lo + 1)
        ab = b - a
        t = (((q - a) * ab).sum(-1) / (ab**2).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
        proj = a + t[..., None] * ab
        sd2 = ((q - proj) ** 2).sum(-1)
        use = ok & (sd2 < best_d2)
        best = torch.where(use[..., None], proj, best)
        best_d2 = torch.where(use, sd2, best_d2)
    return best, best_d2


def _matching_range_points(q: torch.Tensor, R: _Reference, window: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Matching-range-point rule: for each query point (polar ``(r, phi)`` about the reference
    origin) the reference point with bearing within ``window`` of ``phi`` whose range is closest
    to ``r``. Returns ``(matches (B, n, 2), found (B, n) bool)``."""
    rq = torch.linalg.norm(q, dim=-1)
    pq = torch.atan2(q[..., 1], q[..., 0])
    dphi = _wrap(R.bearings[:, None, :] - pq[:, :, None]).abs()
    cost = (R.ranges[:, None, :] - rq[:, :, None]).abs()
    cost = cost.masked_fill(~((dphi <= window) & R.mask[:, None, :]), math.inf)
    c, idx = cost.min(-1)
    return torch.gather(R.points, 1, idx[..., None].expand(-1, -1, 2)), torch.isfinite(c)


def idc_batch(
    reference: torch.Tensor,
    reference_mask: torch.Tensor,
    scan: torch.Tensor,
    scan_mask: torch.Tensor,
    initial: torch.Tensor | None = None,
    *,
    max_iterations: int = 60,
    tol: float = 1e-4,
    window: float = 0.35,
    min_window: float = 0.02,
    window_decay: float = 10.0,
    outlier: float = 2.0,
    min_outlier: float = 0.3,
    gap: float = 1.0,
    dual: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Iterative Dual Correspondence on a batch of scan pairs (Lu and Milios 1997; thesis 7.3.1).

    Parameters
    ----------
    reference, scan : torch.Tensor, shape ``(B, m, 2)`` and ``(B, n, 2)``
        Padded point sets (laser frames), ordered by bearing.
    reference_mask, scan_mask : torch.Tensor of bool, shape ``(B, m)`` and ``(B, n)``
    initial : torch.Tensor, shape ``(B, 3)``, optional
        Initial transforms (default the identity).
    max_iterations, tol
        Stop after ``max_iterations`` or once ``|d dx|, |d dy|, |d dtheta| < tol``.
    window, min_window, window_decay
        Matching-range-point window ``max(window exp(-k / window_decay), min_window)`` (rad).
    outlier, min_outlier
        Pairs farther apart than ``max(outlier exp(-k / window_decay), min_outlier)`` (m) are
        dropped.
    gap : float
        Consecutive reference points farther apart than this are not joined by a segment.
    dual : bool
        ``False`` drops the matching-range-point rule and takes the rotation from the
        closest-point pairs too: plain point-to-polyline ICP (for comparison).

    Returns
    -------
    transform : torch.Tensor, shape ``(B, 3)``
    iterations : torch.Tensor of int, shape ``(B,)``
    converged : torch.Tensor of bool, shape ``(B,)``
    """
    B = reference.shape[0]
    T = (
        torch.zeros(B, 3, dtype=reference.dtype, device=reference.device)
        if initial is None
        else initial.to(reference).clone()
    )
    active = torch.ones(B, dtype=torch.bool, device=reference.device)
    iterations = torch.zeros(B, dtype=torch.long, device=reference.device)
    for k in range(max_iterations):
        if not bool(active.any()):
            break
        w_k = max(window * math.exp(-k / window_decay), min_window)
        o_k = max(outlier * math.exp(-k / window_decay), min_outlier)
        idx = active.nonzero().squeeze(-1)
        if k == 0 or len(idx) < len(Rb.points):
            Rb = _reference(reference[idx], reference_mask[idx], gap)
            sc, sm = scan[idx], scan_mask[idx]
        Ta = T[idx]
        q = _apply(Ta, sc)
        cp, cp_d2 = _closest_on_polyline(q, Rb)
        w_cp = (sm & (cp_d2 <= o_k * o_k)).to(q.dtype)
        mrp, found = _matching_range_points(q, Rb, w_k)
        mrp_d2 = ((mrp - q) ** 2).sum(-1)
        w_mrp = (sm & found & (mrp_d2 <= o_k * o_k)).to(q.dtype)
        # Least-squares increments in the reference frame: q -> R(dth) q + dt.
        a_cp, t_cp = _rigid_fit(q, cp, w_cp)
        a_mrp, _ = _rigid_fit(q, mrp, w_mrp)
        # Rotation from the matching-range rule, translation from the closest-point rule (Lu
        # and Milios 1997): the translation is the closest-point pairs' least-squares
        # translation given that rotation (it aligns their centroids).
        has_mrp = (w_mrp.sum(-1) > 2) & dual
        dth = torch.where(has_mrp, a_mrp, a_cp)
        wsum = w_cp.sum(-1).clamp_min(1e-12)[:, None]
        cq = (w_cp[..., None] * q).sum(1) / wsum
        cc = (w_cp[..., None] * cp).sum(1) / wsum
        c, s = torch.cos(dth), torch.sin(dth)
        rot_cq = torch.stack([c * cq[:, 0] - s * cq[:, 1], s * cq[:, 0] + c * cq[:, 1]], -1)
        dt = torch.where((w_cp.sum(-1) > 0)[:, None], cc - rot_cq, t_cp)
        step = torch.cat([dt, dth[:, None]], -1)
        # Compose the increment with the current estimate: p -> R(dth)(R(th) p + t) + dt.
        new_t = torch.stack(
            [c * Ta[:, 0] - s * Ta[:, 1] + dt[:, 0], s * Ta[:, 0] + c * Ta[:, 1] + dt[:, 1]], -1
        )
        T[idx] = torch.cat([new_t, _wrap(Ta[:, 2:3] + dth[:, None])], -1)
        iterations[idx] += 1
        done = (step.abs() < tol).all(-1)
        active[idx[done]] = False
    return T, iterations, ~active


def match_error(reference: ArrayLike, scan: ArrayLike, transform: ArrayLike, max_distance: float = 1.0) -> tuple[float, float]:
    """Truncated mean squared closest-point distance of a match (thesis 7.3.1, see module doc).

    Parameters
    ----------
    reference, scan : array_like, shape ``(m, 2)`` and ``(n, 2)``
    transform : array_like, shape ``(3,)``
        New-scan frame to reference frame.
    max_distance : float
        Truncation distance (m); points farther than this from every reference point count as
        unmatched and cost ``max_distance**2``.

    Returns
    -------
    error : float
        ``mean_i min(d_i^2, max_distance^2)`` in m^2.
    matched_fraction : float
        Fraction of points with ``d_i <= max_distance``.
    """
    ref = _check_points(reference, "reference")
    new = transform_points(_check_points(scan, "scan"), transform)
    d2 = _nearest_d2(ref, new)
    cap = max_distance * max_distance
    return float(np.minimum(d2, cap).mean()), float((d2 <= cap).mean())


def match_error_batch(
    references: list,
    scans: list,
    pairs: ArrayLike,
    transforms: ArrayLike,
    max_distance: float = 1.0,
    *,
    device: str | torch.device = "cpu",
    budget: int = 4_000_000,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`match_error` of many pairs at once (padded tensors, CPU or CUDA).

    Parameters
    ----------
    references, scans : lists of arrays ``(n, 2)``
        Point sets indexed by ``pairs``.
    pairs : array_like of int, shape ``(P, 2)``
        ``(reference index, scan index)``.
    transforms : array_like, shape ``(P, 3)``
        Each pair's transform, scan frame to reference frame.
    budget : int
        Largest number of point-to-point distances held at once (sets the chunk of pairs).

    Returns
    -------
    errors, matched_fraction : numpy.ndarray, shape ``(P,)``
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    tr = np.asarray(transforms, dtype=np.float64).reshape(len(pairs), 3)
    errors, frac = np.zeros(len(pairs)), np.zeros(len(pairs))
    if len(pairs) == 0:
        return errors, frac
    refs = {i: _check_points(references[i], "reference") for i in sorted(set(pairs[:, 0].tolist()))}
    news = {j: _check_points(scans[j], "scan") for j in sorted(set(pairs[:, 1].tolist()))}
    per_pair = max(len(p) for p in refs.values()) * max(len(p) for p in news.values())
    chunk = max(1, budget // per_pair)
    cap = max_distance * max_distance
    for s0 in range(0, len(pairs), chunk):
        sl = slice(s0, s0 + chunk)
        R, Rm = _pad([refs[int(i)] for i in pairs[sl, 0]], device, torch.float64)
        S, Sm = _pad([news[int(j)] for j in pairs[sl, 1]], device, torch.float64)
        q = _apply(torch.as_tensor(tr[sl], dtype=torch.float64, device=device), S)
        dx = q[:, :, None, 0] - R[:, None, :, 0]
        dy = q[:, :, None, 1] - R[:, None, :, 1]
        d2 = torch.addcmul(dx * dx, dy, dy).masked_fill_(~Rm[:, None, :], math.inf).amin(-1)
        n = Sm.sum(-1).to(torch.float64)
        errors[sl] = (torch.where(Sm, d2.clamp_max(cap), 0.0).sum(-1) / n).cpu().numpy()
        frac[sl] = ((Sm & (d2 <= cap)).sum(-1) / n).cpu().numpy()
    return errors, frac


def _nearest_d2(ref: np.ndarray, q: np.ndarray) -> np.ndarray:
    d2 = ((q[:, None, :] - ref[None, :, :]) ** 2).sum(-1)
    return d2.min(1)


def idc(
    reference: ArrayLike,
    scan: ArrayLike,
    initial: ArrayLike = (0.0, 0.0, 0.0),
    *,
    max_distance: float = 1.0,
    device: str | torch.device = "cpu",
    **options: Any,
) -> MatchResult:
    """Match ``scan`` against ``reference`` by Iterative Dual Correspondence (:func:`idc_batch`).

    Parameters
    ----------
    reference, scan : array_like, shape ``(m, 2)`` and ``(n, 2)``
        Points in their laser frames, ordered by bearing.
    initial : array_like, shape ``(3,)``
        Initial guess ``(dx, dy, dtheta)``.
    max_distance : float
        Truncation distance of :func:`match_error`.
    device : torch device
    **options
        Passed to :func:`idc_batch` (``max_iterations``, ``tol``, ``window``, ...).
    """
    ref = _check_points(reference, "reference")
    new = _check_points(scan, "scan")
    init = np.asarray(initial, dtype=np.float64)
    if init.shape != (3,):
        raise ValueError(f"initial must be (dx, dy, dtheta), got shape {init.shape}")
    dtype = torch.float64
    R, Rm = _pad([ref], device, dtype)
    S, Sm = _pad([new], device, dtype)
    T, it, conv = idc_batch(R, Rm, S, Sm, torch.as_tensor(init[None], dtype=dtype, device=device), **options)
    t = T[0].cpu().numpy()
    err, frac = match_error(ref, new, t, max_distance)
    return MatchResult(t, err, frac, int(it[0]), bool(conv[0]))


class CorrelativeTable:
    """Olson's (2009) rasterised lookup table of a reference scan, with a pyramid of bounds.

    ``fine[c] = max_k exp(-|centre(c) - p_k|^2 / (2 sigma^2))`` over the reference points
    ``p_k``. Level ``l`` of the pyramid, with block size ``K_l = coarse_factor ** l``, holds
    ``max_{0 <= a, b < K_l} fine[c + (a, b)]``: a candidate translation at that level bounds
    every fine translation in the ``K_l x K_l`` block it stands for. The table carries a zero
    border wide enough that shifted look-ups never leave it.

    Parameters
    ----------
    reference : array_like, shape ``(m, 2)``
    resolution : float
        Fine cell size (m), also the translation step of the search.
    sigma : float
        Standard deviation (m) of the Gaussian blur around each reference point.
    max_shift : float
        Largest translation (m) a search will try, which sizes the zero border.
    coarse_factor : int
        Ratio of block sizes between pyramid levels.
    levels : int
        Number of levels including the fine one (2 is Olson's two-level search).
    device : torch device
    """

    def __init__(
        self,
        reference: ArrayLike,
        resolution: float = 0.05,
        sigma: float = 0.1,
        max_shift: float = 3.0,
        coarse_factor: int = 4,
        levels: int = 3,
        device: str | torch.device = "cpu",
    ):
        if resolution <= 0 or sigma <= 0:
            raise ValueError(f"resolution and sigma must be positive, got {resolution}, {sigma}")
        if coarse_factor < 2 or levels < 1:
            raise ValueError(f"need coarse_factor >= 2 and levels >= 1, got {coarse_factor}, {levels}")
        if max_shift < 0:
            raise ValueError(f"max_shift must be non-negative, got {max_shift}")
        ref = _check_points(reference, "reference")
        self.resolution, self.sigma, self.coarse_factor = float(resolution), float(sigma), int(coarse_factor)
        self.device = torch.device(device)
        self.blocks = [self.coarse_factor**l for l in range(levels)]  # fine first
        self.border = int(math.ceil(max_shift / resolution)) + self.blocks[-1] + 2
        r = int(math.ceil(3 * sigma / resolution))
        lo = ref.min(0) - (r + 3 * self.border) * resolution
        hi = ref.max(0) + (r + 3 * self.border) * resolution
        shape = np.ceil((hi - lo) / resolution).astype(int) + 1
        self.origin = lo
        self.shape = (int(shape[0]), int(shape[1]))
        table = torch.zeros(self.shape, dtype=torch.float32, device=self.device)
        off = torch.arange(-r, r + 1, device=self.device)
        ox, oy = torch.meshgrid(off, off, indexing="ij")
        P = torch.as_tensor(ref, dtype=torch.float64, device=self.device)
        lo_t = torch.as_tensor(lo, dtype=torch.float64, device=self.device)
        cell = torch.floor((P - lo_t) / resolution).long()
        cx = cell[:, 0, None, None] + ox
        cy = cell[:, 1, None, None] + oy
        px = lo_t[0] + (cx + 0.5) * resolution
        py = lo_t[1] + (cy + 0.5) * resolution
        d2 = (px - P[:, 0, None, None]) ** 2 + (py - P[:, 1, None, None]) ** 2
        val = torch.exp(-d2 / (2 * sigma * sigma)).to(torch.float32)
        flat = (cx * self.shape[1] + cy).reshape(-1)
        table.view(-1).scatter_reduce_(0, flat, val.reshape(-1), reduce="amax")
        self.tables = [table]
        for k in self.blocks[1:]:
            # the k x k sliding maximum, separably: along x, then along y
            padded = torch.nn.functional.pad(table[None, None], (0, k - 1, 0, k - 1))
            rows = torch.nn.functional.max_pool2d(padded, kernel_size=(k, 1), stride=1)
            self.tables.append(torch.nn.functional.max_pool2d(rows, kernel_size=(1, k), stride=1)[0, 0].contiguous())

    @property
    def fine(self) -> torch.Tensor:
        """The fine table, shape ``self.shape``."""
        return self.tables[0]

    def cells(self, points: torch.Tensor) -> torch.Tensor:
        """Flat cell indices of points ``(..., n, 2)`` (float64, reference frame), ``(..., n)``.

        Points outside the table's interior are moved into the middle of its zero border, where
        every shift of at most ``border`` cells still reads 0 (their true value)."""
        o = torch.as_tensor(self.origin, dtype=points.dtype, device=points.device)
        c = torch.floor((points - o) / self.resolution).long()
        b = self.border
        cx, cy = c[..., 0], c[..., 1]
        inside = (cx >= 2 * b) & (cx < self.shape[0] - 2 * b) & (cy >= 2 * b) & (cy < self.shape[1] - 2 * b)
        cx = torch.where(inside, cx, torch.full_like(cx, b))
        cy = torch.where(inside, cy, torch.full_like(cy, b))
        return cx * self.shape[1] + cy

    def score(self, cells: torch.Tensor, shifts: torch.Tensor, level: int = 0) -> torch.Tensor:
        """``sum_i table_level[cells_i + shift]`` for flat cells ``(..., n)`` and flat shifts
        ``(..., s)``; returns ``(..., s)`` (level 0: the score itself, above: its bound)."""
        t = self.tables[level].view(-1)
        return t[cells[..., :, None] + shifts[..., None, :]].sum(-2)


def _rotation_steps(rotation_window: float, rotation_step: float, device) -> torch.Tensor:
    """The rotation offsets searched, in units of ``rotation_step``: the whole circle once (no
    angle twice) when the window reaches pi, else ``-n..n`` with ``n = floor(window / step)``."""
    if rotation_window >= math.pi - 1e-12:
        n_rot = int(math.ceil(math.pi / rotation_step))
        return torch.arange(-n_rot, n_rot, device=device, dtype=torch.float64)
    n_rot = int(math.floor(rotation_window / rotation_step + 1e-9))
    return torch.arange(-n_rot, n_rot + 1, device=device, dtype=torch.float64)


def correlative_match(
    reference: ArrayLike,
    scan: ArrayLike,
    initial: ArrayLike = (0.0, 0.0, 0.0),
    *,
    table: CorrelativeTable | None = None,
    translation_window: float = 2.0,
    rotation_window: float = math.pi,
    rotation_step: float = math.radians(1.0),
    resolution: float = 0.05,
    sigma: float = 0.1,
    coarse_factor: int = 4,
    levels: int = 3,
    refine: bool = True,
    max_distance: float = 1.0,
    batch: int = 1024,
    device: str | torch.device = "cpu",
) -> MatchResult:
    """Correlative scan matching (Olson 2009; the thesis' "better choice", sec. 7.6).

    Exhaustive over ``dtheta in initial[2] + [-rotation_window, rotation_window]`` (step
    ``rotation_step``; the whole circle when ``rotation_window >= pi``) and ``(dx, dy) in
    initial[:2] + [-translation_window, translation_window]^2`` (step ``resolution``), exact on
    that grid by branch and bound over the table's pyramid (best-first within each level,
    children pruned by the best score found so far). With ``refine`` the best grid transform
    is refined by IDC started from it (small window).

    Parameters
    ----------
    reference, scan : array_like, shape ``(m, 2)`` and ``(n, 2)``
    initial : array_like, shape ``(3,)``
        Centre of the search window.
    table : CorrelativeTable, optional
        A prebuilt table of ``reference`` (reuse it to match many scans against one reference);
        its ``resolution``, ``sigma``, ``coarse_factor`` and ``levels`` take precedence.
    batch : int
        Candidates expanded per step of the branch and bound.
    device : torch device
    """
    ref = _check_points(reference, "reference")
    new = _check_points(scan, "scan")
    init = np.asarray(initial, dtype=np.float64)
    if init.shape != (3,):
        raise ValueError(f"initial must be (dx, dy, dtheta), got shape {init.shape}")
    if translation_window < 0 or rotation_window < 0 or rotation_step <= 0:
        raise ValueError(
            f"translation_window={translation_window} and rotation_window={rotation_window} must "
            f"be non-negative and rotation_step={rotation_step} positive"
        )
    if table is None:
        table = CorrelativeTable(ref, resolution, sigma, translation_window, coarse_factor, levels, device)
    dev, res = table.device, table.resolution
    n_t = int(math.floor(translation_window / res + 1e-9))
    if n_t + table.blocks[-1] > table.border:
        raise ValueError(
            f"translation_window={translation_window} exceeds the table's max_shift; build the "
            "CorrelativeTable with a larger max_shift"
        )
    steps = _rotation_steps(rotation_window, rotation_step, dev)
    angles = init[2] + rotation_step * steps
    P = torch.as_tensor(new, dtype=torch.float64, device=dev)
    c, s = torch.cos(angles)[:, None], torch.sin(angles)[:, None]
    rot = torch.stack([c * P[:, 0] - s * P[:, 1], s * P[:, 0] + c * P[:, 1]], -1)
    rot = rot + torch.as_tensor(init[:2], device=dev)
    cells = table.cells(rot)  # (A, n): base cells, translation (0, 0) = initial[:2]
    W = table.shape[1]
    A = angles.numel()
    top = len(table.blocks) - 1
    K = table.blocks[top]
    C = (2 * n_t + 1 + K - 1) // K
    corner = torch.arange(C, device=dev) * K - n_t  # fine offset of each top block's corner
    cx, cy = torch.meshgrid(corner, corner, indexing="ij")
    cx, cy = cx.reshape(-1), cy.reshape(-1)
    bounds = torch.empty(A, C * C, dtype=torch.float32, device=dev)
    chunk = max(1, int(2_000_000 // max(1, cells.shape[1] * C * C)))
    for a0 in range(0, A, chunk):
        bounds[a0 : a0 + chunk] = table.score(cells[a0 : a0 + chunk], cx * W + cy, level=top)
    a_top = torch.arange(A, device=dev).repeat_interleave(C * C)
    best = {"score": -math.inf, "arg": None}

    def expand(level: int, a_i, ox, oy, bnd) -> None:
        order = torch.argsort(bnd, descending=True)
        a_i, ox, oy, bnd = a_i[order], ox[order], oy[order], bnd[order]
        for s0 in range(0, len(bnd), batch):
            if float(bnd[s0]) <= best["score"]:
                return
            sl = slice(s0, s0 + batch)
            keep = bnd[sl] > best["score"]
            ai, x, y, v = a_i[sl][keep], ox[sl][keep], oy[sl][keep], bnd[sl][keep]
            if level == 0:
                m, j = v.max(0)
                if float(m) > best["score"]:
                    best["score"], best["arg"] = float(m), (int(ai[j]), int(x[j]), int(y[j]))
                continue
            k = table.blocks[level - 1]
            m = table.blocks[level] // k
            sub = torch.arange(m, device=dev) * k
            sx, sy = torch.meshgrid(sub, sub, indexing="ij")
            chx = x[:, None] + sx.reshape(-1)[None]  # (N, m*m) child corners
            chy = y[:, None] + sy.reshape(-1)[None]
            cb = table.score(cells[ai], chx * W + chy, level=level - 1)
            cb = cb.masked_fill((chx > n_t) | (chy > n_t), -math.inf)
            ok = cb > best["score"]
            if bool(ok.any()):
                expand(level - 1, ai[:, None].expand_as(chx)[ok], chx[ok], chy[ok], cb[ok])

    expand(top, a_top, cx.repeat(A), cy.repeat(A), bounds.reshape(-1))
    a_i, fx, fy = best["arg"]
    # Points were rotated about the scan origin, then offset by initial[:2] and the shift.
    T = np.array([init[0] + fx * res, init[1] + fy * res, float(_wrap(float(angles[a_i])))])
    iterations = 0
    if refine:
        T, iterations = _polish(ref, new, T, dev)
    err, frac = match_error(ref, new, T, max_distance)
    return MatchResult(T, err, frac, iterations, True, best["score"])


def _polish(ref: np.ndarray, new: np.ndarray, T: np.ndarray, device) -> tuple[np.ndarray, int]:
    """Refine a grid optimum locally by IDC started from it (closest point on the reference
    polyline, small matching-range window), which removes the grid's quantisation."""
    R, Rm = _pad([ref], device, torch.float64)
    S, Sm = _pad([new], device, torch.float64)
    T0 = torch.as_tensor(np.asarray(T)[None], dtype=torch.float64, device=device)
    out, it, _ = idc_batch(R, Rm, S, Sm, T0, max_iterations=20, tol=1e-3, window=0.05, min_window=0.01,
                           outlier=0.5, min_outlier=0.2)
    return out[0].cpu().numpy(), int(it[0])


# ----------------------------------------------------------------------------------------------
# batched correlative matching: many pairs and candidate transforms in one tensor program


def decimate(points: ArrayLike, spacing: float = 0.1) -> np.ndarray:
    """Thin a scan for correlative scoring: walk the points in bearing order and keep one only
    when it lies at least ``spacing`` (m) from the last one kept (Olson 2009 decimates scans the
    same way; near walls at 1 degree a scan's points are a few cm apart). ``(n, 2) -> (n', 2)``."""
    p = np.asarray(points, dtype=np.float64)
    if spacing <= 0 or len(p) == 0:
        return p.copy()
    keep = [0]
    last = p[0]
    s2 = spacing * spacing
    for i in range(1, len(p)):
        d = p[i] - last
        if d[0] * d[0] + d[1] * d[1] >= s2:
            keep.append(i)
            last = p[i]
    return p[keep]


class _TableStack:
    """Fine correlative tables of several reference scans in one flat tensor, with a shared
    shape, and their coarse bounds (``block x block`` maxima over translations, as in
    :class:`CorrelativeTable`). Reference ``r``'s cell ``(cx, cy)`` is ``r * H * W + cx * W + cy``;
    each table covers its points, their blur and a zero border of ``b`` cells (the largest
    shift), and a zero block after the last table is where points outside a table look up."""

    def __init__(self, references: list[np.ndarray], resolution: float, sigma: float, max_shift: float,
                 block: int, device, max_range: float):
        self.resolution, self.block = float(resolution), int(block)
        self.device = torch.device(device)
        self.border = b = int(math.ceil(max_shift / resolution)) + self.block + 2
        r = int(math.ceil(3 * sigma / resolution))
        refs = [p[(p**2).sum(-1) <= max_range * max_range] if max_range else p for p in references]
        refs = [p if len(p) else q[:1] for p, q in zip(refs, references)]
        pad = (r + 2 * b + 1) * resolution  # interior [b, H - b) reaches b cells past the blur
        lo = np.array([p.min(0) - pad for p in refs])
        hi = np.array([p.max(0) + pad for p in refs])
        shape = (np.ceil((hi - lo) / resolution).astype(int) + 1).max(0)
        self.H, self.W = int(shape[0]), max(int(shape[1]), 2 * b + 3)
        self.origin = torch.as_tensor(lo, dtype=torch.float64, device=self.device)  # (R, 2)
        R = len(refs)
        fine = torch.zeros(R + 1, self.H, self.W, dtype=torch.float32, device=self.device)
        off = torch.arange(-r, r + 1, device=self.device)
        ox, oy = torch.meshgrid(off, off, indexing="ij")
        for k, p in enumerate(refs):
            P = torch.as_tensor(p, dtype=torch.float64, device=self.device)
            cell = torch.floor((P - self.origin[k]) / resolution).long()
            cx, cy = cell[:, 0, None, None] + ox, cell[:, 1, None, None] + oy
            px = self.origin[k, 0] + (cx + 0.5) * resolution
            py = self.origin[k, 1] + (cy + 0.5) * resolution
            d2 = (px - P[:, 0, None, None]) ** 2 + (py - P[:, 1, None, None]) ** 2
            val = torch.exp(-d2 / (2 * sigma * sigma)).to(torch.float32)
            fine[k].view(-1).scatter_reduce_(0, (cx * self.W + cy).reshape(-1), val.reshape(-1), reduce="amax")
        K = self.block
        padded = torch.nn.functional.pad(fine[:, None], (0, K - 1, 0, K - 1))
        rows = torch.nn.functional.max_pool2d(padded, kernel_size=(K, 1), stride=1)
        coarse = torch.nn.functional.max_pool2d(rows, kernel_size=(1, K), stride=1)[:, 0]
        self.fine, self.coarse = fine.reshape(-1), coarse.reshape(-1)
        self.count = R
        self.parking = R * self.H * self.W + min(b + 1, self.H // 2) * self.W + self.W // 2

    def cells(self, points: torch.Tensor, ref: torch.Tensor, mask: torch.Tensor, group: tuple[int, int] | None = None
              ) -> torch.Tensor:
        """Flat cells of points ``(P, ..., n, 2)`` in the tables of references ``ref (P,)``;
        points outside a table's interior (where every shift stays in the table), and masked
        ones, go to the zero block. With ``group = (r0, r1)`` (every ``ref`` in it) the cells
        index :meth:`rows`' tables of that group instead of the whole stack."""
        shape = (-1,) + (1,) * (points.dim() - 2)
        o = self.origin[ref].view(*shape, 2)
        c = torch.floor((points - o) / self.resolution).long()
        b = self.border
        cx, cy = c[..., 0], c[..., 1]
        inside = (cx >= b) & (cx < self.H - b) & (cy >= b) & (cy < self.W - b) & mask
        r0, r1 = (0, self.count) if group is None else group
        HW = self.H * self.W
        flat = (ref - r0).view(shape) * HW + cx * self.W + cy
        return torch.where(inside, flat, torch.full_like(flat, self.parking - (self.count - (r1 - r0)) * HW))

    def rows(self, level: str, group: tuple[int, int], length: int, step: int) -> torch.Tensor:
        """``rows[f, c] = table[f + c * step]`` for ``c < length``, shape ``(N, length)``, over the
        tables of references ``r0 <= r < r1`` and the zero block (indexed as :meth:`cells` with
        ``group`` gives): a row of look-ups that ``torch.nn.functional.embedding_bag`` sums over
        a scan's points in one fused pass, instead of a gather of every (point, shift)."""
        HW = self.H * self.W
        flat = self.fine if level == "fine" else self.coarse
        r0, r1 = group
        part = torch.cat([flat[r0 * HW : r1 * HW], flat[self.count * HW :], flat.new_zeros((length - 1) * step)])
        n = part.numel() - (length - 1) * step
        return part.as_strided((n, length), (1, step)).contiguous()


def _rotated_cells(stack: _TableStack, S: torch.Tensor, mask: torch.Tensor, init: torch.Tensor, angles: torch.Tensor,
                   ref: torch.Tensor, group: tuple[int, int]) -> torch.Tensor:
    """Cells of scans ``S (B, n, 2)`` rotated by ``angles (B, a)`` about their origin and moved by
    ``init[:, :2]``, in the tables of ``ref (B,)``: ``(B, a, n)``."""
    c, s = torch.cos(angles)[..., None], torch.sin(angles)[..., None]
    x, y = S[:, None, :, 0], S[:, None, :, 1]
    rot = torch.stack([c * x - s * y + init[:, 0, None, None], s * x + c * y + init[:, 1, None, None]], -1)
    return stack.cells(rot, ref, mask[:, None, :].expand(-1, angles.shape[1], -1), group)


def correlative_batch(
    references: list,
    scans: list,
    pairs: ArrayLike,
    initial: ArrayLike | None = None,
    *,
    translation_window: float = 2.0,
    rotation_window: float = math.pi,
    rotation_step: float = math.radians(1.0),
    coarse_rotation_step: float | None = None,
    resolution: float = 0.05,
    sigma: float = 0.1,
    block: int = 8,
    candidates: int = 16,
    max_rounds: int | None = None,
    spacing: float = 0.0,
    max_range: float = 0.0,
    budget: int = 20_000_000,
    device: str | torch.device = "cpu",
    progress: Callable[[int], object] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Correlative scan matching (Olson 2009) of many pairs at once, every candidate transform of
    a chunk of pairs scored in one tensor operation (a fused sum of table look-ups over each
    scan's points, ``embedding_bag`` over rows of shifts); the same grid and optimum as
    :func:`correlative_match`.

    For every pair ``(i, j)`` (scan ``j`` matched against reference ``i``) the score of
    ``(dtheta, dx, dy)`` on the grid (rotations ``initial[2] + rotation_step * k`` within
    ``rotation_window``, translations ``initial[:2] + resolution * (a, b)`` within
    ``translation_window``) is ``sum_p L_i[cell(R p + t)]``. A two-level branch and bound runs
    for all pairs together: every (rotation, ``block x block`` translation block) gets its bound
    from the coarse table, the blocks are sorted by bound, and rounds expand the next
    ``candidates`` blocks of every pair that still has a block whose bound beats its best fine
    score. With ``max_rounds=None`` it runs until no pair has one, which makes the result the
    exact grid optimum; a finite ``max_rounds`` may stop earlier (``exact`` says where it did).

    ``coarse_rotation_step`` (a multiple ``r`` of ``rotation_step``) makes the search cheaper
    and no longer exact: the blocks are scored at every ``r``-th rotation only, and a block
    expands to the fine rotations within ``r / 2`` steps of its own; the coarse scores then
    bound nothing, ``max_rounds=None`` means one round and ``exact`` is False.

    Parameters
    ----------
    references, scans : lists of arrays ``(n, 2)``
        Point sets indexed by ``pairs`` (they may be the same list).
    pairs : array_like of int, shape ``(P, 2)``
        ``(reference index, scan index)``.
    initial : array_like, shape ``(P, 3)``, optional
        Search-window centres (default the identity).
    spacing : float
        Decimate the matched scans to points this far apart (:func:`decimate`; 0 keeps all).
    max_range : float
        Reference points farther than this from the laser are left out of the tables (0: none).
    budget : int
        Sets the chunk of pairs per tensor operation (about ``budget`` block bounds' look-ups) and
        the references whose row tables are held at once (about ``budget`` floats).
    device : torch device; ``progress`` : a callable given the number of pairs done.

    Returns
    -------
    transforms : numpy.ndarray, shape ``(P, 3)``
    scores : numpy.ndarray, shape ``(P,)``
    exact : numpy.ndarray of bool, shape ``(P,)``
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    P = len(pairs)
    init = np.zeros((P, 3)) if initial is None else np.asarray(initial, dtype=np.float64).reshape(P, 3)
    if translation_window < 0 or rotation_window < 0 or rotation_step <= 0 or resolution <= 0 or block < 2:
        raise ValueError(f"correlative_batch: bad grid (translation_window={translation_window}, rotation_window="
                         f"{rotation_window}, rotation_step={rotation_step}, resolution={resolution}, block={block})")
    dev = torch.device(device)
    out_T, out_s, out_x = np.zeros((P, 3)), np.zeros(P), np.ones(P, dtype=bool)
    if P == 0:
        return out_T, out_s, out_x
    used_refs = sorted(set(pairs[:, 0].tolist()))
    ref_index = {r: k for k, r in enumerate(used_refs)}
    stack = _TableStack([_check_points(references[r], "reference") for r in used_refs], resolution, sigma,
                        translation_window, block, dev, max_range)
    thin = {j: decimate(_check_points(scans[j], "scan"), spacing) for j in sorted(set(pairs[:, 1].tolist()))}
    n_t = int(math.floor(translation_window / resolution + 1e-9))
    steps = _rotation_steps(rotation_window, rotation_step, dev)
    A = steps.numel()
    ratio = 1 if coarse_rotation_step is None else max(1, int(round(coarse_rotation_step / rotation_step)))
    coarse_a = torch.arange(0, A, ratio, device=dev)  # (Ac,) fine indices of the coarse rotations
    Ac = coarse_a.numel()
    half = ratio // 2
    offs = torch.arange(-half, half + 1, device=dev) if ratio > 1 else torch.zeros(1, dtype=torch.long, device=dev)
    full_circle = rotation_window >= math.pi - 1e-12
    if ratio > 1 and max_rounds is None:
        max_rounds = 1
    K = stack.block
    C = (2 * n_t + 1 + K - 1) // K
    corner = torch.arange(C, device=dev) * K - n_t
    cx, cy = torch.meshgrid(corner, corner, indexing="ij")
    cx, cy = cx.reshape(-1), cy.reshape(-1)  # (C*C,) fine offset of each block's corner
    sub = torch.arange(K, device=dev)
    W = stack.W
    row_starts = corner * W - n_t  # (C,) flat offset of the first block of each row of blocks
    n_max = max(len(p) for p in thin.values())
    chunk = max(1, budget // max(1, Ac * n_max * C * C))
    rounds_cap = math.inf if max_rounds is None else int(max_rounds)
    # references in groups whose row tables fit in about ``budget`` floats; pairs by reference
    per_ref = stack.H * W * (C + K)
    group_size = max(1, budget // max(1, per_ref))
    ref_of = np.array([ref_index[int(r)] for r in pairs[:, 0]], dtype=np.int64)
    order_p = np.argsort(ref_of, kind="stable")
    for r0 in range(0, stack.count, group_size):
        group = (r0, min(stack.count, r0 + group_size))
        members = order_p[(ref_of[order_p] >= group[0]) & (ref_of[order_p] < group[1])]
        if len(members) == 0:
            continue
        coarse_rows = stack.rows("coarse", group, C, K)  # (N, C): a row of block bounds per look-up
        fine_rows = stack.rows("fine", group, K, 1)  # (N, K): a row of fine cells of a block
        for s0 in range(0, len(members), chunk):
            idx = members[s0 : s0 + chunk]
            _match_chunk(stack, group, idx, pairs, ref_of, thin, init, steps, coarse_a, offs, full_circle, rotation_step,
                         resolution, n_t, K, C, cx, cy, sub, row_starts, coarse_rows, fine_rows, candidates,
                         rounds_cap, budget, ratio, dev, out_T, out_s, out_x)
            if progress is not None:
                progress(len(idx))
    return out_T, out_s, out_x


def _match_chunk(stack, group, idx, pairs, ref_of, thin, init, steps, coarse_a, offs, full_circle, rotation_step,
                 resolution, n_t, K, C, cx, cy, sub, row_starts, coarse_rows, fine_rows, candidates, rounds_cap,
                 budget, ratio, dev, out_T, out_s, out_x) -> None:
    """:func:`correlative_batch` for the pairs ``idx`` (references in ``group``), written into
    ``out_T, out_s, out_x``. Scores are sums of table look-ups over a scan's points; each is one
    ``embedding_bag`` over rows of look-ups (:meth:`_TableStack.rows`), so neither the index of
    every (point, shift) nor the values gathered are ever held in memory."""
    from torch.nn.functional import embedding_bag

    B = len(idx)
    A, Ac, R_ = steps.numel(), coarse_a.numel(), offs.numel()
    pts = [thin[int(j)] for j in pairs[idx, 1]]
    n = max(len(p) for p in pts)
    S = torch.zeros(B, n, 2, dtype=torch.float64, device=dev)
    mask = torch.zeros(B, n, dtype=torch.bool, device=dev)
    for b, p in enumerate(pts):
        S[b, : len(p)] = torch.as_tensor(p, dtype=torch.float64, device=dev)
        mask[b, : len(p)] = True
    it = torch.as_tensor(init[idx], dtype=torch.float64, device=dev)
    angles = it[:, 2:3] + rotation_step * steps[None]  # (B, A)
    ref = torch.as_tensor(ref_of[idx], device=dev)
    # bounds of every (rotation, block): (B, Ac * C * C)
    bounds = torch.empty(B, Ac, C * C, dtype=torch.float32, device=dev)
    step_a = max(1, budget // max(1, B * n * C * C))
    for a0 in range(0, Ac, step_a):
        ca = coarse_a[a0 : a0 + step_a]
        cl = _rotated_cells(stack, S, mask, it, angles[:, ca], ref, group)  # (B, a, n)
        start = cl[:, :, None, :] + row_starts[:, None]  # (B, a, C, n)
        bounds[:, a0 : a0 + step_a] = embedding_bag(start.reshape(-1, n), coarse_rows, mode="sum").view(B, -1, C * C)
    bounds = bounds.reshape(B, -1)
    order = torch.argsort(bounds, dim=1, descending=True)
    sorted_b = torch.gather(bounds, 1, order)
    best = torch.full((B,), -math.inf, dtype=torch.float32, device=dev)
    arg = torch.zeros(B, 3, dtype=torch.long, device=dev)  # rotation, fine x, fine y
    total = order.shape[1]
    r = 0
    while r < rounds_cap and r * candidates < total:
        lo = r * candidates
        rows = (sorted_b[:, lo] > best).nonzero().squeeze(-1)
        if len(rows) == 0:
            break
        hi = min(total, lo + candidates)
        o = order[rows, lo:hi]  # (L, k) flat (rotation, block)
        ob = sorted_b[rows, lo:hi]
        L, k = o.shape
        a_i, blk = o // (C * C), o % (C * C)
        a_f = coarse_a[a_i][..., None] + offs  # (L, k, R) fine rotations
        a_f = a_f % A if full_circle else a_f.clamp(0, A - 1)
        cl = _rotated_cells(stack, S[rows], mask[rows], it[rows], torch.gather(angles[rows], 1, a_f.reshape(L, -1)),
                            ref[rows], group).view(L, k, R_, n)
        fx = cx[blk][..., None] + sub  # (L, k, K) fine x of the block's rows
        start = cl[:, :, :, None, :] + (fx * stack.W + cy[blk][..., None])[:, :, None, :, None]  # (L, k, R, K, n)
        sc = embedding_bag(start.reshape(-1, n), fine_rows, mode="sum").view(L, k, R_, K * K)  # (x, y) row-major
        fxx = (cx[blk][..., None, None] + sub[:, None]).expand(L, k, K, K).reshape(L, k, K * K)
        fyy = (cy[blk][..., None, None] + sub[None, :]).expand(L, k, K, K).reshape(L, k, K * K)
        bad = (fxx > n_t) | (fyy > n_t) | (ob[..., None] <= best[rows, None, None])
        sc = sc.masked_fill(bad[:, :, None, :], -math.inf)
        m, j = sc.reshape(L, -1).max(1)
        better = m > best[rows]
        upd, jj = rows[better], j[better]
        kk, rr, tt = jj // (R_ * K * K), (jj // (K * K)) % R_, jj % (K * K)
        best[upd] = m[better]
        arg[upd, 0] = a_f[better, kk, rr]
        arg[upd, 1] = fxx[better, kk, tt]
        arg[upd, 2] = fyy[better, kk, tt]
        r += 1
    nxt = r * candidates
    exact = (torch.ones(B, dtype=torch.bool, device=dev) if nxt >= total else sorted_b[:, nxt] <= best)
    if ratio > 1:
        exact = torch.zeros_like(exact)
    a_best = torch.gather(angles, 1, arg[:, 0:1]).squeeze(1)
    T = torch.stack([it[:, 0] + arg[:, 1].to(torch.float64) * resolution,
                     it[:, 1] + arg[:, 2].to(torch.float64) * resolution, _wrap(a_best)], -1)
    out_T[idx] = T.cpu().numpy()
    out_s[idx] = best.double().cpu().numpy()
    out_x[idx] = exact.cpu().numpy()
