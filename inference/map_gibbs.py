"""The shared pure core of the collapsed Gibbs samplers for topological maps (thesis 7.3.2):
an explicit state of fixed capacity and ``step(state, data, generator) -> state``, one sweep that
resamples every observation's place from its full conditional, including a new place.

Joints targeted (docs/deviations.md, Chapter 7, has the derivations)
--------------------------------------------------------------------
ITM: ``p(z, x) = P(z_1) prod_i f_i(departures of place i) prod_places p(x at place)`` with the
collapsed network factor ``f_i`` of :class:`ignota.models.itm.ITMPrior` (``"exact"``: the
Poisson-binomial expectation; ``"thesis"``: the sequential urn of eq. 7.13-7.25) and the sensor
marginal with theta integrated out. The full conditional of ``z_t`` involves the place left at
``t - 1`` (its successor changes), the candidate place (it gains the departure ``t -> t+1``) and,
at ``t = 0``, the start distribution; eq. 7.26 keeps only the transition into the place.
Places are labelled (the weights ``g^j`` depend on the label), so every label ``0..K-1`` is a
candidate; unused labels are the "new places".

PTM: ``p(z, x) = CRP_alpha(partition of z) prod_places p(x at place)``; the usual conditional
(existing place ``k``: ``n_k``; the first unused label: ``alpha``).

Besides the sweep, :func:`split_merge` moves whole places (Jain and Neal 2004; random,
sequential or joint allocation, pairs partly by similarity, :func:`pair_weights`) and
:func:`blocked_sweep` resamples runs of observations jointly (FFBS proposal, Metropolis-Hastings
corrected), both exact for the same joints; :func:`grown_data` lets the ITM's capacity grow.
Under the thesis' urn network :func:`step` can update ``z_t`` by Metropolis-within-Gibbs from the
exact network's conditional (``thesis_update="metropolis"``, O(capacity) per observation). The PTM's labels are renumbered by first appearance after every sweep (its joint
is a function of the partition), which keeps a sweep's work O(T x places).

The network part of an ITM conditional is compiled with numba; the sensor part calls the sensor
object (any :class:`ignota.models.sensors.Sensor`), or, for conjugate sensors and the laser
sensor (:func:`_conjugate`), runs compiled too, drawing the same samples. The sampler is sequential and runs on the
CPU; states hold CPU tensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Sequence

import numba
import numpy as np
import torch

from ignota.models.itm import ITMPrior, default_capacity, pb_support, poisson_binomial
from ignota.models.ptm import PTMPrior, crp_log_prob

if TYPE_CHECKING:
    from pyro.infer import MCMC
    from torch import Tensor

    from ignota.models.sensors import Sensor

__all__ = ["MapData", "MapState", "make_data", "initial_state", "step", "log_joint_parts", "itm_log_conditional"]


@dataclass(frozen=True)
class MapState:
    """Explicit sampler state.

    assignment : (T,) long tensor, the place label of every observation, in ``0..capacity-1``
    active : (capacity,) bool tensor, labels in use
    log_likelihood : ``log p(x | z)`` with theta integrated out (what the thesis' trace reports)
    log_joint : ``log p(z) + log p(x | z)``
    sweeps : number of sweeps done
    """

    assignment: torch.Tensor
    active: torch.Tensor
    log_likelihood: float
    log_joint: float
    sweeps: int = 0


@dataclass(frozen=True)
class MapData:
    """What a step needs besides the state: the sensor and its prepared data, the prior
    (:class:`ITMPrior` or :class:`PTMPrior`) and the capacity (number of labels)."""

    sensor: Any
    data: Any
    num_observations: int
    capacity: int
    prior: Any
    q: np.ndarray
    log_q: np.ndarray
    log_start: np.ndarray
    pb: np.ndarray
    conjugate: tuple | None = None
    """The sensor's :meth:`conjugate_form` arrays when it has one: the sweep is then compiled."""
    pairs: np.ndarray | None = None
    """The split-merge moves' similarity table, ``(T, 2 k + 1)``: per row the cumulative weights
    of its ``k`` most similar partners, the row's total weight, the partners
    (:func:`pair_weights`), or None: pairs uniform."""


def make_data(sensor: Sensor, observations: Any, prior: ITMPrior | PTMPrior, capacity: int | None = None, prepared: bool = False) -> MapData:
    """Prepare observations for a sampler. ``capacity`` defaults to the ITM's truncation
    (``prior.capacity``) or, for the PTM, to ``T`` (a partition has at most T blocks)."""
    data = observations if prepared else sensor.prepare(observations)
    T = sensor.num_observations(data)
    if T < 1:
        raise ValueError("make_data: the data set has no observations")
    if isinstance(prior, ITMPrior):
        if capacity is not None and capacity != prior.capacity:
            raise ValueError(f"make_data: the ITM's capacity is its truncation, prior.capacity={prior.capacity}; "
                             f"got capacity={capacity}")
        K = prior.capacity
        q = prior.weights
        pb = poisson_binomial(q, pb_support(q))
        return MapData(sensor, data, T, K, prior, q, np.log(q), prior.log_start(), pb, _conjugate(sensor, data))
    if isinstance(prior, PTMPrior):
        K = T if capacity is None else int(capacity)
        if K < T:
            raise ValueError(f"make_data: the PTM needs capacity >= T = {T} labels, got {K}")
        z = np.zeros(1)
        return MapData(sensor, data, T, K, prior, z, z, z, z, _conjugate(sensor, data))
    raise TypeError(f"make_data: prior must be ITMPrior or PTMPrior, got {type(prior).__name__}")


def _conjugate(sensor, data):
    """The compiled sensor form: the seven :meth:`conjugate_form` arrays (Beta-Bernoulli and
    known-variance Gaussian dimensions) plus a laser part ``lap`` ((T, T) prepared match errors
    of a :class:`ignota.models.laser.LaserSensor`, or (0, 0)) and ``lpar = [s, mode]`` (mode 0:
    no laser, 1: ``combine="mean"``, 2: ``"sum"``). A :class:`ProductSensor` of conjugate
    components and at most one laser sensor has one; anything else None (the generic path)."""
    from ignota.models.laser import LaserSensor
    from ignota.models.sensors import ProductSensor

    comps, parts = ((sensor.components, data) if isinstance(sensor, ProductSensor) else ((sensor,), (data,)))
    forms, laser = [], None
    for c, d in zip(comps, parts):
        if isinstance(c, LaserSensor) and type(c).log_predictive is LaserSensor.log_predictive:
            if laser is not None:
                return None
            laser = (d["d"], d["s"], 1.0 if c.combine == "mean" else 2.0)
            continue
        form = getattr(c, "conjugate_form", None)
        form = form(d) if form is not None else None
        if form is None:
            return None
        forms.append(tuple(np.asarray(a, dtype=np.float64) for a in form))
    T = sensor.num_observations(data)
    if not forms:
        e = np.zeros(0)
        forms = [(np.zeros((T, 0)), e, e, np.zeros((T, 0)), e, e, e)]
    arrays = tuple(np.concatenate([f[i] for f in forms], axis=1 if i in (0, 3) else 0) for i in range(7))
    lap = np.zeros((0, 0)) if laser is None else np.asarray(laser[0], dtype=np.float64)
    lpar = np.array([0.0, 0.0]) if laser is None else np.array([float(laser[1]), laser[2]])
    return tuple(np.ascontiguousarray(a) for a in arrays + (lap, lpar))


# ----------------------------------------------------------------------------------------------
# numba kernels for the ITM network factors

_LOG_INT = np.array([-np.inf] + [math.log(float(i)) for i in range(1, 4096)])
"""``math.log(i)`` of the integers below 4096, for the network factors' ``log(s + n)``."""


@numba.njit(cache=True)
def _log_int(x):
    # math.log(x) of an integer-valued x >= 1, from the table where it reaches (the same values)
    i = int(x)
    if i == x and i < _LOG_INT.shape[0]:
        return _LOG_INT[i]
    return math.log(x)


@numba.njit(cache=True)
def _log_expect(s, m, pmf):
    # log E[(s + N)^-m], N ~ pmf (s >= 1): -m log s + log sum_n pmf[n] (s / (s + n))^m; the
    # Poisson-binomial pmf is log-concave, so past its mode the terms only fall
    total = 0.0
    ls = _log_int(s)
    peak = 0.0
    for n in range(pmf.shape[0]):
        p = pmf[n]
        if p > 0.0:
            term = p * math.exp(-m * (_log_int(s + n) - ls))
            total += term
            if term > peak:
                peak = term
            elif term < 1e-18 * total:
                break
    if total <= 0.0:
        return -np.inf
    return -m * ls + math.log(total)


@numba.njit(cache=True)
def _deconvolve(p, q, out):
    # out = pmf of N - B where p = pmf of N, B ~ Bernoulli(q) one of its terms (stable direction)
    L = p.shape[0]
    if q <= 0.5:
        prev = 0.0
        for n in range(L):
            v = (p[n] - q * prev) / (1.0 - q)
            if v < 0.0:
                v = 0.0
            out[n] = v
            prev = v
    else:
        out[L - 1] = 0.0
        for n in range(L - 1, 0, -1):
            v = (p[n] - (1.0 - q) * out[n]) / q
            if v < 0.0:
                v = 0.0
            out[n - 1] = v


@numba.njit(cache=True)
def _factor(succ, times, lo, hi, e1s, e1t, e2s, e2t, q, logq, sumq, pb, exact, counts, distinct, pm_a, pm_b):
    # log factor of one place whose departures are succ[lo:hi] (time order, times[lo:hi]) plus
    # the extra departures (e1s at time e1t), (e2s at e2t) where e*s >= 0
    total = 0.0
    nd = 0
    m = 0
    W = sumq
    i = lo
    use1 = e1s >= 0
    use2 = e2s >= 0
    while True:
        # pick the earliest of: list element i, extra 1, extra 2
        best_t = 1 << 60
        which = -1
        if i < hi:
            best_t = times[i]
            which = 0
        if use1 and e1t < best_t:
            best_t = e1t
            which = 1
        if use2 and e2t < best_t:
            best_t = e2t
            which = 2
        if which < 0:
            break
        if which == 0:
            j = succ[i]
            i += 1
        elif which == 1:
            j = e1s
            use1 = False
        else:
            j = e2s
            use2 = False
        c = counts[j]
        if not exact:
            total += math.log((q[j] + c) / (1.0 + c)) - math.log(W)
            W += (c + 1.0) * (1.0 - q[j]) / (c + 2.0) - c * (1.0 - q[j]) / (c + 1.0)
        if c == 0.0:
            distinct[nd] = j
            nd += 1
        counts[j] = c + 1.0
        m += 1
    if exact and m > 0:
        src = pb
        for r in range(nd):
            total += logq[distinct[r]]
            if r % 2 == 0:
                _deconvolve(src, q[distinct[r]], pm_a)
                src = pm_a
            else:
                _deconvolve(src, q[distinct[r]], pm_b)
                src = pm_b
        total += _log_expect(float(nd), float(m), src)
    for r in range(nd):
        counts[distinct[r]] = 0.0
    return total


@numba.njit(cache=True)
def _departures(z, K):
    T = z.shape[0]
    start = np.zeros(K + 1, np.int64)
    for s in range(T - 1):
        if z[s] >= 0 and z[s + 1] >= 0:
            start[z[s] + 1] += 1
    for k in range(K):
        start[k + 1] += start[k]
    succ = np.empty(start[K], np.int64)
    times = np.empty(start[K], np.int64)
    fill = start[:K].copy()
    for s in range(T - 1):
        a = z[s]
        if a >= 0 and z[s + 1] >= 0:
            succ[fill[a]] = z[s + 1]
            times[fill[a]] = s
            fill[a] += 1
    return start, succ, times


@numba.njit(cache=True)
def _itm_conditional(z, t, q, logq, log_start, pb, exact, out):
    K = q.shape[0]
    T = z.shape[0]
    sumq = q.sum()
    start, succ, times = _departures(z, K)
    counts = np.zeros(K)
    distinct = np.empty(T + 2, np.int64)
    pm_a = np.empty(pb.shape[0])
    pm_b = np.empty(pb.shape[0])
    a = z[t - 1] if t > 0 else -1
    b = z[t + 1] if t < T - 1 else -1
    delta = np.zeros(K)
    if b >= 0:
        empty_delta = _factor(succ, times, 0, 0, b, t, -1, 0, q, logq, sumq, pb, exact, counts, distinct, pm_a, pm_b)
        for k in range(K):
            lo, hi = start[k], start[k + 1]
            if hi == lo:
                delta[k] = empty_delta
            elif k != a:
                base = _factor(succ, times, lo, hi, -1, 0, -1, 0, q, logq, sumq, pb, exact, counts, distinct, pm_a, pm_b)
                delta[k] = _factor(succ, times, lo, hi, b, t, -1, 0, q, logq, sumq, pb, exact, counts, distinct,
                                   pm_a, pm_b) - base
    if a < 0:
        for k in range(K):
            out[k] = log_start[k] + delta[k]
    elif exact:
        # f(S_a + {k}, m_a + 1): one value for k in S_a; otherwise one deconvolution of the
        # Poisson-binomial of the complement of S_a by q_k
        lo, hi = start[a], start[a + 1]
        nd = 0
        sum_logq = 0.0
        for i in range(lo, hi):
            j = succ[i]
            if counts[j] == 0.0:
                distinct[nd] = j
                nd += 1
                sum_logq += logq[j]
            counts[j] += 1.0
        m = float(hi - lo + 1)
        base = pb.copy()
        for r in range(nd):
            _deconvolve(base, q[distinct[r]], pm_a)
            base[:] = pm_a
        inside = sum_logq + _log_expect(float(nd), m, base)
        for k in range(K):
            if k == a:
                continue
            if counts[k] > 0.0:
                out[k] = inside + delta[k]
            else:
                if q[k] < 1e-17:
                    e = _log_expect(float(nd + 1), m, base)
                else:
                    _deconvolve(base, q[k], pm_b)
                    e = _log_expect(float(nd + 1), m, pm_b)
                out[k] = sum_logq + logq[k] + e + delta[k]
        for r in range(nd):
            counts[distinct[r]] = 0.0
        out[a] = _factor(succ, times, lo, hi, a, t - 1, b, t, q, logq, sumq, pb, exact, counts, distinct, pm_a, pm_b)
    else:
        lo, hi = start[a], start[a + 1]
        for k in range(K):
            if k != a:
                out[k] = _factor(succ, times, lo, hi, k, t - 1, -1, 0, q, logq, sumq, pb, exact, counts, distinct,
                                 pm_a, pm_b) + delta[k]
        out[a] = _factor(succ, times, lo, hi, a, t - 1, b, t, q, logq, sumq, pb, exact, counts, distinct, pm_a, pm_b)


@numba.njit(cache=True)
def _itm_log_prior(z, q, logq, log_start, pb, exact):
    K = q.shape[0]
    T = z.shape[0]
    sumq = q.sum()
    start, succ, times = _departures(z, K)
    counts = np.zeros(K)
    distinct = np.empty(T + 2, np.int64)
    pm_a = np.empty(pb.shape[0])
    pm_b = np.empty(pb.shape[0])
    total = log_start[z[0]]
    for k in range(K):
        if start[k + 1] > start[k]:
            total += _factor(succ, times, start[k], start[k + 1], -1, 0, -1, 0, q, logq, sumq, pb, exact, counts,
                             distinct, pm_a, pm_b)
    return total



# incremental exact-network state for the compiled sweep: transition counts trans[i, j],
# departures m[i], distinct successors nd[i], sum of log q over each successor set, and a cache
# of each place's Poisson-binomial pmf of the complement of its successor set


@numba.njit(cache=True)
def _net_change(i, j, delta, trans, m, nd, sumlogq, valid, logq):
    before = trans[i, j]
    trans[i, j] = before + delta
    m[i] += delta
    if before == 0 and delta > 0:
        nd[i] += 1
        sumlogq[i] += logq[j]
        valid[i] = False
    elif before + delta == 0 and delta < 0:
        nd[i] -= 1
        sumlogq[i] -= logq[j]
        valid[i] = False


_NET_ROWS = 4
"""Rows of the pmf cache per place (:func:`_net_pmf`): the successor sets last seen."""


@numba.njit(cache=True)
def _net_pmf(i, trans, nd, q, pb, cache, valid, scratch, slots):
    # the row of cache (_NET_ROWS rows a place, row c K + i) that holds the Poisson-binomial pmf
    # of the complement of place i's successor set. Each row keeps its set (successors, how
    # many) and a generation number that keys the values derived from it: a set that comes back
    # (a departure removed and restored, as every update of z_t does, or the same map a sweep
    # later) finds its row again instead of nd deconvolutions; a new set replaces the rows in
    # turn. The same values either way (the deconvolutions run in the same order)
    cur, sset, snd, sgen, turn = slots
    K = q.shape[0]
    if valid[i]:
        return cur[i]
    for c in range(_NET_ROWS):
        r = cur[i] if c == 0 else (c - 1 if c - 1 < cur[i] // K else c) * K + i
        if snd[r] == nd[i]:
            same = True
            for x in range(snd[r]):
                if trans[i, sset[r, x]] == 0:
                    same = False
                    break
            if same:
                cur[i] = r
                valid[i] = True
                return r
    r = turn[i] * K + i
    turn[i] = (turn[i] + 1) % _NET_ROWS
    cache[r, :] = pb
    x = 0
    for j in range(K):
        if trans[i, j] > 0:
            _deconvolve(cache[r], q[j], scratch)
            cache[r, :] = scratch
            sset[r, x] = j
            x += 1
    snd[r] = x
    sgen[_NET_ROWS * K] += 1
    sgen[r] = sgen[_NET_ROWS * K]
    cur[i] = r
    valid[i] = True
    return r


@numba.njit(cache=True)
def _net_work(K, L, T):
    """The pmf cache (_NET_ROWS K rows) and the scratch and caches of
    :func:`_net_conditional_exact` (capacity K, pmf length L, T observations): the rows'
    bookkeeping of :func:`_net_pmf` and the values derived from a row, keyed by its generation
    and the place's departures, so that a place whose successor set and departures are as before
    reuses them (the same values, computed once). Valid while q and pb are those of its data."""
    W = T + 2
    R = _NET_ROWS * K
    # keys are generation (>= 1) x W + departures: 0 matches none
    slots = (np.arange(K), np.empty((R, K), np.int64), np.full(R, -1, np.int64), np.zeros(R + 1, np.int64),
             np.zeros(K, np.int64))
    return np.zeros((R, L)), (slots,
            np.empty((R, 2)), np.zeros((R, 2), np.int64),  # f(row, m) = log E[(nd + N)^-m] by m's parity, its key
            np.empty((R, K)), np.zeros((R, K), np.int64),  # the successor b's term of a place, its key
            np.empty((R, K)), np.zeros(R, np.int64),  # the predecessor a's terms for each k, its key
            np.empty((R, K + 1)), np.zeros((R, K + 1), np.int64),  # a's own term for each b + 1, its key
            np.empty(K), np.empty(L), np.empty(L), np.empty(L), W)  # delta, powers, two pmf buffers


@numba.njit(cache=True)
def _net_f(k, r, mk, nd, cache, sgen, fval, fkey, W):
    # _log_expect(nd[k], mk, P) for place k's pmf P = cache[r], computed once per row generation
    key = sgen[r] * W + mk
    p = mk & 1
    if fkey[r, p] != key:
        fval[r, p] = _log_expect(float(nd[k]), float(mk), cache[r])
        fkey[r, p] = key
    return fval[r, p]


@numba.njit(cache=True)
def _net_conditional_exact(z, t, trans, m, nd, sumlogq, cache, valid, q, logq, log_start, pb, out, scratch, moments,
                           work):
    K = q.shape[0]
    T = z.shape[0]
    L = pb.shape[0]
    slots, fval, fkey, gval, gkey, eval_, ekey, hval, hkey, delta, powers, buf_a, buf_b, W = work
    sgen = slots[3]
    a = z[t - 1] if t > 0 else -1
    b = z[t + 1] if t < T - 1 else -1
    delta[:] = 0.0
    if b >= 0:
        _deconvolve(pb, q[b], scratch)
        empty_delta = logq[b] + _log_expect(1.0, 1.0, scratch)
        for k in range(K):
            if m[k] == 0:
                delta[k] = empty_delta
            elif k != a:
                r = _net_pmf(k, trans, nd, q, pb, cache, valid, scratch, slots)
                base = _net_f(k, r, m[k], nd, cache, sgen, fval, fkey, W)
                if trans[k, b] > 0:
                    delta[k] = _net_f(k, r, m[k] + 1, nd, cache, sgen, fval, fkey, W) - base
                else:
                    key = sgen[r] * W + m[k]
                    if gkey[r, b] != key:
                        _deconvolve(cache[r], q[b], scratch)
                        gval[r, b] = _log_expect(float(nd[k] + 1), float(m[k] + 1), scratch)
                        gkey[r, b] = key
                    delta[k] = logq[b] + gval[r, b] - base
    if a < 0:
        for k in range(K):
            out[k] = log_start[k] + delta[k]
        return
    ra = _net_pmf(a, trans, nd, q, pb, cache, valid, scratch, slots)
    P = cache[ra]
    s = float(nd[a])
    mm = float(m[a] + 1)
    inside = sumlogq[a] + _net_f(a, ra, m[a] + 1, nd, cache, sgen, fval, fkey, W)
    ls1 = _log_int(s + 1.0)
    key = sgen[ra] * W + m[a]
    if ekey[ra] != key:
        # moments[r] = sum_n P(n) (s + 1 + n + r)^-mm, scaled by (s + 1)^mm: then for q <= 1/2,
        # E[(s + 1 + N_{-S-k})^-mm] = (1 / (1 - q)) sum_r (-q / (1 - q))^r moments[r] (the forward
        # deconvolution written as a series), O(1) terms for the small q of most labels
        # (the power of s + 1 + n + r depends on n + r only: L of them, not L^2; the same values)
        for i in range(L):
            powers[i] = math.exp(-mm * (_log_int(s + 1.0 + i) - ls1))
        for r in range(L):
            acc = 0.0
            for n in range(L - r):
                if P[n] > 0.0:
                    acc += P[n] * powers[n + r]
            moments[r] = acc
        for k in range(K):
            if k == a or trans[a, k] > 0:
                continue
            qk = q[k]
            if qk <= 0.5:
                rho = qk / (1.0 - qk)
                total = 0.0
                power = 1.0
                for r in range(L):
                    term = power * moments[r]
                    total += term
                    power *= -rho
                    if abs(term) < 1e-18 * abs(total) or power == 0.0:
                        break
                e = -mm * ls1 + math.log(total / (1.0 - qk)) if total > 0.0 else -np.inf
            else:
                _deconvolve(P, qk, scratch)
                e = _log_expect(s + 1.0, mm, scratch)
            eval_[ra, k] = e
        ekey[ra] = key
    for k in range(K):
        if k == a:
            continue
        if trans[a, k] > 0:
            out[k] = inside + delta[k]
        else:
            out[k] = sumlogq[a] + logq[k] + eval_[ra, k] + delta[k]
    # k == a: a gains the successor a (at t - 1) and b (at t)
    extra = 0.0
    s2 = s
    mm2 = mm + (1.0 if b >= 0 else 0.0)
    src = P
    fresh = hkey[ra, b + 1] != key
    if trans[a, a] == 0:
        if fresh:
            _deconvolve(src, q[a], buf_a)
            src = buf_a
        extra += logq[a]
        s2 += 1.0
    if b >= 0 and b != a and trans[a, b] == 0:
        if fresh:
            _deconvolve(src, q[b], buf_b)
            src = buf_b
        extra += logq[b]
        s2 += 1.0
    if fresh:
        hval[ra, b + 1] = _log_expect(s2, mm2, src)
        hkey[ra, b + 1] = key
    out[a] = sumlogq[a] + extra + hval[ra, b + 1]

# the thesis' urn network by Metropolis-within-Gibbs: the exact network's conditional (the
# incremental state above, O(capacity) per observation) proposes z_t, and the urn's own ratio,
# read from each place's departures kept in a time-ordered linked list, accepts


@numba.njit(cache=True)
def _urn_lists(z, K):
    # head[k]: the first departure time of place k (-1: none); nxt / prv: the list links
    T = z.shape[0]
    head = np.full(K, -1, np.int64)
    tail = np.full(K, -1, np.int64)
    nxt = np.full(T, -1, np.int64)
    prv = np.full(T, -1, np.int64)
    for s in range(T - 1):
        k = z[s]
        if tail[k] < 0:
            head[k] = s
        else:
            nxt[tail[k]] = s
            prv[s] = tail[k]
        tail[k] = s
    return head, nxt, prv


@numba.njit(cache=True)
def _urn_unlink(k, t, head, nxt, prv):
    if prv[t] >= 0:
        nxt[prv[t]] = nxt[t]
    else:
        head[k] = nxt[t]
    if nxt[t] >= 0:
        prv[nxt[t]] = prv[t]
    nxt[t] = -1
    prv[t] = -1


@numba.njit(cache=True)
def _urn_insert(k, t, head, nxt, prv):
    # O(departures of k): walk to the first departure after t
    before = -1
    s = head[k]
    while s >= 0 and s < t:
        before = s
        s = nxt[s]
    prv[t] = before
    nxt[t] = s
    if before >= 0:
        nxt[before] = t
    else:
        head[k] = t
    if s >= 0:
        prv[s] = t


@numba.njit(cache=True)
def _urn_factor(i, z, t, head, nxt, q, sumq, counts, distinct):
    # log urn factor (eq. 7.13-7.25 as in _factor) of place i's departures in time order: its
    # list, plus the departure at t (not in any list) when z[t] == i; successors read from z
    T = z.shape[0]
    extra = t if (t < T - 1 and z[t] == i) else -1
    total = 0.0
    W = sumq
    nd = 0
    s = head[i]
    while True:
        if extra >= 0 and (s < 0 or extra < s):
            d = extra
            extra = -1
        elif s >= 0:
            d = s
            s = nxt[s]
        else:
            break
        j = z[d + 1]
        c = counts[j]
        total += math.log((q[j] + c) / (1.0 + c)) - math.log(W)
        W += (c + 1.0) * (1.0 - q[j]) / (c + 2.0) - c * (1.0 - q[j]) / (c + 1.0)
        if c == 0.0:
            distinct[nd] = j
            nd += 1
        counts[j] = c + 1.0
    for r in range(nd):
        counts[distinct[r]] = 0.0
    return total


@numba.njit(cache=True)
def _urn_delta(z, t, k, c, head, nxt, q, sumq, log_start, counts, distinct):
    # log p_urn(z_t = k, z_-t) - log p_urn(z_t = c, z_-t) (z[t] = -1 on entry and exit): the
    # factors of z[t-1], c and k, and the start term; O(their departures)
    a = z[t - 1] if t > 0 else -1
    total = 0.0
    for r in range(3):
        p = a if r == 0 else (c if r == 1 else k)
        if p < 0 or (r >= 1 and p == a) or (r == 2 and p == c):
            continue
        z[t] = k
        fk = _urn_factor(p, z, t, head, nxt, q, sumq, counts, distinct)
        z[t] = c
        fc = _urn_factor(p, z, t, head, nxt, q, sumq, counts, distinct)
        total += fk - fc
    z[t] = -1
    if t == 0:
        total += log_start[k] - log_start[c]
    return total


@numba.njit(cache=True)
def _laser_move(t, k, sign, lsum, lsq, lap, lpar):
    # the laser statistics of place k gain (sign 1) or lose (-1) scan t: lsum[k, r] = sum over
    # members m of lap[m, r] (LaserSensor.add), lsq the squares (combine="sum" only)
    Tl = lap.shape[1]
    if Tl == 0:
        return
    for r in range(Tl):
        lsum[k, r] += sign * lap[t, r]
    if lpar[1] == 2.0:
        for r in range(Tl):
            lsq[k, r] += sign * lap[t, r] * lap[t, r]


@numba.njit(cache=True)
def _laser_lp(t, k, n, lsum, lsq, lpar):
    # LaserSensor.log_predictive of scan t at place k
    s = lpar[0]
    empty = -0.5 * math.log(2.0 * math.pi) - math.log(s) - 0.5
    if lpar[1] == 1.0:
        if n[k] > 0.5:
            avg = lsum[k, t] / max(n[k], 1.0)
            return -0.5 * math.log(2.0 * math.pi) - math.log(s) - 0.5 * (avg / s) ** 2
        return empty
    return empty - 0.5 * (lsq[k, t] - n[k] * s * s) / (s * s)


@numba.njit(cache=True)
def _sweep_conjugate(z, u, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, is_itm, exact, alpha, q, logq, log_start, pb,
                     urn_mh, u_mh, net_work):
    # one sweep with Beta-Bernoulli and known-variance Gaussian sensor dimensions (and a laser
    # sensor's match errors, _conjugate), in place on z; net_work: _net_work(K, L, T) of this
    # data for the exact network (its caches carry over from sweep to sweep), else any
    T = z.shape[0]
    Db = bern.shape[1]
    Dg = gauss.shape[1]
    ones = np.zeros((K, Db))
    sums = np.zeros((K, Dg))
    n = np.zeros(K)
    Tl = lap.shape[1]
    lsum = np.zeros((K if Tl > 0 else 0, Tl))
    lsq = np.zeros((K if Tl > 0 and lpar[1] == 2.0 else 0, Tl))
    for t in range(T):
        for d in range(Db):
            ones[z[t], d] += bern[t, d]
        for d in range(Dg):
            sums[z[t], d] += gauss[t, d]
        n[z[t]] += 1.0
        _laser_move(t, z[t], 1.0, lsum, lsq, lap, lpar)
    out = np.empty(K)
    logw = np.empty(K)
    log_alpha = math.log(alpha) if alpha > 0.0 else 0.0
    half_log_2pi = 0.5 * math.log(2.0 * math.pi)
    urn_mh = urn_mh and is_itm and not exact
    incremental = is_itm and (exact or urn_mh)
    L = pb.shape[0]
    # the network state exists only for the exact ITM: the PTM (capacity T) allocates no K x K
    Kn = K if incremental else 0
    trans = np.zeros((Kn, Kn), np.int64)
    m = np.zeros(K, np.int64)
    nd = np.zeros(K, np.int64)
    sumlogq = np.zeros(K)
    valid = np.zeros(K, np.bool_)
    scratch = np.empty(L)
    moments = np.empty(L)
    cache, work = net_work
    if incremental:
        for t in range(T - 1):
            _net_change(z[t], z[t + 1], 1, trans, m, nd, sumlogq, valid, logq)
    head, nxt, prv = _urn_lists(z if urn_mh else z[:0], K if urn_mh else 0)
    sumq = q.sum()
    ucounts = np.zeros(K if urn_mh else 0)
    udistinct = np.empty(T + 2 if urn_mh else 0, np.int64)
    # PTM: labels above the highest in use + 1 have weight 0 (new places take the lowest free
    # label), so the loops stop there: O(places) per update instead of O(capacity)
    hi = 0
    for t in range(T):
        if z[t] > hi:
            hi = z[t]
    for t in range(T):
        k0 = z[t]
        for d in range(Db):
            ones[k0, d] -= bern[t, d]
        for d in range(Dg):
            sums[k0, d] -= gauss[t, d]
        n[k0] -= 1.0
        _laser_move(t, k0, -1.0, lsum, lsq, lap, lpar)
        while hi > 0 and n[hi] == 0.0:
            hi -= 1
        Kp = K if is_itm else min(K, hi + 2)
        if incremental:
            if t > 0:
                _net_change(z[t - 1], k0, -1, trans, m, nd, sumlogq, valid, logq)
            if t < T - 1:
                _net_change(k0, z[t + 1], -1, trans, m, nd, sumlogq, valid, logq)
        if urn_mh and t < T - 1:
            _urn_unlink(k0, t, head, nxt, prv)
        z[t] = -1
        if incremental:
            _net_conditional_exact(z, t, trans, m, nd, sumlogq, cache, valid, q, logq, log_start, pb, out,
                                   scratch, moments, work)
        elif is_itm:
            _itm_conditional(z, t, q, logq, log_start, pb, exact, out)
        else:
            free = -1
            for k in range(Kp):
                if n[k] > 0.0:
                    out[k] = math.log(n[k])
                else:
                    out[k] = -np.inf
                    if free < 0:
                        free = k
            out[free] = log_alpha
        empty_lp = np.nan
        best = -np.inf
        for k in range(Kp):
            if out[k] == -np.inf:
                logw[k] = -np.inf
                continue
            if n[k] == 0.0 and empty_lp == empty_lp:
                lp = empty_lp
            else:
                lp = 0.0
                for d in range(Db):
                    p1 = (ba[d] + ones[k, d]) / (ba[d] + bb[d] + n[k])
                    lp += math.log(p1) if bern[t, d] > 0.5 else math.log(1.0 - p1)
                for d in range(Dg):
                    prec = 1.0 / v0[d] + n[k] / v[d]
                    mean = (mu0[d] / v0[d] + sums[k, d] / v[d]) / prec
                    var = 1.0 / prec + v[d]
                    diff = gauss[t, d] - mean
                    lp -= half_log_2pi + 0.5 * math.log(var) + 0.5 * diff * diff / var
                if Tl > 0:
                    lp += _laser_lp(t, k, n, lsum, lsq, lpar)
                if n[k] == 0.0:
                    empty_lp = lp
            logw[k] = out[k] + lp
            if logw[k] > best:
                best = logw[k]
        total = 0.0
        for k in range(Kp):
            logw[k] = math.exp(logw[k] - best)
            total += logw[k]
        target = u[t] * total
        acc = 0.0
        knew = Kp - 1
        for k in range(Kp):
            acc += logw[k]
            if acc > target:
                knew = k
                break
        while logw[knew] == 0.0 and knew > 0:
            knew -= 1
        if urn_mh and knew != k0:
            # the exact network's conditional proposed knew: accept by the urn's ratio over the
            # proposal's (the sensor parts cancel)
            log_r = _urn_delta(z, t, knew, k0, head, nxt, q, sumq, log_start, ucounts, udistinct) - (out[knew] - out[k0])
            if not math.log(max(u_mh[t], 1e-300)) < log_r:
                knew = k0
        if urn_mh and t < T - 1:
            _urn_insert(knew, t, head, nxt, prv)
        z[t] = knew
        if incremental:
            if t > 0:
                _net_change(z[t - 1], knew, 1, trans, m, nd, sumlogq, valid, logq)
            if t < T - 1:
                _net_change(knew, z[t + 1], 1, trans, m, nd, sumlogq, valid, logq)
        for d in range(Db):
            ones[knew, d] += bern[t, d]
        for d in range(Dg):
            sums[knew, d] += gauss[t, d]
        n[knew] += 1.0
        _laser_move(t, knew, 1.0, lsum, lsq, lap, lpar)
        if knew > hi:
            hi = knew


@numba.njit(cache=True)
def _conjugate_log_likelihood(z, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar):
    # sum over places of the closed-form marginals (ObstacleSensor / OdometrySensor.log_marginal)
    # and the laser's product of predictives with each place's scans in time order
    T = z.shape[0]
    Db = bern.shape[1]
    Dg = gauss.shape[1]
    ones = np.zeros((K, Db))
    sx = np.zeros((K, Dg))
    sxx = np.zeros((K, Dg))
    n = np.zeros(K)
    for t in range(T):
        k = z[t]
        n[k] += 1.0
        for d in range(Db):
            ones[k, d] += bern[t, d]
        for d in range(Dg):
            x = gauss[t, d] - mu0[d]
            sx[k, d] += x
            sxx[k, d] += x * x
    total = 0.0
    log_2pi = math.log(2.0 * math.pi)
    for k in range(K):
        if n[k] == 0.0:
            continue
        for d in range(Db):
            a1 = ba[d] + ones[k, d]
            b1 = bb[d] + n[k] - ones[k, d]
            total += (math.lgamma(a1) + math.lgamma(b1) - math.lgamma(a1 + b1)
                      - math.lgamma(ba[d]) - math.lgamma(bb[d]) + math.lgamma(ba[d] + bb[d]))
        for d in range(Dg):
            s_, s0 = v[d], v0[d]
            quad = sxx[k, d] / s_ - s0 * sx[k, d] * sx[k, d] / (s_ * (s_ + n[k] * s0))
            logdet = (n[k] - 1.0) * math.log(s_) + math.log(s_ + n[k] * s0)
            total -= 0.5 * (n[k] * log_2pi + logdet + quad)
    Tl = lap.shape[1]
    if Tl > 0:
        lsum = np.zeros((K, Tl))
        lsq = np.zeros((K if lpar[1] == 2.0 else 0, Tl))
        seen = np.zeros(K)
        for t in range(T):
            k = z[t]
            total += _laser_lp(t, k, seen, lsum, lsq, lpar)
            _laser_move(t, k, 1.0, lsum, lsq, lap, lpar)
            seen[k] += 1.0
    return total


def itm_log_conditional(z: np.ndarray, t: int, data: MapData) -> np.ndarray:
    """Network part of ``log p(z_t = k | z_-t)`` up to a constant, for every label ``k``; ``z`` is
    an int64 array with ``z[t] = -1``. Shape ``(capacity,)``."""
    out = np.empty(data.capacity)
    _itm_conditional(z, t, data.q, data.log_q, data.log_start, data.pb, data.prior.edge_model == "exact", out)
    return out


# ----------------------------------------------------------------------------------------------

def _network_log_prior(z: np.ndarray, data: MapData) -> float:
    if isinstance(data.prior, ITMPrior):
        return float(_itm_log_prior(z, data.q, data.log_q, data.log_start, data.pb, data.prior.edge_model == "exact"))
    return crp_log_prob(z.tolist(), float(data.prior.alpha))


def log_joint_parts(assignment: Tensor | np.ndarray | Sequence[int], data: MapData) -> tuple[float, float]:
    """``(log p(x | z), log p(z))`` of an assignment (labels as given)."""
    z = np.asarray(torch.as_tensor(assignment).cpu().numpy(), dtype=np.int64)
    if data.conjugate is not None:
        return float(_conjugate_log_likelihood(z, data.capacity, *data.conjugate)), _network_log_prior(z, data)
    loglik = 0.0
    order = np.argsort(z, kind="stable")
    bounds = np.flatnonzero(np.diff(z[order])) + 1
    for block in np.split(order, bounds):
        if len(block):
            loglik += data.sensor.log_marginal(data.data, block.tolist())
    return float(loglik), _network_log_prior(z, data)


def _state(z: np.ndarray, data: MapData, sweeps: int) -> MapState:
    loglik, logprior = log_joint_parts(z, data)
    active = np.zeros(data.capacity, dtype=bool)
    active[z] = True
    return MapState(torch.as_tensor(z.copy()), torch.as_tensor(active), loglik, loglik + logprior, sweeps)


def initial_state(data: MapData, generator: torch.Generator, init: str = "random") -> MapState:
    """``"random"``: labels uniform over ``min(capacity, T)`` (the thesis' start), ``"one"``:
    everything at label 0, ``"all"``: one place per observation (needs capacity >= T)."""
    T, K = data.num_observations, data.capacity
    if init == "random":
        z = torch.randint(0, min(K, T), (T,), generator=generator).numpy().astype(np.int64)
    elif init == "one":
        z = np.zeros(T, dtype=np.int64)
    elif init == "all":
        if K < T:
            raise ValueError(f"initial_state: init='all' needs capacity >= T = {T}, got {K}")
        z = np.arange(T, dtype=np.int64)
    else:
        raise ValueError(f"initial_state: init must be 'random', 'one' or 'all', got {init!r}")
    return _state(z, data, 0)


def _label_swaps(z: np.ndarray, data: MapData, generator: torch.Generator) -> None:
    """ITM only: Metropolis-Hastings moves that swap two labels, one proposal per place in use.

    Labels matter in the ITM (``q_j = g^j``) and single-site Gibbs moves a whole place to
    another label only through unlikely intermediate states. The proposal picks ``i`` among the
    labels in use and ``j`` among all others and exchanges them; it is symmetric (the swap keeps
    the number of labels in use and is its own inverse), the sensor factor is unchanged, so the
    acceptance probability is ``min(1, p_net(z') / p_net(z))``. In place on ``z``."""
    K = data.capacity
    exact = data.prior.edge_model == "exact"
    occupied = np.flatnonzero(np.bincount(z, minlength=K))
    if K < 2:
        return
    u = torch.rand(3 * len(occupied), generator=generator, dtype=torch.float64).numpy()
    _label_swaps_compiled(z, u, K, data.q, data.log_q, data.log_start, data.pb, exact)


@numba.njit(cache=True)
def _pair_similarity(lo, hi, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, out):
    # rows lo..hi-1 of pair_weights' similarity for the compiled sensor form: out[r, j] =
    # log p(x_{lo+r} | a place holding j alone) - log p(x_{lo+r} | an empty place), the
    # sensor's conjugate predictives (Beta-Bernoulli, known-variance Gaussian, and the laser's
    # match error e_{j t}: both combine modes give -(e^2 - s^2) / (2 s^2) for one member)
    T = out.shape[1]
    for r in range(hi - lo):
        t = lo + r
        base = 0.0
        for d in range(bern.shape[1]):
            p0 = ba[d] / (ba[d] + bb[d])
            base += math.log(p0) if bern[t, d] > 0.5 else math.log(1.0 - p0)
        for d in range(gauss.shape[1]):
            var0 = v0[d] + v[d]
            diff = gauss[t, d] - mu0[d]
            base -= 0.5 * math.log(var0) + 0.5 * diff * diff / var0
        for j in range(T):
            lp = 0.0
            for d in range(bern.shape[1]):
                p1 = (ba[d] + bern[j, d]) / (ba[d] + bb[d] + 1.0)
                lp += math.log(p1) if bern[t, d] > 0.5 else math.log(1.0 - p1)
            for d in range(gauss.shape[1]):
                prec = 1.0 / v0[d] + 1.0 / v[d]
                mean = (mu0[d] / v0[d] + gauss[j, d] / v[d]) / prec
                var = 1.0 / prec + v[d]
                diff = gauss[t, d] - mean
                lp -= 0.5 * math.log(var) + 0.5 * diff * diff / var
            if lap.shape[1] > 0:
                e = lap[j, t] / lpar[0]
                lp -= 0.5 * (e * e - 1.0)
            out[r, j] = lp - base


def pair_weights(data: MapData, temperature: float = 1.0, partners: int = 64) -> np.ndarray:
    """The split-merge moves' similarity weights: ``w_ij ∝ exp(s_ij / temperature)``, ``s_ij
    = log p(x_i | x_j) - log p(x_i)`` by the sensor's predictive (a place holding ``j`` alone
    against an empty one; pointwise mutual information, symmetric for a sensor with a true
    marginal), ``w_ii = 0``. Row ``i`` keeps its ``k = min(partners, T - 1)`` most similar
    partners exactly and spreads the rest of its weight evenly over the other ``T - 1 - k``
    (every partner while ``T <= partners + 1``, by default 65 observations: Two Squares,
    Austin, the 20-30 scans of a CARMEN log): a ``(T, 2 k + 1)`` float64 table, per row the
    cumulative weights of the partners in index order, the row's total weight, then the
    partners' indices; O(T k) memory, computed ``B`` rows at a time in O(B T).

    A function of the data only, so a move that draws its pair partly from it keeps the pair's
    probability equal in both directions (it cancels from the acceptance ratio); merges of
    similar places and splits of places holding dissimilar observations are then proposed
    more often. The compiled sensor form (conjugate sensors, the laser) is read directly;
    otherwise ``T`` calls of the sensor's predictive over ``T + 1`` places (place ``j`` holding
    observation ``j`` alone, the last one empty), each giving a row."""
    if not temperature > 0:
        raise ValueError(f"pair_weights: temperature must be positive, got {temperature}")
    if isinstance(partners, bool) or not isinstance(partners, (int, np.integer)) or partners < 1:
        raise ValueError(f"pair_weights: partners must be a positive int, got {partners!r}")
    sensor, d, T = data.sensor, data.data, data.num_observations
    if T < 2:
        return np.zeros((0, 0))
    k = min(int(partners), T - 1)
    table = np.empty((T, 2 * k + 1))
    stats = None
    if data.conjugate is None:
        stats = sensor.empty_stats(d, T + 1)
        for j in range(T):
            sensor.add(stats, d, j, j)
    B = max(1, min(T, (1 << 20) // T))
    block = np.empty((B, T))
    for lo in range(0, T, B):
        hi = min(T, lo + B)
        s = block[:hi - lo]
        if stats is None:
            _pair_similarity(lo, hi, *data.conjugate, s)
        else:
            for t in range(lo, hi):
                lp = np.asarray(sensor.log_predictive(stats, d, t), dtype=np.float64)
                s[t - lo] = lp[:T] - lp[T]
        s /= float(temperature)
        # a floor under -inf and NaN, so that the diagonal (-inf) ranks strictly last
        np.copyto(s, np.where(s > -1e300, np.minimum(s, 1e300), -1e300))
        rows = np.arange(hi - lo)
        s[rows, rows + lo] = -np.inf
        idx = np.sort(np.argpartition(-s, k - 1, axis=1)[:, :k], axis=1)
        top = np.take_along_axis(s, idx, axis=1)
        peak = top.max(axis=1, keepdims=True)
        w = np.exp(s - peak)
        kept = np.take_along_axis(w, idx, axis=1)
        np.put_along_axis(w, idx, 0.0, axis=1)
        out = table[lo:hi]
        np.cumsum(kept, axis=1, out=out[:, :k])
        out[:, k] = out[:, k - 1] + (w.sum(axis=1) if k < T - 1 else 0.0)
        out[:, k + 1:] = idx
    return table


ALLOCATIONS = ("random", "sequential", "joint", "restricted")
"""The split-merge moves' allocations (:func:`split_merge`)."""


def split_merge(z: np.ndarray, data: MapData, generator: torch.Generator, moves: int = 1,
                allocation: str = "random", compiled: bool = True) -> int:
    """Split-merge Metropolis-Hastings moves (Jain and Neal 2004; by default with a random
    launch and no intermediate restricted scans), exact for the joint of :func:`log_joint_parts`,
    in place on ``z``; returns the number accepted.

    Each move draws an ordered pair of observations ``(i, j)``, ``i != j``, uniformly. If they
    share a place ``S``, it proposes to split it: ``i`` keeps ``S``'s label, ``j`` opens a place
    with a label drawn from the ``U`` unused ones (ITM: with probability ``q_l / sum_free q``,
    as the blocked move's new place, so that a split rarely proposes a label the network factor
    ``prod q_j`` rules out; PTM: the lowest), every other member of ``S`` joins either side with
    probability 1/2 (allocation probability ``2^-(|S|-2)``). Otherwise it proposes to merge
    ``j``'s place into ``i``'s (probability 1; ``i``'s label stays). The split of ``S`` and the
    merge of its two halves are each other's only reverse moves, so the acceptance ratio is
    ``p(z') / p(z)`` divided by the split's allocation and label probabilities (a split) or
    times those of the split that would undo the merge (a merge: the label ``j``'s place had,
    among the labels unused after the merge). The PTM's state is a partition (its labels are
    renumbered after every move), so there the label probability is 1.

    ``allocation="sequential"`` (Dahl 2003's sequentially allocated split): the other members,
    in a uniformly random order, join the side whose sensor predictive given the members placed
    so far is likelier, with that probability; the split's proposal probability is the product
    of those choices, and a merge computes it for the split that would undo it (same order
    distribution), replacing ``2^-(|S|-2)`` in both ratios. ``allocation="restricted"`` (Jain
    and Neal 2004 proper): a random launch, one restricted Gibbs scan of the other members
    between the two labels by the whole joint, then a final scan whose probability (drawn for a
    split, of the original sides for a merge) replaces it. ``allocation="joint"``: sequential
    allocation by the whole joint, the network included: from the merged place (every other
    member at ``i``'s label, ``j`` at the new one), the members in a uniformly random order each
    move to ``j``'s side with its conditional probability under the joint given the members
    placed so far (those not yet placed still at ``i``'s label); a merge scores the split that
    would undo it the same way.

    With a compiled sensor form (:func:`_conjugate`; conjugate sensors and the laser sensor) the
    random, sequential and joint moves are compiled (``compiled=False``: this generic path, the same
    draws). Randomness: ``4 + 2 T`` uniforms per move, drawn up front (the pair, the label, the
    acceptance, one key per observation for the order or the random sides, one per choice)."""
    if allocation not in ALLOCATIONS:
        raise ValueError(f"split_merge: allocation must be one of {ALLOCATIONS}, got {allocation!r}")
    T, K = data.num_observations, data.capacity
    if T < 2 or moves < 1:
        return 0
    labelled = isinstance(data.prior, ITMPrior)
    width = 4 + 2 * T
    u = torch.rand(width * moves, generator=generator, dtype=torch.float64).numpy()
    if compiled and data.conjugate is not None and allocation != "restricted":
        exact = labelled and data.prior.edge_model == "exact"
        alpha = 0.0 if labelled else float(data.prior.alpha)
        return int(_split_merge_conjugate(z, u, int(moves), K, *data.conjugate, labelled, exact, alpha,
                                          ALLOCATIONS.index(allocation), data.q, data.log_q, data.log_start, data.pb,
                                          np.zeros((0, 0)) if data.pairs is None else data.pairs))
    ll, lp = log_joint_parts(z, data)
    current = ll + lp
    accepted = 0
    for r in range(moves):
        ur = u[r * width:(r + 1) * width]
        i, j = _pick_pair(ur[0], ur[1], T, np.zeros((0, 0)) if data.pairs is None else data.pairs)
        proposal = z.copy()
        used = np.bincount(z, minlength=K) > 0
        if z[i] == z[j]:
            free = np.flatnonzero(~used)
            if len(free) == 0:
                continue
            members = np.flatnonzero(z == z[i])
            if labelled:
                w = np.cumsum(data.q[free])
                new = int(free[min(int(np.searchsorted(w, ur[2] * w[-1], side="right")), len(free) - 1)])
                log_label = math.log(data.q[new]) - math.log(w[-1])
            else:
                new, log_label = int(free[0]), 0.0
            others = members[(members != i) & (members != j)]
            if allocation == "sequential":
                others = others[np.argsort(ur[4 + others], kind="stable")]
                side, log_alloc = _allocate(data, i, j, others, None, ur[4 + T:])
            elif allocation == "joint":
                others = others[np.argsort(ur[4 + others], kind="stable")]
                side, log_alloc = _joint_allocate(data, z, i, j, others, int(z[i]), new, None, ur[4 + T:])
            elif allocation == "restricted":
                side, log_alloc = _restricted(data, z, i, j, others, int(z[i]), new, None, generator)
            else:
                side = ur[4 + others] < 0.5
                log_alloc = -len(others) * math.log(2.0)
            proposal[others[side]] = new
            proposal[j] = new
            log_q = -log_alloc - log_label
            touched = (int(z[i]), new)
        else:
            touched = (int(z[i]), int(z[j]))
            proposal[z == z[j]] = z[i]
            members = np.flatnonzero(proposal == z[i])
            others = members[(members != i) & (members != j)]
            if labelled:
                log_label = math.log(data.q[z[j]]) - math.log(data.q[~used].sum() + data.q[z[j]])
            else:
                log_label = 0.0
            if allocation == "sequential":
                others = others[np.argsort(ur[4 + others], kind="stable")]
                _, log_alloc = _allocate(data, i, j, others, z[others] == z[j], ur[4 + T:])
            elif allocation == "joint":
                others = others[np.argsort(ur[4 + others], kind="stable")]
                _, log_alloc = _joint_allocate(data, z, i, j, others, int(z[i]), int(z[j]), z[others] == z[j], ur[4 + T:])
            elif allocation == "restricted":
                _, log_alloc = _restricted(data, z, i, j, others, int(z[i]), int(z[j]), z[others] == z[j], generator)
            else:
                log_alloc = -len(others) * math.log(2.0)
            log_q = log_alloc + log_label
        if data.conjugate is None:  # a user-written sensor: only the two places involved change
            pll = ll + sum(_place_log_marginal(proposal, data, k) - _place_log_marginal(z, data, k) for k in touched)
            plp = _network_log_prior(proposal, data)
        else:
            pll, plp = log_joint_parts(proposal, data)
        if plp + pll == -math.inf:
            continue
        if math.log(max(ur[3], 1e-300)) < pll + plp - current + log_q:
            z[:] = proposal
            ll, current = pll, pll + plp
            accepted += 1
    return accepted


@numba.njit(cache=True)
def _crp_log(z, K, alpha):
    # the CRP's log partition probability up to a constant: places log alpha + sum lgamma(size)
    n = np.zeros(K)
    for t in range(z.shape[0]):
        n[z[t]] += 1.0
    total = 0.0
    for k in range(K):
        if n[k] > 0.0:
            total += math.log(alpha) + math.lgamma(n[k])
    return total


@numba.njit(cache=True)
def _pick_pair(u0, u1, T, pairs):
    # the ordered pair of a split-merge move: i uniform; j uniform among the others, or (pairs
    # given, with probability 1/2) from row i of the similarity table (pair_weights: k partners'
    # cumulative weights, the row's total, the partners); independent of the state
    i = min(int(u0 * T), T - 1)
    if pairs.shape[0] > 0 and u1 >= 0.5:
        k = (pairs.shape[1] - 1) // 2
        row = pairs[i]
        target = (2.0 * u1 - 1.0) * row[k]
        if target < row[k - 1] or not row[k] > row[k - 1]:  # one of the k partners
            m = min(int(np.searchsorted(row[:k], target, side="right")), k - 1)
            while m > 0 and row[m] == row[m - 1]:  # round-off onto an empty bin
                m -= 1
            return i, int(row[k + 1 + m])
        # the rest of the weight: uniform over the T - 1 - k others, the r-th of them in order
        n = T - 1 - k
        j = min(int((target - row[k - 1]) / (row[k] - row[k - 1]) * n), n - 1)
        p, passed = 0, False
        while True:  # step over i and the partners (ascending) at or below j
            if p < k and (passed or row[k + 1 + p] < i):
                e = int(row[k + 1 + p])
                p += 1
            elif not passed:
                e, passed = i, True
            else:
                break
            if e > j:
                break
            j += 1
        return i, j
    v1 = 2.0 * u1 if pairs.shape[0] > 0 else u1
    j = min(int(v1 * (T - 1)), T - 2)
    if j >= i:
        j += 1
    return i, j


@numba.njit(cache=True)
def _place_log_likelihood(z, k, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, members):
    # place k's term of _conjugate_log_likelihood (its closed-form marginals, the laser's
    # predictives of its scans in time order); members: scratch of length T
    T = z.shape[0]
    nk = 0
    for t in range(T):
        if z[t] == k:
            members[nk] = t
            nk += 1
    if nk == 0:
        return 0.0
    total = 0.0
    n = float(nk)
    for d in range(bern.shape[1]):
        ones = 0.0
        for a in range(nk):
            ones += bern[members[a], d]
        a1 = ba[d] + ones
        b1 = bb[d] + n - ones
        total += (math.lgamma(a1) + math.lgamma(b1) - math.lgamma(a1 + b1)
                  - math.lgamma(ba[d]) - math.lgamma(bb[d]) + math.lgamma(ba[d] + bb[d]))
    log_2pi = math.log(2.0 * math.pi)
    for d in range(gauss.shape[1]):
        sx = 0.0
        sxx = 0.0
        for a in range(nk):
            x = gauss[members[a], d] - mu0[d]
            sx += x
            sxx += x * x
        s_, s0 = v[d], v0[d]
        quad = sxx / s_ - s0 * sx * sx / (s_ * (s_ + n * s0))
        logdet = (n - 1.0) * math.log(s_) + math.log(s_ + n * s0)
        total -= 0.5 * (n * log_2pi + logdet + quad)
    if lap.shape[1] > 0:
        sd = lpar[0]
        empty = -0.5 * log_2pi - math.log(sd) - 0.5
        for a in range(nk):
            t = members[a]
            acc = 0.0
            sq = 0.0
            for b in range(a):
                e = lap[members[b], t]
                acc += e
                sq += e * e
            if lpar[1] == 1.0:
                if a > 0:
                    avg = acc / a
                    total += -0.5 * log_2pi - math.log(sd) - 0.5 * (avg / sd) ** 2
                else:
                    total += empty
            else:
                total += empty - 0.5 * (sq - a * sd * sd) / (sd * sd)
    return total


@numba.njit(cache=True)
def _place_factor(z, k, q, logq, sumq, pb, exact, succ, times, counts, distinct, pm_a, pm_b):
    # place k's network factor of _itm_log_prior (its departures in time order); succ, times:
    # scratch of length T
    m = 0
    for t in range(z.shape[0] - 1):
        if z[t] == k:
            succ[m] = z[t + 1]
            times[m] = t
            m += 1
    if m == 0:
        return 0.0
    return _factor(succ, times, 0, m, -1, 0, -1, 0, q, logq, sumq, pb, exact, counts, distinct, pm_a, pm_b)


@numba.njit(cache=True)
def _prior_workspace(T, K, L):
    # what _itm_prior_change works in (L: the Poisson-binomial length): scratch (mark, of length
    # K and zero between calls; succ, times, counts, distinct, pm_a, pm_b) and the factor cache
    # (fz, fz_ok: place factors under z; fp, touched: those of the proposal's touched places)
    return (np.zeros(K, np.int64), np.empty(T, np.int64), np.empty(T, np.int64), np.zeros(K),
            np.empty(T + 2, np.int64), np.empty(L), np.empty(L), np.empty(K), np.zeros(K, np.bool_),
            np.empty(K), np.empty(K, np.int64))


@numba.njit(cache=True)
def _prior_change_accept(ws, nt):
    # on accepting the proposal of the last _itm_prior_change (nt: its count), its touched
    # places' factors become those under z
    fz, fp, touched = ws[7], ws[9], ws[10]
    for c in range(nt):
        fz[touched[c]] = fp[touched[c]]


@numba.njit(cache=True)
def _itm_prior_change(z, prop, q, logq, log_start, pb, exact, ws):
    # _itm_log_prior(prop) - _itm_log_prior(z) from the factors of the places whose departures
    # differ (those of the observations that change and of their predecessors); ws: a
    # _prior_workspace. fz[k]: place k's factor under z where fz_ok[k] (filled here where
    # missing); fp: the factors under prop of the places touched[:n], n returned with the
    # change: on accepting prop, _prior_change_accept keeps fz current
    mark, succ, times, counts, distinct, pm_a, pm_b, fz, fz_ok, fp, touched = ws
    T = z.shape[0]
    sumq = q.sum()
    total = log_start[prop[0]] - log_start[z[0]]
    nt = 0
    for t in range(T):
        if prop[t] == z[t]:
            continue
        for c in range(3 if t > 0 else 2):
            lab = z[t] if c == 0 else (prop[t] if c == 1 else z[t - 1])
            if mark[lab] == 0:
                mark[lab] = 1
                fp[lab] = _place_factor(prop, lab, q, logq, sumq, pb, exact, succ, times, counts, distinct, pm_a, pm_b)
                if not fz_ok[lab]:
                    fz[lab] = _place_factor(z, lab, q, logq, sumq, pb, exact, succ, times, counts, distinct, pm_a,
                                            pm_b)
                    fz_ok[lab] = True
                total += (fp[lab] - fz[lab])
                touched[nt] = lab
                nt += 1
    for t in range(T):
        mark[z[t]] = 0
        mark[prop[t]] = 0
    return total, nt


@numba.njit(cache=True)
def _split_merge_conjugate(z, u, moves, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, is_itm, exact, alpha,
                           mode, q, logq, log_start, pb, pairs):
    # split_merge (mode 0: random, 1: sequential, 2: joint allocation) with the compiled sensor
    # form; the same draws
    T = z.shape[0]
    width = 4 + 2 * T
    Db, Dg, Tl = bern.shape[1], gauss.shape[1], lap.shape[1]
    ll = _conjugate_log_likelihood(z, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar)
    lp = _itm_log_prior(z, q, logq, log_start, pb, exact) if is_itm else _crp_log(z, K, alpha)
    current = ll + lp
    accepted = 0
    sizes = np.zeros(K)
    prop = np.empty(T, np.int64)
    others = np.empty(T, np.int64)
    keys = np.empty(T)
    ones = np.zeros((2, Db))
    sums = np.zeros((2, Dg))
    n2 = np.zeros(2)
    lsum = np.zeros((2 if Tl > 0 else 0, Tl))
    lsq = np.zeros((2 if Tl > 0 and lpar[1] == 2.0 else 0, Tl))
    side = np.zeros(T, np.bool_)
    # the proposal's log joint from the change of the places it touches (the likelihood of li
    # and lj or the new place; the network factors of the places whose departures change), each
    # place's network factor and likelihood under z computed when first needed and kept current
    # on acceptance (the same values as recomputing them)
    scratch_t = np.empty(T, np.int64)
    ws = _prior_workspace(T, K, pb.shape[0])
    nt = 0
    lz = np.empty(K)
    lz_ok = np.zeros(K, np.bool_)
    for r in range(moves):
        b = r * width
        i, j = _pick_pair(u[b], u[b + 1], T, pairs)
        li, lj = z[i], z[j]
        sizes[:] = 0.0
        for t in range(T):
            sizes[z[t]] += 1.0
            prop[t] = z[t]
        no = 0
        for t in range(T):
            if t != i and t != j and (z[t] == li or z[t] == lj):
                others[no] = t
                keys[no] = u[b + 4 + t]
                no += 1
        split = li == lj
        new = -1
        log_label = 0.0
        if split:
            sumfree = 0.0
            for k in range(K):
                if sizes[k] == 0.0:
                    if is_itm:
                        sumfree += q[k]
                    elif new < 0:
                        new = k
            if is_itm and sumfree > 0.0:
                target = u[b + 2] * sumfree
                acc = 0.0
                last = -1
                for k in range(K):
                    if sizes[k] == 0.0:
                        last = k
                        acc += q[k]
                        if acc > target:
                            new = k
                            break
                if new < 0:
                    new = last
                log_label = logq[new] - math.log(sumfree)
            if new < 0:
                continue
        elif is_itm:
            sumfree = q[lj]
            for k in range(K):
                if sizes[k] == 0.0:
                    sumfree += q[k]
            log_label = logq[lj] - math.log(sumfree)
        order = np.arange(no)
        if mode > 0:
            order = np.argsort(keys[:no], kind="mergesort")
        log_alloc = 0.0
        if mode == 2:
            # from the merged place: every other member at li, j at the new label
            lnew = new if split else lj
            for t in range(T):
                if t == j:
                    prop[t] = lnew
                elif z[t] == li or z[t] == lj:
                    prop[t] = li
            for pos in range(no):
                k = others[order[pos]]
                prop[k] = li
                a0 = (_conjugate_log_likelihood(prop, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar)
                      + (_itm_log_prior(prop, q, logq, log_start, pb, exact) if is_itm else _crp_log(prop, K, alpha)))
                prop[k] = lnew
                a1 = (_conjugate_log_likelihood(prop, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar)
                      + (_itm_log_prior(prop, q, logq, log_start, pb, exact) if is_itm else _crp_log(prop, K, alpha)))
                top = max(a0, a1)
                lse = top + math.log(math.exp(a0 - top) + math.exp(a1 - top))
                if split:
                    to_j = u[b + 4 + T + pos] < math.exp(a1 - lse)
                else:
                    to_j = z[k] == lj
                log_alloc += (a1 if to_j else a0) - lse
                side[k] = to_j
                prop[k] = lnew if to_j else li
            for t in range(T):
                prop[t] = z[t]
        elif mode == 1:
            ones[:] = 0.0
            sums[:] = 0.0
            n2[:] = 0.0
            lsum[:] = 0.0
            lsq[:] = 0.0
            _conj_move(i, 0, 1.0, ones, sums, n2, lsum, lsq, bern, gauss, lap, lpar)
            _conj_move(j, 1, 1.0, ones, sums, n2, lsum, lsq, bern, gauss, lap, lpar)
            for pos in range(no):
                k = others[order[pos]]
                a0 = _conj_lp(k, 0, ones, sums, n2, lsum, lsq, bern, ba, bb, gauss, mu0, v0, v, lpar)
                a1 = _conj_lp(k, 1, ones, sums, n2, lsum, lsq, bern, ba, bb, gauss, mu0, v0, v, lpar)
                top = max(a0, a1)
                lse = top + math.log(math.exp(a0 - top) + math.exp(a1 - top))
                if split:
                    to_j = u[b + 4 + T + pos] < math.exp(a1 - lse)
                else:
                    to_j = z[k] == lj
                log_alloc += (a1 if to_j else a0) - lse
                side[k] = to_j
                _conj_move(k, 1 if to_j else 0, 1.0, ones, sums, n2, lsum, lsq, bern, gauss, lap, lpar)
        else:
            log_alloc = -no * math.log(2.0)
            for pos in range(no):
                k = others[pos]
                side[k] = u[b + 4 + k] < 0.5 if split else z[k] == lj
        if split:
            prop[j] = new
            for pos in range(no):
                k = others[pos]
                if side[k]:
                    prop[k] = new
            log_q = -log_alloc - log_label
        else:
            for t in range(T):
                if z[t] == lj:
                    prop[t] = li
            log_q = log_alloc + log_label
        l2 = new if split else lj
        for lab in (li, l2):
            if not lz_ok[lab]:
                lz[lab] = _place_log_likelihood(z, lab, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, scratch_t)
                lz_ok[lab] = True
        pl_i = _place_log_likelihood(prop, li, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, scratch_t)
        pl_2 = _place_log_likelihood(prop, l2, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, scratch_t)
        pll = ll + (pl_i + pl_2 - lz[li] - lz[l2])
        if is_itm:
            change, nt = _itm_prior_change(z, prop, q, logq, log_start, pb, exact, ws)
            plp = lp + change
            if plp != plp:  # a factor -inf on both sides: the whole prior
                plp = _itm_log_prior(prop, q, logq, log_start, pb, exact)
        else:
            plp = _crp_log(prop, K, alpha)
        if pll + plp == -np.inf or pll + plp != pll + plp:
            continue
        if math.log(max(u[b + 3], 1e-300)) < pll + plp - current + log_q:
            for t in range(T):
                z[t] = prop[t]
            ll, lp, current = pll, plp, pll + plp
            accepted += 1
            lz[li] = pl_i
            lz[l2] = pl_2
            if is_itm:
                _prior_change_accept(ws, nt)
    return accepted


def _allocate(data: MapData, i: int, j: int, others: np.ndarray, sides: np.ndarray | None,
              u: np.ndarray) -> tuple[np.ndarray, float]:
    """Sequential allocation of ``others`` (in that order) to ``i``'s side (False) or ``j``'s
    (True), each with the probability of its sensor predictive given the members placed so far;
    draws the sides (``sides=None``, member ``r`` by the uniform ``u[r]``) or scores the given
    ones. Returns ``(sides, log probability)``."""
    sensor, d = data.sensor, data.data
    stats = sensor.empty_stats(d, 2)
    sensor.add(stats, d, 0, int(i))
    sensor.add(stats, d, 1, int(j))
    out = np.zeros(len(others), dtype=bool) if sides is None else np.asarray(sides, dtype=bool)
    total = 0.0
    for r, k in enumerate(others):
        lp = sensor.log_predictive(stats, d, int(k))[:2]
        log_p = lp - np.logaddexp(lp[0], lp[1])
        if sides is None:
            out[r] = u[r] < math.exp(log_p[1])
        total += float(log_p[int(out[r])])
        sensor.add(stats, d, int(out[r]), int(k))
    return out, total


def _joint_allocate(data: MapData, z: np.ndarray, i: int, j: int, others: np.ndarray, li: int, lj: int,
                    sides: np.ndarray | None, u: np.ndarray) -> tuple[np.ndarray, float]:
    """``allocation="joint"``: from ``others`` and ``i`` at ``li``, ``j`` at ``lj`` (the rest of
    ``z`` fixed), each member of ``others`` in turn moves to ``lj`` (True) with its conditional
    probability under the joint of :func:`log_joint_parts`; draws the sides (``sides=None``, by
    ``u[r]``) or scores the given ones. Returns ``(sides, log probability)``."""
    w = z.copy()
    w[others], w[i], w[j] = li, li, lj
    out = np.zeros(len(others), dtype=bool) if sides is None else np.asarray(sides, dtype=bool)
    total = 0.0
    for r, k in enumerate(others):
        w[k] = li
        a = sum(log_joint_parts(w, data))
        w[k] = lj
        b = sum(log_joint_parts(w, data))
        lse = np.logaddexp(a, b)
        if sides is None:
            out[r] = u[r] < math.exp(b - lse)
        total += float((b if out[r] else a) - lse)
        w[k] = lj if out[r] else li
    return out, total


def _restricted(data: MapData, z: np.ndarray, i: int, j: int, others: np.ndarray, li: int, lj: int,
                sides: np.ndarray | None, generator: torch.Generator, scans: int = 1) -> tuple[np.ndarray, float]:
    """Jain and Neal's restricted Gibbs split: ``i`` at ``li``, ``j`` at ``lj``, ``others`` at
    random sides, ``scans`` restricted Gibbs scans (each member between ``li`` and ``lj`` by the
    joint of :func:`log_joint_parts`, the rest of ``z`` fixed), then a final scan that draws the
    sides (``sides=None``) or scores the given ones. Returns ``(sides, log probability of the
    final scan)``, sides True at ``lj``."""
    w = z.copy()
    w[i], w[j] = li, lj
    launch = torch.rand(len(others) * (scans + 2), generator=generator, dtype=torch.float64).numpy()
    w[others] = np.where(launch[:len(others)] < 0.5, lj, li)
    out = np.zeros(len(others), dtype=bool)
    total = 0.0
    for scan in range(scans + 1):
        final = scan == scans
        for r, k in enumerate(others):
            w[k] = li
            a = sum(log_joint_parts(w, data))
            w[k] = lj
            b = sum(log_joint_parts(w, data))
            log_pj = b - np.logaddexp(a, b)
            if final and sides is not None:
                to_j = bool(sides[r])
            else:
                to_j = launch[len(others) * (scan + 1) + r] < math.exp(log_pj)
            if final:
                out[r] = to_j
                total += log_pj if to_j else a - np.logaddexp(a, b)
            w[k] = lj if to_j else li
    return out, float(total)


def _place_log_marginal(z: np.ndarray, data: MapData, k: int) -> float:
    members = np.flatnonzero(z == k)
    return float(data.sensor.log_marginal(data.data, members.tolist())) if len(members) else 0.0


def _block_labels(z: np.ndarray, data: MapData, lo: int, hi: int, u_new: float, width: int) -> tuple[np.ndarray, int]:
    """The states of a blocked proposal for ``z[lo:hi]``: the labels in use outside the block and
    one new label (``-1`` when none is free): the ITM's drawn with probability ``q_l`` among
    the free ones, the PTM's the lowest free one. A function of ``z`` outside the block only."""
    rest = np.concatenate([z[:lo], z[hi:]])
    sizes = np.bincount(rest, minlength=width)
    used = np.flatnonzero(sizes)
    free = np.flatnonzero(sizes == 0)
    if len(free) == 0:
        return used, -1
    if isinstance(data.prior, ITMPrior):
        w = np.cumsum(data.q[free])
        new = int(free[min(int(np.searchsorted(w, u_new * w[-1], side="right")), len(free) - 1)])
    else:
        new = int(free[0])
    return used, new


def _block_network(z: np.ndarray, data: MapData, lo: int, hi: int, states: np.ndarray,
                   sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The proposal's network, held fixed for the move: ``log A[i, j] = log((C_ij + pi_j) /
    (C_i. + 1))`` over ``states``, ``C`` the transitions of ``z`` between observations outside
    the block, ``pi`` the prior weight of a place (ITM: ``q_j``; PTM: the CRP's ``n_j`` and
    ``alpha`` for the new place), normalised over the states. Returns ``(log A, log entry,
    log exit)``: the rows into the block (from ``z[lo - 1]``, or ``pi`` at ``lo = 0``) and the
    column out of it (into ``z[hi]``, zeros at ``hi = T``)."""
    T = len(z)
    n = len(states)
    index = np.full(max(int(states.max()), int(z.max())) + 1, -1, dtype=np.int64)
    index[states] = np.arange(n)
    if isinstance(data.prior, ITMPrior):
        pi = data.q[states].copy()
    else:
        pi = sizes[states].astype(np.float64)
        pi[-1] = float(data.prior.alpha)
    pi /= pi.sum()
    counts = np.zeros((n, n))
    t = np.arange(T - 1)
    outside = (t < lo - 1) | (t >= hi)
    np.add.at(counts, (index[z[t[outside]]], index[z[t[outside] + 1]]), 1.0)
    log_a = np.log(counts + pi) - np.log(counts.sum(1, keepdims=True) + 1.0)
    entry = log_a[index[z[lo - 1]]] if lo > 0 else np.log(pi)
    exit_ = log_a[:, index[z[hi]]] if hi < T else np.zeros(n)
    return log_a, entry, exit_


def _ffbs(emission: np.ndarray, log_a: np.ndarray, entry: np.ndarray, exit_: np.ndarray, u: np.ndarray,
          current: np.ndarray | None) -> tuple[np.ndarray, float, float]:
    """Forward filtering, backward sampling of an HMM path over ``emission`` ((B, n) log
    weights): returns the drawn path (state indices), its log proposal probability, and the log
    proposal probability of ``current`` (``-inf`` when ``current`` is None: not a path)."""
    B, n = emission.shape
    alpha = np.empty((B, n))
    alpha[0] = entry + emission[0]
    for r in range(1, B):
        alpha[r] = np.logaddexp.reduce(alpha[r - 1][:, None] + log_a, axis=0) + emission[r]
    path = np.empty(B, dtype=np.int64)
    log_q = 0.0
    log_back = 0.0
    after = exit_
    after_cur = exit_
    for r in range(B - 1, -1, -1):
        w = alpha[r] + after
        lse = np.logaddexp.reduce(w)
        p = np.exp(w - lse)
        cdf = np.cumsum(p)
        j = min(int(np.searchsorted(cdf, u[r] * cdf[-1], side="right")), n - 1)
        path[r] = j
        log_q += w[j] - lse
        after = log_a[:, j]
        if current is not None:
            wc = alpha[r] + after_cur
            log_back += wc[current[r]] - np.logaddexp.reduce(wc)
            after_cur = log_a[:, current[r]]
    return path, log_q, (log_back if current is not None else -math.inf)


def _chain_rule(stats: Any, data: MapData, labels: np.ndarray, lo: int) -> float:
    """``log p(x_lo.. | x outside the block)`` of the block at ``labels``, by the sensor's
    predictive with the block's observations added in time order (``stats`` holds the rest;
    restored on return)."""
    sensor, d = data.sensor, data.data
    total = 0.0
    for r, k in enumerate(labels):
        total += float(sensor.log_predictive(stats, d, lo + r)[k])
        sensor.add(stats, d, int(k), lo + r)
    for r, k in enumerate(labels):
        sensor.remove(stats, d, int(k), lo + r)
    return total


def _network_delta(z: np.ndarray, proposal: np.ndarray, data: MapData) -> float:
    if isinstance(data.prior, ITMPrior):
        exact = data.prior.edge_model == "exact"
        return float(_itm_log_prior(proposal, data.q, data.log_q, data.log_start, data.pb, exact)
                     - _itm_log_prior(z, data.q, data.log_q, data.log_start, data.pb, exact))
    return crp_log_prob(proposal.tolist(), float(data.prior.alpha)) - crp_log_prob(z.tolist(), float(data.prior.alpha))


@numba.njit(cache=True)
def _conj_lp(t, k, ones, sums, n, lsum, lsq, bern, ba, bb, gauss, mu0, v0, v, lpar):
    # log predictive of observation t at place k (the compiled sweep's formulas)
    lp = 0.0
    for d in range(bern.shape[1]):
        p1 = (ba[d] + ones[k, d]) / (ba[d] + bb[d] + n[k])
        lp += math.log(p1) if bern[t, d] > 0.5 else math.log(1.0 - p1)
    for d in range(gauss.shape[1]):
        prec = 1.0 / v0[d] + n[k] / v[d]
        mean = (mu0[d] / v0[d] + sums[k, d] / v[d]) / prec
        var = 1.0 / prec + v[d]
        diff = gauss[t, d] - mean
        lp -= 0.5 * math.log(2.0 * math.pi) + 0.5 * math.log(var) + 0.5 * diff * diff / var
    if lsum.shape[1] > 0:
        lp += _laser_lp(t, k, n, lsum, lsq, lpar)
    return lp


@numba.njit(cache=True)
def _conj_move(t, k, sign, ones, sums, n, lsum, lsq, bern, gauss, lap, lpar):
    _laser_move(t, k, sign, lsum, lsq, lap, lpar)
    for d in range(bern.shape[1]):
        ones[k, d] += sign * bern[t, d]
    for d in range(gauss.shape[1]):
        sums[k, d] += sign * gauss[t, d]
    n[k] += sign


@numba.njit(cache=True)
def _lse(w):
    best = -np.inf
    for j in range(w.shape[0]):
        if w[j] > best:
            best = w[j]
    if best == -np.inf:
        return best
    total = 0.0
    for j in range(w.shape[0]):
        total += math.exp(w[j] - best)
    return best + math.log(total)


@numba.njit(cache=True)
def _blocked_conjugate(z, u, B, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, is_itm, exact, alpha, q, logq, log_start,
                       pb):
    # blocked_sweep with the conjugate sensor's statistics compiled; the same draws
    T = z.shape[0]
    Db, Dg = bern.shape[1], gauss.shape[1]
    ones = np.zeros((K, Db))
    sums = np.zeros((K, Dg))
    n = np.zeros(K)
    Tl = lap.shape[1]
    lsum = np.zeros((K if Tl > 0 else 0, Tl))
    lsq = np.zeros((K if Tl > 0 and lpar[1] == 2.0 else 0, Tl))
    hi_label = 0
    for t in range(T):
        _conj_move(t, z[t], 1.0, ones, sums, n, lsum, lsq, bern, gauss, lap, lpar)
        if z[t] > hi_label:
            hi_label = z[t]
    offset = 1 + min(int(u[0] * B), B - 1)
    nblocks = 1 + (T - 1 - offset) // B + 1
    accepted = 0
    index = np.full(K, -1, np.int64)
    cur = np.empty(B, np.int64)
    prop = np.empty(B, np.int64)
    for b in range(nblocks):
        lo = 0 if b == 0 else offset + (b - 1) * B
        hi = offset if b == 0 else min(T, lo + B)
        L = hi - lo
        base = 1 + b * (B + 2)
        W = K if is_itm else min(K, hi_label + 2)
        for r in range(lo, hi):
            _conj_move(r, z[r], -1.0, ones, sums, n, lsum, lsq, bern, gauss, lap, lpar)
        # states: labels in use outside the run (ascending), then the new one
        ns = 0
        nfree_w = 0.0
        for k in range(W):
            if n[k] > 0.0:
                ns += 1
            else:
                nfree_w += q[k] if is_itm else 0.0
        states = np.empty(ns + 1, np.int64)
        i = 0
        new = -1
        acc = 0.0
        target = u[base] * nfree_w
        for k in range(W):
            if n[k] > 0.0:
                states[i] = k
                i += 1
            elif new < 0:
                if is_itm:
                    acc += q[k]
                    if acc > target:
                        new = k
                else:
                    new = k
        if is_itm and new < 0 and nfree_w > 0.0:  # round-off at the top of the cumulative sum
            for k in range(W - 1, -1, -1):
                if n[k] == 0.0:
                    new = k
                    break
        if new >= 0:
            states[ns] = new
            ns += 1
        for j in range(ns):
            index[states[j]] = j
        # the current path; the PTM renames a single place only inside the run to the new label
        valid = True
        only = -1
        for r in range(L):
            c = z[lo + r]
            cur[r] = c
            if is_itm:
                if n[c] == 0.0 and c != new:
                    valid = False
            elif n[c] == 0.0:
                if only < 0 or only == c:
                    only = c
                else:
                    valid = False
        if not is_itm and only >= 0 and valid:
            if new < 0:
                valid = False
            else:
                for r in range(L):
                    if cur[r] == only:
                        cur[r] = new
        # the network held fixed: transitions outside the run
        pi = np.empty(ns)
        tot = 0.0
        for j in range(ns):
            if is_itm:
                pi[j] = q[states[j]]
            else:
                pi[j] = n[states[j]] if states[j] != new else alpha
            tot += pi[j]
        for j in range(ns):
            pi[j] /= tot
        C = np.zeros((ns, ns))
        for t in range(T - 1):
            if t < lo - 1 or t >= hi:
                C[index[z[t]], index[z[t + 1]]] += 1.0
        log_a = np.empty((ns, ns))
        for a in range(ns):
            rs = 0.0
            for c in range(ns):
                rs += C[a, c]
            for c in range(ns):
                log_a[a, c] = math.log(C[a, c] + pi[c]) - math.log(rs + 1.0)
        alpha_f = np.empty((L, ns))
        for j in range(ns):
            e = _conj_lp(lo, states[j], ones, sums, n, lsum, lsq, bern, ba, bb, gauss, mu0, v0, v, lpar)
            alpha_f[0, j] = (log_a[index[z[lo - 1]], j] if lo > 0 else math.log(pi[j])) + e
        w = np.empty(ns)
        for r in range(1, L):
            for j in range(ns):
                for a in range(ns):
                    w[a] = alpha_f[r - 1, a] + log_a[a, j]
                alpha_f[r, j] = _lse(w) + _conj_lp(lo + r, states[j], ones, sums, n, lsum, lsq, bern, ba, bb, gauss, mu0, v0, v, lpar)
        log_q = 0.0
        log_back = 0.0
        nxt = -1
        nxt_cur = -1
        for r in range(L - 1, -1, -1):
            for j in range(ns):
                if nxt >= 0:
                    w[j] = alpha_f[r, j] + log_a[j, nxt]
                else:
                    w[j] = alpha_f[r, j] + (log_a[j, index[z[hi]]] if hi < T else 0.0)
            lse = _lse(w)
            total = 0.0
            for j in range(ns):
                total += math.exp(w[j] - lse)
            target = u[base + 1 + r] * total
            acc = 0.0
            pick = ns - 1
            for j in range(ns):
                acc += math.exp(w[j] - lse)
                if acc > target:
                    pick = j
                    break
            prop[r] = states[pick]
            log_q += w[pick] - lse
            nxt = pick
            if valid:
                for j in range(ns):
                    if nxt_cur >= 0:
                        w[j] = alpha_f[r, j] + log_a[j, nxt_cur]
                    else:
                        w[j] = alpha_f[r, j] + (log_a[j, index[z[hi]]] if hi < T else 0.0)
                ci = index[cur[r]]
                log_back += w[ci] - _lse(w)
                nxt_cur = ci
        same = True
        for r in range(L):
            if prop[r] != cur[r]:
                same = False
        if valid and not same:
            # the joint's ratio: the sensor by the predictive's chain rule, then the network
            sens = 0.0
            for sign in (1.0, -1.0):
                path = prop if sign > 0 else cur
                for r in range(L):
                    sens += sign * _conj_lp(lo + r, path[r], ones, sums, n, lsum, lsq, bern, ba, bb, gauss, mu0, v0, v, lpar)
                    _conj_move(lo + r, path[r], 1.0, ones, sums, n, lsum, lsq, bern, gauss, lap, lpar)
                for r in range(L):
                    _conj_move(lo + r, path[r], -1.0, ones, sums, n, lsum, lsq, bern, gauss, lap, lpar)
            z_cur = z.copy()
            z_new = z.copy()
            for r in range(L):
                z_cur[lo + r] = cur[r]
                z_new[lo + r] = prop[r]
            if is_itm:
                net = (_itm_log_prior(z_new, q, logq, log_start, pb, exact)
                       - _itm_log_prior(z_cur, q, logq, log_start, pb, exact))
            else:
                net = _crp_sizes(z_new, n, lo, hi, alpha) - _crp_sizes(z_cur, n, lo, hi, alpha)
            log_r = sens + net + log_back - log_q
            if math.log(max(u[base + B + 1], 1e-300)) < log_r:
                for r in range(L):
                    z[lo + r] = prop[r]
                accepted += 1
            else:
                for r in range(L):
                    z[lo + r] = cur[r]
        for j in range(ns):
            index[states[j]] = -1
        for r in range(lo, hi):
            _conj_move(r, z[r], 1.0, ones, sums, n, lsum, lsq, bern, gauss, lap, lpar)
            if z[r] > hi_label:
                hi_label = z[r]
    return accepted


@numba.njit(cache=True)
def _crp_sizes(z, n_rest, lo, hi, alpha):
    # the CRP's log partition probability up to a constant: sum over places of log alpha +
    # lgamma(size), sizes from the rest's counts plus the run z[lo:hi]
    extra = np.zeros(n_rest.shape[0])
    for r in range(lo, hi):
        extra[z[r]] += 1.0
    total = 0.0
    for k in range(n_rest.shape[0]):
        s = n_rest[k] + extra[k]
        if s > 0.0:
            total += math.log(alpha) + math.lgamma(s)
    return total


def blocked_sweep(z: np.ndarray, data: MapData, generator: torch.Generator, length: int = 8,
                  compiled: bool = True) -> int:
    """One blocked sweep: the observations cut into runs of ``length`` (at a random offset), each
    run's places resampled jointly by a Metropolis-Hastings move, in place on ``z``; returns the
    number of runs whose proposal was accepted.

    The proposal for a run ``z[lo:hi]`` is an HMM path drawn by forward filtering, backward
    sampling over the places in use outside the run plus one new place
    (:func:`_block_labels`), with the network held fixed (:func:`_block_network`: transition
    counts outside the run) and the sensor's predictive given the observations outside the run
    as emissions. It depends on ``z`` outside the run only, so it is an independence proposal
    for ``p(z_run | z_rest, x)`` and the move accepts with ``p(z') q(z) / (p(z) q(z'))``, where
    ``p`` is the joint of :func:`log_joint_parts` (its sensor part by the predictive's chain
    rule over the run, the part the single-site sweep also uses) and ``q`` the FFBS path
    probability. A run whose current places are not among the proposal's states (a place only
    inside the run with a label other than the new one) has ``q(z) = 0``: the move rejects.
    The PTM's state is a partition, so there a place only inside the run is renamed to the new
    label first. The new label and the cut are drawn independently of the run, so each move is
    exact for the joint (a mixture of kernels each leaving it invariant). With a sensor that has a
    :meth:`conjugate_form` the sweep is compiled (``compiled=False``: the generic path through
    the sensor object; both draw the same samples)."""
    T, K = data.num_observations, data.capacity
    if T < 2:
        return 0
    B = max(1, min(int(length), T - 1))
    is_itm = isinstance(data.prior, ITMPrior)
    sensor, d = data.sensor, data.data
    blocks = T // B + 2
    u = torch.rand(1 + blocks * (B + 2), generator=generator, dtype=torch.float64).numpy()
    if compiled and data.conjugate is not None:
        exact = is_itm and data.prior.edge_model == "exact"
        alpha = 0.0 if is_itm else float(data.prior.alpha)
        return int(_blocked_conjugate(z, u, B, K, *data.conjugate, is_itm, exact, alpha, data.q, data.log_q,
                                      data.log_start, data.pb))
    offset = 1 + min(int(u[0] * B), B - 1)
    cuts = [0] + list(range(offset, T, B)) + [T]
    width = K if is_itm else min(K, int(z.max()) + 2)

    def fresh(width_):
        st = sensor.empty_stats(d, width_)
        for s_ in range(T):
            sensor.add(st, d, int(z[s_]), s_)
        return st

    stats = fresh(width)
    accepted = 0
    for b, (lo, hi) in enumerate(zip(cuts[:-1], cuts[1:])):
        ub = u[1 + b * (B + 2): 1 + (b + 1) * (B + 2)]
        if not is_itm and (np.bincount(np.concatenate([z[:lo], z[hi:]]), minlength=width) > 0).all():
            width = min(K, 2 * width)  # every working label is taken outside the run: grow
            stats = fresh(width)
        for r in range(lo, hi):
            sensor.remove(stats, d, int(z[r]), r)
        states, new = _block_labels(z, data, lo, hi, ub[0], width)
        current = z[lo:hi].copy()
        if new >= 0:
            outside = ~np.isin(current, states)  # places only inside the run
            if not is_itm and len(np.unique(current[outside])) == 1:
                current[outside] = new  # the PTM: the same partition, the new place's name
            states = np.append(states, new)
        index = np.full(max(width, int(current.max()) + 1), -1, dtype=np.int64)
        index[states] = np.arange(len(states))
        cur_idx = index[current]
        sizes = np.bincount(np.concatenate([z[:lo], z[hi:]]), minlength=width)
        log_a, entry, exit_ = _block_network(z, data, lo, hi, states, sizes)
        emission = np.stack([sensor.log_predictive(stats, d, t)[states] for t in range(lo, hi)])
        path, log_q, log_back = _ffbs(emission, log_a, entry, exit_, ub[1:hi - lo + 1],
                                      cur_idx if (cur_idx >= 0).all() else None)
        proposal_labels = states[path]
        if log_back > -math.inf and not np.array_equal(proposal_labels, current):
            z_cur = z.copy()
            z_cur[lo:hi] = current
            z_new = z.copy()
            z_new[lo:hi] = proposal_labels
            log_r = (_chain_rule(stats, data, proposal_labels, lo) - _chain_rule(stats, data, current, lo)
                     + _network_delta(z_cur, z_new, data) + log_back - log_q)
            if math.log(max(ub[B + 1], 1e-300)) < log_r:
                z[lo:hi] = proposal_labels
                accepted += 1
            else:
                z[lo:hi] = current
        for r in range(lo, hi):
            sensor.add(stats, d, int(z[r]), r)
    return accepted


def step(state: MapState, data: MapData, generator: torch.Generator, compiled: bool = True,
         split_merge_moves: int = 0, gibbs: bool = True, blocked_sweeps: int = 0, block_length: int = 8,
         allocation: str = "random", thesis_update: str = "gibbs") -> MapState:
    """One Gibbs sweep over the observations in order ``0..T-1`` (for the ITM followed by label
    swaps, :func:`_label_swaps`), then ``blocked_sweeps`` sweeps of :func:`blocked_sweep` (runs
    of ``block_length`` observations), then ``split_merge_moves`` moves of :func:`split_merge`
    (its ``allocation``); a
    pure function of its inputs (randomness only from the generator). With a sensor that has a
    :meth:`conjugate_form` the whole sweep is compiled (``compiled=False`` forces the generic
    path through the sensor object's methods; both draw the same samples). ``gibbs=False``
    skips the sweep (the other moves alone, for tests).

    ``thesis_update="metropolis"`` (the ITM with ``edge_model="thesis"`` only; ignored
    otherwise): each ``z_t`` is proposed from its conditional under the exact network model
    (with the same sensor predictive; O(capacity) per observation from the incremental state)
    and accepted with the urn's ratio ``p_urn(k) q(c) / (p_urn(c) q(k))``, which needs the
    factors of the three places involved only (O(their departures)); the default ``"gibbs"``
    draws from the urn's conditional itself (O(T) per observation)."""
    if thesis_update not in ("gibbs", "metropolis"):
        raise ValueError(f"step: thesis_update must be 'gibbs' or 'metropolis', got {thesis_update!r}")
    if not gibbs or split_merge_moves or blocked_sweeps:
        new = step(state, data, generator, compiled, thesis_update=thesis_update) if gibbs else state
        z = new.assignment.cpu().numpy().astype(np.int64).copy()
        for _ in range(int(blocked_sweeps)):
            blocked_sweep(z, data, generator, block_length, compiled)
        split_merge(z, data, generator, split_merge_moves, allocation, compiled)
        if not isinstance(data.prior, ITMPrior):
            z = _first_appearance(z)
        return _state(z, data, state.sweeps + 1)
    sensor, d = data.sensor, data.data
    T, K = data.num_observations, data.capacity
    z = state.assignment.cpu().numpy().astype(np.int64).copy()
    if z.shape != (T,):
        raise ValueError(f"step: state.assignment has shape {tuple(z.shape)}, expected ({T},)")
    is_itm = isinstance(data.prior, ITMPrior)
    urn_mh = is_itm and thesis_update == "metropolis" and data.prior.edge_model == "thesis"
    if compiled and data.conjugate is not None:
        u = torch.rand(T, generator=generator, dtype=torch.float64).numpy()
        u_mh = torch.rand(T if urn_mh else 0, generator=generator, dtype=torch.float64).numpy()
        exact = is_itm and data.prior.edge_model == "exact"
        alpha = 0.0 if is_itm else float(data.prior.alpha)
        incremental = is_itm and (exact or urn_mh)
        _sweep_conjugate(z, u, K, *data.conjugate, is_itm, exact, alpha, data.q, data.log_q, data.log_start, data.pb,
                         urn_mh, u_mh, _net_work(K if incremental else 0, data.pb.shape[0] if incremental else 0,
                                                 T if incremental else 0))
        if is_itm:
            _label_swaps(z, data, generator)
        else:
            z = _first_appearance(z)
        return _state(z, data, state.sweeps + 1)
    # PTM: the sensor's statistics cover the labels up to the highest in use plus one (a new
    # place takes the lowest free label), doubled when a sweep needs more, so that a sweep costs
    # O(T x places), not O(T x capacity) with capacity T
    Kw = K if is_itm else min(K, int(z.max()) + 2)

    def fresh_stats(width):
        st = sensor.empty_stats(d, width)
        for s_ in range(T):
            if z[s_] >= 0:
                sensor.add(st, d, int(z[s_]), s_)
        return st

    stats = fresh_stats(Kw)
    u = torch.rand(T, generator=generator, dtype=torch.float64).numpy()
    u_mh = torch.rand(T if urn_mh else 0, generator=generator, dtype=torch.float64).numpy()
    exact = is_itm and data.prior.edge_model == "exact"
    out = np.empty(Kw)
    log_alpha = math.log(data.prior.alpha) if not is_itm else 0.0
    sizes = np.bincount(z, minlength=Kw).astype(np.float64) if not is_itm else None
    if urn_mh:
        head, nxt, prv = _urn_lists(z, K)
        sumq, ucounts, udistinct = float(data.q.sum()), np.zeros(K), np.empty(T + 2, np.int64)
    if exact or urn_mh:
        # the exact network's incremental state, as in the compiled sweep: O(capacity) per
        # observation instead of rebuilding every place's departures (O(T))
        L = data.pb.shape[0]
        cache, work = _net_work(K, L, T)
        net = (np.zeros((K, K), np.int64), np.zeros(K, np.int64), np.zeros(K, np.int64), np.zeros(K),
               cache, np.zeros(K, np.bool_))
        scratch, moments = np.empty(L), np.empty(L)
        for s_ in range(T - 1):
            _net_change(z[s_], z[s_ + 1], 1, *net[:4], net[5], data.log_q)
    for t in range(T):
        old = int(z[t])
        sensor.remove(stats, d, old, t)
        if exact or urn_mh:
            if t > 0:
                _net_change(z[t - 1], old, -1, *net[:4], net[5], data.log_q)
            if t < T - 1:
                _net_change(old, z[t + 1], -1, *net[:4], net[5], data.log_q)
        if urn_mh and t < T - 1:
            _urn_unlink(old, t, head, nxt, prv)
        z[t] = -1
        if exact or urn_mh:
            _net_conditional_exact(z, t, *net, data.q, data.log_q, data.log_start, data.pb, out, scratch, moments,
                                   work)
        elif is_itm:
            _itm_conditional(z, t, data.q, data.log_q, data.log_start, data.pb, exact, out)
        else:
            sizes[old] -= 1.0
            free = np.flatnonzero(sizes == 0.0)
            if len(free) == 0:  # every working label in use (then Kw < K, as K >= T)
                grown = min(K, 2 * Kw)
                sizes = np.concatenate([sizes, np.zeros(grown - Kw)])
                free = np.array([Kw])
                Kw = grown
                stats, out = fresh_stats(Kw), np.empty(Kw)
            with np.errstate(divide="ignore"):
                np.log(sizes, out=out)
            out[free[0]] = log_alpha
        logw = out + sensor.log_predictive(stats, d, t)
        w = np.exp(logw - logw.max())
        cdf = np.cumsum(w)
        k = int(np.searchsorted(cdf, u[t] * cdf[-1], side="right"))
        k = min(k, Kw - 1)
        if urn_mh and k != old:  # the exact network's conditional proposed k: the urn's ratio accepts
            log_r = _urn_delta(z, t, k, old, head, nxt, data.q, sumq, data.log_start, ucounts, udistinct) - (out[k] - out[old])
            if not math.log(max(u_mh[t], 1e-300)) < log_r:
                k = old
        if urn_mh and t < T - 1:
            _urn_insert(k, t, head, nxt, prv)
        z[t] = k
        sensor.add(stats, d, k, t)
        if exact or urn_mh:
            if t > 0:
                _net_change(z[t - 1], k, 1, *net[:4], net[5], data.log_q)
            if t < T - 1:
                _net_change(k, z[t + 1], 1, *net[:4], net[5], data.log_q)
        if not is_itm:
            sizes[k] += 1.0
    if is_itm:
        _label_swaps(z, data, generator)
    else:
        z = _first_appearance(z)
    return _state(z, data, state.sweeps + 1)


def grown_data(assignment: np.ndarray, data: MapData) -> MapData:
    """The ITM's capacity grown for ``assignment`` (a (T,) int array of labels): ``data`` itself
    when its capacity already exceeds the highest label in use by the margin
    ``default_capacity(g)`` (54 labels for ``g = 0.5``) or reaches ``T``, otherwise ``data`` with
    the capacity ``min(T, max(2 K, highest + 1 + margin))`` (at least ``highest + 1``).

    Every label past the capacity is then unused and has weight ``g^j`` below 1e-16 of that of a
    free label in range (the label above the highest in use is free), so at the start of a sweep
    a conditional of the truncated joint equals that of the joint truncated at ``T`` labels to
    double precision (within a sweep the margin shrinks by as far as a new place's label jumps
    past the highest, each label further having probability ``g`` times less): the
    chain targets the model truncated at ``T`` (the most places ``T`` observations can use; for
    ``T`` up to the margin the capacity is ``T`` from the start, as before) while a sweep costs
    O(T x (highest label + margin)), not O(T^2). The PTM (capacity ``T``) is returned as is."""
    if not isinstance(data.prior, ITMPrior):
        return data
    T, K = data.num_observations, data.capacity
    top = int(np.max(assignment)) + 1
    margin = default_capacity(data.prior.g)
    if top <= K and (K >= T or K >= top + margin):
        return data
    new = max(top, min(T, max(2 * K, top + margin)))
    grown = make_data(data.sensor, data.data, replace(data.prior, capacity=int(new)), prepared=True)
    return replace(grown, pairs=data.pairs)


def _first_appearance(z: np.ndarray) -> np.ndarray:
    """PTM labels renumbered in order of first appearance (the CRP joint is a function of the
    partition, so this changes nothing the sampler targets; it keeps the labels in use at
    ``0..places-1``, which bounds the next sweep's work by the number of places)."""
    _, first, inverse = np.unique(z, return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    return rank[inverse].astype(np.int64)


# ----------------------------------------------------------------------------------------------
# many sweeps in one compiled call (run_mcmc's path for compiled sensor forms): the same draws
# as step, without the per-sweep Python, Pyro and tensor overhead


@numba.njit(cache=True)
def _label_swaps_compiled(z, u, K, q, logq, log_start, pb, exact):
    # _label_swaps with its uniforms given (3 per place in use, counted before the first swap)
    T = z.shape[0]
    counts = np.zeros(K, np.int64)
    used = np.empty(K, np.int64)
    prop = np.empty(T, np.int64)
    ws = _prior_workspace(T, K, pb.shape[0])
    for t in range(T):
        counts[z[t]] += 1
    occupied = 0
    for k in range(K):
        if counts[k] > 0:
            occupied += 1
    for r in range(occupied):
        counts[:] = 0
        for t in range(T):
            counts[z[t]] += 1
        nu = 0
        for k in range(K):
            if counts[k] > 0:
                used[nu] = k
                nu += 1
        i = used[min(int(u[3 * r] * nu), nu - 1)]
        j = min(int(u[3 * r + 1] * (K - 1)), K - 2)
        if j >= i:
            j += 1
        for t in range(T):
            prop[t] = j if z[t] == i else (i if z[t] == j else z[t])
        # the change of the factors of the places whose departures differ (i, j, their predecessors)
        change, nt = _itm_prior_change(z, prop, q, logq, log_start, pb, exact, ws)
        if change != change:  # -inf on both sides
            change = _itm_log_prior(prop, q, logq, log_start, pb, exact) - _itm_log_prior(z, q, logq, log_start, pb, exact)
        if math.log(max(u[3 * r + 2], 1e-300)) < change:
            for t in range(T):
                z[t] = prop[t]
            _prior_change_accept(ws, nt)
    return occupied


@numba.njit(cache=True)
def _first_appearance_compiled(z, K):
    rank = np.full(K, -1, np.int64)
    nxt = 0
    for t in range(z.shape[0]):
        if rank[z[t]] < 0:
            rank[z[t]] = nxt
            nxt += 1
        z[t] = rank[z[t]]


@numba.njit(cache=True)
def _crp_log_prob(z, K, alpha):
    # crp_log_prob of labels in first-appearance order (0..B-1), summed in the same order
    n = np.zeros(K)
    B = 0
    for t in range(z.shape[0]):
        n[z[t]] += 1.0
        if z[t] + 1 > B:
            B = z[t] + 1
    s = 0.0
    for b in range(B):
        s += math.lgamma(n[b])
    return B * math.log(alpha) + s + math.lgamma(alpha) - math.lgamma(alpha + z.shape[0])


@numba.njit(cache=True)
def _run_conjugate(z, u, sweeps, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, is_itm, exact, alpha, q, logq,
                   log_start, pb, urn_mh, moves, mode, pairs, margin, zs, lls, ljs, places):
    # up to `sweeps` steps (the sweep, the ITM's label swaps or the PTM's renumbering, `moves`
    # split-merge moves of allocation `mode`) on z in place, reading the uniforms of u in step's
    # order; records each sweep's assignment, log likelihood, log joint and places. Stops early
    # after a sweep whose labels need a larger capacity (grown_data; margin < 0: never). Returns
    # (sweeps done, uniforms used).
    T = z.shape[0]
    urn = urn_mh and is_itm and not exact
    width = 4 + 2 * T
    o = 0
    done = 0
    incremental = is_itm and (exact or urn)
    net_work = _net_work(K if incremental else 0, pb.shape[0] if incremental else 0, T if incremental else 0)
    for s in range(sweeps):
        _sweep_conjugate(z, u[o:o + T], K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar, is_itm, exact, alpha, q, logq,
                         log_start, pb, urn, u[o + T:o + 2 * T] if urn else u[o:o], net_work)
        o += 2 * T if urn else T
        if is_itm:
            if K >= 2:
                counts = np.zeros(K, np.int64)
                occ = 0
                for t in range(T):
                    if counts[z[t]] == 0:
                        occ += 1
                    counts[z[t]] += 1
                _label_swaps_compiled(z, u[o:o + 3 * occ], K, q, logq, log_start, pb, exact)
                o += 3 * occ
        else:
            _first_appearance_compiled(z, K)
        if moves > 0 and T >= 2:
            _split_merge_conjugate(z, u[o:o + width * moves], moves, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar,
                                   is_itm, exact, alpha, mode, q, logq, log_start, pb, pairs)
            o += width * moves
            if not is_itm:
                _first_appearance_compiled(z, K)
        ll = _conjugate_log_likelihood(z, K, bern, ba, bb, gauss, mu0, v0, v, lap, lpar)
        lp = _itm_log_prior(z, q, logq, log_start, pb, exact) if is_itm else _crp_log_prob(z, K, alpha)
        top = 0
        seen = np.zeros(K, np.bool_)
        npl = 0
        for t in range(T):
            zs[s, t] = z[t]
            if z[t] + 1 > top:
                top = z[t] + 1
            if not seen[z[t]]:
                seen[z[t]] = True
                npl += 1
        lls[s] = ll
        ljs[s] = ll + lp
        places[s] = npl
        done += 1
        if margin >= 0 and not (top <= K and (K >= T or K >= top + margin)):
            break
    return done, o


# ----------------------------------------------------------------------------------------------
# the Pyro MCMC kernel around the pure step

from pyro.infer.mcmc.mcmc_kernel import MCMCKernel  # noqa: E402


class MapGibbsKernel(MCMCKernel):
    """A collapsed Gibbs sweep as a :class:`pyro.infer.mcmc.mcmc_kernel.MCMCKernel`: ``sample``
    delegates to :func:`step`. Sites: ``assignment`` ((T,) place labels, stored as float64
    because ``MCMC.diagnostics`` needs floating samples; :func:`run_mcmc` returns them as long),
    ``log_likelihood`` and ``num_places`` (scalars, so that ``MCMC.diagnostics()`` reports their
    effective sample size). The traces are also kept in :attr:`history` (with ``log_joint``).

    Parameters
    ----------
    data : :class:`MapData` (from :func:`make_data`)
    seed : seed of the kernel's own ``torch.Generator`` (or pass ``generator``)
    init : initial assignment, see :func:`initial_state`
    split_merge : split-merge moves (:func:`split_merge`) after every sweep (default 0)
    blocked : blocked sweeps (:func:`blocked_sweep`) after every sweep (default 0)
    block_length : observations per run of a blocked sweep (default 8)
    allocation : the split-merge moves' allocation, one of :data:`ALLOCATIONS` (:func:`split_merge`)
    grow : ITM only: let the capacity grow with the labels in use (:func:`grown_data`); ``data``
        is then replaced as the chain needs more labels (default False: the capacity is fixed)
    compiled : use the compiled moves where the sensor has a compiled form (default True;
        False: the generic path through the sensor object, the same draws)
    thesis_update : ``"gibbs"`` or ``"metropolis"``, how the sweep updates ``z_t`` under the
        thesis' urn network (:func:`step`; other models ignore it)
    gibbs : run the single-site sweep (default True; False: only the blocked sweeps and
        split-merge moves, which then need ``blocked >= 1`` to reach every assignment)
    pair_temperature : the split-merge moves draw half their pairs by similarity
        (:func:`pair_weights` at this temperature; default None: all pairs uniform)
    """

    def __init__(self, data: MapData, seed: int = 0, generator: torch.Generator | None = None, init: str = "random",
                 split_merge: int = 0, blocked: int = 0, block_length: int = 8, grow: bool = False,
                 allocation: str = "random", compiled: bool = True, thesis_update: str = "gibbs",
                 gibbs: bool = True, pair_temperature: float | None = None):
        if not isinstance(data, MapData):
            raise TypeError(f"{type(self).__name__}: data must be a MapData (see make_data), got {type(data).__name__}")
        if pair_temperature is not None and int(split_merge) > 0:
            data = replace(data, pairs=pair_weights(data, float(pair_temperature)))
        self.pair_temperature = pair_temperature
        self.data = data
        self.generator = generator if generator is not None else torch.Generator().manual_seed(int(seed))
        self.init = init
        self.split_merge = int(split_merge)
        self.blocked = int(blocked)
        self.block_length = int(block_length)
        self.grow = bool(grow) and isinstance(data.prior, ITMPrior)
        if allocation not in ALLOCATIONS:
            raise ValueError(f"{type(self).__name__}: allocation must be one of {ALLOCATIONS}, got {allocation!r}")
        self.allocation = allocation
        self.compiled = bool(compiled)
        if thesis_update not in ("gibbs", "metropolis"):
            raise ValueError(f"{type(self).__name__}: thesis_update must be 'gibbs' or 'metropolis', got {thesis_update!r}")
        self.thesis_update = thesis_update
        self.gibbs = bool(gibbs)
        if not self.gibbs and self.blocked < 1:
            raise ValueError(f"{type(self).__name__}: gibbs=False needs blocked >= 1 (the blocked sweep moves single "
                             f"observations; split-merge moves alone do not reach every assignment)")
        if self.split_merge < 0 or self.blocked < 0 or self.block_length < 1:
            raise ValueError(f"{type(self).__name__}: split_merge and blocked must be non-negative and block_length "
                             f"positive, got {split_merge}, {blocked}, {block_length}")
        self.transforms = {}
        self.model = None
        self.state: MapState | None = None
        self.history: dict[str, list] = {"log_likelihood": [], "log_joint": [], "num_places": []}
        self._warmup = 0
        self._given: torch.Tensor | None = None

    def setup(self, warmup_steps: int, *args: Any, **kwargs: Any) -> None:
        self._warmup = int(warmup_steps)
        self.history = {"log_likelihood": [], "log_joint": [], "num_places": []}
        if self._given is not None:
            z = self._given.cpu().numpy().astype(np.int64)
            if self.grow:
                self.data = grown_data(z, self.data)
            self.state = _state(z, self.data, 0)
        else:
            if self.grow and self.init == "all":
                self.data = grown_data(np.arange(self.data.num_observations), self.data)
            self.state = initial_state(self.data, self.generator, self.init)

    def _params(self):
        return {"assignment": self.state.assignment.to(torch.float64),
                "log_likelihood": torch.tensor(self.state.log_likelihood, dtype=torch.float64),
                "num_places": torch.tensor(float(self.state.active.sum()), dtype=torch.float64)}

    @property
    def initial_params(self) -> dict[str, torch.Tensor]:
        if self.state is None:
            self.setup(0)
        return self._params()

    @initial_params.setter
    def initial_params(self, params):
        z = torch.as_tensor(params["assignment"]).long()
        top = self.data.num_observations if self.grow else self.data.capacity
        if z.shape != (self.data.num_observations,) or int(z.min()) < 0 or int(z.max()) >= top:
            raise ValueError(f"initial assignment must be {self.data.num_observations} labels in 0..{top - 1}")
        self._given = z

    def sample(self, params: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        given = params["assignment"].long()
        if self.grow:
            self.data = grown_data(given.cpu().numpy().astype(np.int64), self.data)
        if self.state is None or not torch.equal(given, self.state.assignment) or \
                self.state.active.shape[0] != self.data.capacity:
            self.state = _state(given.cpu().numpy().astype(np.int64), self.data, self.state.sweeps if self.state else 0)
        self.state = step(self.state, self.data, self.generator, self.compiled, split_merge_moves=self.split_merge,
                          blocked_sweeps=self.blocked, block_length=self.block_length, allocation=self.allocation,
                          thesis_update=self.thesis_update, gibbs=self.gibbs)
        if self.grow:
            z = self.state.assignment.numpy()
            data = grown_data(z, self.data)
            if data is not self.data:
                self.data = data
                self.state = _state(z.astype(np.int64), data, self.state.sweeps)
        if self.state.sweeps > self._warmup:
            self.history["log_likelihood"].append(self.state.log_likelihood)
            self.history["log_joint"].append(self.state.log_joint)
            self.history["num_places"].append(int(self.state.active.sum()))
        return self._params()

    def logging(self) -> dict[str, float] | None:
        if self.state is None:
            return None
        return {"places": int(self.state.active.sum()), "loglik": round(self.state.log_likelihood, 2)}

    def diagnostics(self) -> dict[str, int]:
        return {"sweeps": self.state.sweeps if self.state else 0}


BATCH_SWEEPS = 256
"""Sweeps per compiled call of :func:`run_mcmc`'s batched path (:func:`advance`)."""


def batched(kernel: MapGibbsKernel) -> bool:
    """Whether :func:`run_mcmc` runs ``kernel`` many sweeps per compiled call (:func:`advance`):
    a compiled sensor form (:func:`_conjugate`) with ``compiled=True``, the single-site sweep
    on, no blocked sweeps, split-merge moves (if any) with random, sequential or joint
    allocation, and the kernel's own ``setup`` and ``sample``. Otherwise it runs one
    :func:`step` per ``pyro.infer.MCMC`` sample."""
    return (kernel.compiled and kernel.data.conjugate is not None and kernel.gibbs and kernel.blocked == 0
            and (kernel.split_merge == 0 or kernel.allocation != "restricted")
            and type(kernel).sample is MapGibbsKernel.sample and type(kernel).setup is MapGibbsKernel.setup)


_DRAW = 1 << 16
"""The fewest uniforms :class:`_Uniforms` draws at once."""


class _Uniforms:
    """The kernel generator's uniforms for :func:`advance`, read ahead in large draws: the
    values a chunk of sweeps did not use stay for the next chunk, and :meth:`settle` leaves the
    generator where :func:`step`'s own draws (one ``torch.rand`` per move, the same stream)
    would have left it, by redrawing the used part of the last draw not used up."""

    def __init__(self, generator: torch.Generator):
        self.g = generator
        self.buf = np.empty(0)
        self.draws: list[list] = []  # [state before, length, used] of draws not used up, in order

    def take(self, need: int) -> np.ndarray:
        if len(self.buf) < need:
            n = max(need - len(self.buf), _DRAW)
            self.draws.append([self.g.get_state(), n, 0])
            self.buf = np.concatenate([self.buf, torch.rand(n, generator=self.g, dtype=torch.float64).numpy()])
        return self.buf

    def used(self, n: int) -> None:
        self.buf = self.buf[n:]
        while n > 0:
            d = self.draws[0]
            k = min(n, d[1] - d[2])
            d[2] += k
            n -= k
            if d[2] == d[1]:
                self.draws.pop(0)

    def settle(self) -> None:
        if self.draws:
            state, _, used = self.draws[0]
            self.g.set_state(state)
            if used:
                torch.rand(used, generator=self.g, dtype=torch.float64)
        self.buf, self.draws = np.empty(0), []


def advance(kernel: MapGibbsKernel, sweeps: int, progress: Any = None) -> torch.Tensor:
    """Run ``sweeps`` more sweeps of a :func:`batched` ``kernel`` from ``kernel.state`` (after
    ``kernel.setup``), :data:`BATCH_SWEEPS` per call of the compiled :func:`_run_conjugate`:
    the same draws, traces (``kernel.history``, from sweep ``kernel._warmup + 1`` on), final
    state, data (capacity growth, :func:`grown_data`) and generator state as ``sweeps`` calls of
    ``kernel.sample``. Returns the recorded sweeps' assignments ``(n, T)`` (long; the sweeps
    past the warmup). ``progress``: a tqdm bar to update, or None."""
    if not batched(kernel):
        raise ValueError(f"advance: the kernel does not run batched (see batched()): {type(kernel).__name__}")
    if kernel.state is None:
        kernel.setup(0)
    T = kernel.data.num_observations
    z = kernel.state.assignment.cpu().numpy().astype(np.int64).copy()
    if z.shape != (T,):
        raise ValueError(f"advance: kernel.state.assignment has shape {tuple(z.shape)}, expected ({T},)")
    warmup = kernel._warmup
    done = kernel.state.sweeps
    total = done + int(sweeps)
    base = max(done, warmup)  # the first recorded sweep is base + 1
    out = np.empty((max(0, total - base), T), np.int64)
    stream = _Uniforms(kernel.generator)
    ptm_prior: dict[bytes, float] = {}
    while done < total:
        if kernel.grow:
            kernel.data = grown_data(z, kernel.data)
        d = kernel.data
        K = d.capacity
        is_itm = isinstance(d.prior, ITMPrior)
        exact = is_itm and d.prior.edge_model == "exact"
        urn = is_itm and kernel.thesis_update == "metropolis" and d.prior.edge_model == "thesis"
        moves = kernel.split_merge if T >= 2 else 0
        # the most uniforms a sweep can use: the sweep, 3 per place in use for the label swaps, the moves
        per = T * (2 if urn else 1) + (3 * min(K, T) if is_itm and K >= 2 else 0) + moves * (4 + 2 * T)
        n = min(BATCH_SWEEPS, total - done)
        u = stream.take(n * per)
        zs = np.empty((n, T), np.int64)
        lls, ljs, places = np.empty(n), np.empty(n), np.empty(n, np.int64)
        margin = default_capacity(d.prior.g) if kernel.grow else -1
        ran, used = _run_conjugate(z, u, n, K, *d.conjugate, is_itm, exact, 0.0 if is_itm else float(d.prior.alpha),
                                   d.q, d.log_q, d.log_start, d.pb, urn, int(moves),
                                   ALLOCATIONS.index(kernel.allocation), np.zeros((0, 0)) if d.pairs is None else d.pairs,
                                   int(margin), zs, lls, ljs, places)
        ran = int(ran)
        stream.used(int(used))
        if not is_itm:  # the CRP's log probability as log_joint_parts sums it (math.lgamma, not libm's)
            for r in range(ran):
                key = np.bincount(zs[r]).tobytes()
                lp = ptm_prior.get(key)
                if lp is None:
                    lp = ptm_prior[key] = _network_log_prior(zs[r], d)
                ljs[r] = lls[r] + lp
        if kernel.grow:  # a sweep that needs more labels is recorded under the grown data (as sample())
            grown = grown_data(z, d)
            if grown is not d:
                kernel.data = grown
                ll, lp = log_joint_parts(z, grown)
                lls[ran - 1], ljs[ran - 1] = ll, ll + lp
        keep = np.arange(done + 1, done + ran + 1) > warmup
        first = max(done, warmup) - base
        out[first:first + int(keep.sum())] = zs[:ran][keep]
        kernel.history["log_likelihood"].extend(lls[:ran][keep].tolist())
        kernel.history["log_joint"].extend(ljs[:ran][keep].tolist())
        kernel.history["num_places"].extend(places[:ran][keep].tolist())
        done += ran
        if progress is not None:
            progress.update(ran)
    stream.settle()
    kernel.state = _state(z, kernel.data, done)
    return torch.from_numpy(out)


def _run_batched(kernel: MapGibbsKernel, num_samples: int, warmup_steps: int, progress: bool) -> torch.Tensor:
    # what pyro.infer.MCMC over kernel.sample draws and records: setup, then advance
    kernel.setup(warmup_steps)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=int(num_samples) + int(warmup_steps), desc="Sample", unit="sweep")
    try:
        return advance(kernel, int(num_samples) + int(warmup_steps), bar)
    finally:
        if bar is not None:
            bar.close()


def run_mcmc(kernel: MapGibbsKernel, num_samples: int, warmup_steps: int = 0, progress: bool = False,
             return_mcmc: bool = False, batch: bool = True) -> torch.Tensor | tuple[torch.Tensor, MCMC]:
    """Run ``kernel`` under :class:`pyro.infer.MCMC`; returns the samples of ``assignment``,
    shape ``(num_samples, T)`` (long), and leaves the traces in ``kernel.history``; with
    ``return_mcmc`` also the ``MCMC`` object (for ``.diagnostics()`` and ``.summary()``).

    Without ``return_mcmc`` and with ``batch`` (the default), a kernel that :func:`batched`
    accepts runs many sweeps per compiled call instead (:func:`advance`): the same samples,
    history, final state, data and generator state as under ``pyro.infer.MCMC`` (tested),
    without the per-sweep Python and Pyro overhead (at Austin's 31 observations most of a
    sweep's CPU time). ``batch=False`` always runs ``pyro.infer.MCMC`` (for comparisons)."""
    from pyro.infer import MCMC

    if num_samples < 1:
        raise ValueError(f"run_mcmc: num_samples must be positive, got {num_samples}")
    if warmup_steps < 0:
        raise ValueError(f"run_mcmc: warmup_steps must be non-negative, got {warmup_steps}")
    if batch and not return_mcmc and batched(kernel):
        return _run_batched(kernel, int(num_samples), int(warmup_steps), progress)
    mcmc = MCMC(kernel, num_samples=int(num_samples), warmup_steps=int(warmup_steps), disable_progbar=not progress)
    mcmc.run()
    samples = mcmc.get_samples()["assignment"].long()
    return (samples, mcmc) if return_mcmc else samples


__all__ += ["MapGibbsKernel", "run_mcmc", "split_merge", "blocked_sweep", "grown_data", "pair_weights", "ALLOCATIONS",
            "batched", "advance", "BATCH_SWEEPS"]
