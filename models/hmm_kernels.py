"""Compiled (numba) kernels for the action-conditioned HMM recursions on the CPU (used by the
model's likelihood, :mod:`.action_hmm`, and by :mod:`ignota.inference.forward_backward`).

The same scaled recursion as :func:`ignota.inference.forward_backward.forward_backward`'s
reference loop (thesis eq. 6.13-6.23, 6.32-6.33), one episode after another, each step a plain
O(S^2) loop: no per-step Python or dispatch overhead, so it is the fast path for long sequences
and small or moderate state counts (at large S and many episodes the reference loop's batched
matrix products win; :func:`~ignota.inference.forward_backward.choose_method` picks).

Arrays are NumPy float64 / int64, C-contiguous, batch-major (the torch wrappers convert):

- ``initial[b, s]`` (B, S); ``transition[a, s, s']`` (A, S, S); ``likelihood[b, t, s]`` (B, T, S)
- ``actions[b, t]`` (B, T - 1); ``lengths[b]`` (B,)

Numba compiles on first use (cached on disk, ``cache=True``); importing this module does not.
"""

from __future__ import annotations

import numpy as np

__all__ = ["forward_backward_kernel", "viterbi_kernel"]

_KERNELS: dict = {}


def _compile():
    if _KERNELS:
        return _KERNELS
    import numba

    # reassociation lets the inner sums vectorise; no nnan/ninf, so the zero-probability checks stay
    @numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
    def fb(initial, transition, lik_table, lik_rows, actions, lengths, weights, gamma, keep_gamma, log_lik, xi,
           init_counts, status, emission_rows, emission_counts):
        # the likelihood of step t of episode b is the row lik_table[lik_rows[b, t]] (the table's
        # own rows for an observation model, or a (B*T, S) likelihood with rows b*T + t); with
        # keep_gamma False, gamma is one (1, T, S) scratch episode (no posterior is returned)
        B, T = lik_rows.shape
        S = lik_table.shape[1]
        # emission_counts[emission_rows[b, t], s] += weight_b gamma_t(s) (the E-step's observation
        # counts, fused); skipped when emission_counts has no rows
        count_emissions = emission_counts.shape[0] > 0
        alpha_scale = np.empty(T)
        beta = np.empty(S)
        new_beta = np.empty(S)
        w = np.empty(S)
        for b in range(B):
            n = lengths[b]
            wb = weights[b]
            alpha = gamma[b] if keep_gamma else gamma[0]  # (T, S): alpha_hat_t, then gamma_t
            s = 0.0
            r0 = lik_rows[b, 0]
            for j in range(S):
                v = initial[b, j] * lik_table[r0, j]
                alpha[0, j] = v
                s += v
            if not (s > 0.0) or not np.isfinite(s):
                status[0] = b
                status[1] = 0
                return
            alpha_scale[0] = s
            for j in range(S):
                alpha[0, j] /= s
            for t in range(1, n):
                a = actions[b, t - 1]
                for j in range(S):
                    alpha[t, j] = 0.0
                for i in range(S):
                    ai = alpha[t - 1, i]
                    if ai != 0.0:
                        for j in range(S):
                            alpha[t, j] += ai * transition[a, i, j]
                s = 0.0
                rt = lik_rows[b, t]
                for j in range(S):
                    v = alpha[t, j] * lik_table[rt, j]
                    alpha[t, j] = v
                    s += v
                if not (s > 0.0) or not np.isfinite(s):
                    status[0] = b
                    status[1] = t
                    return
                alpha_scale[t] = s
                inv = 1.0 / s
                for j in range(S):
                    alpha[t, j] *= inv
            ll = 0.0
            for t in range(n):
                ll += np.log(alpha_scale[t])
            log_lik[b] = ll
            for j in range(S):
                beta[j] = 1.0
            for t in range(n - 1, 0, -1):
                a = actions[b, t - 1]
                inv = 1.0 / alpha_scale[t]
                rt = lik_rows[b, t]
                for j in range(S):
                    w[j] = lik_table[rt, j] * beta[j] * inv
                # xi accumulates sum alpha_{t-1}(i) w_t(j) (a rank-one update, one multiply less per
                # entry); the caller multiplies by T[a, i, j] once at the end
                for i in range(S):
                    ai = alpha[t - 1, i] * wb
                    acc = 0.0
                    for j in range(S):
                        acc += transition[a, i, j] * w[j]
                        xi[a, i, j] += ai * w[j]
                    new_beta[i] = acc
                for j in range(S):
                    alpha[t, j] *= beta[j]
                    beta[j] = new_beta[j]
                if count_emissions:
                    r = emission_rows[b, t]
                    for j in range(S):
                        emission_counts[r, j] += wb * alpha[t, j]
            for j in range(S):
                alpha[0, j] *= beta[j]
                init_counts[j] += wb * alpha[0, j]
            if count_emissions:
                r = emission_rows[b, 0]
                for j in range(S):
                    emission_counts[r, j] += wb * alpha[0, j]
            if keep_gamma:
                for t in range(n, T):
                    for j in range(S):
                        alpha[t, j] = 0.0

    @numba.njit(cache=True, nogil=True)
    def vit(log_initial, log_transition, log_likelihood, actions, lengths, paths, best):
        B, T, S = log_likelihood.shape
        delta = np.empty(S)
        new = np.empty(S)
        back = np.empty((T, S), dtype=np.int64)
        for b in range(B):
            n = lengths[b]
            for j in range(S):
                delta[j] = log_initial[b, j] + log_likelihood[b, 0, j]
            for t in range(1, n):
                a = actions[b, t - 1]
                for j in range(S):
                    m = -np.inf
                    arg = 0
                    for i in range(S):
                        v = delta[i] + log_transition[a, i, j]
                        if v > m:
                            m = v
                            arg = i
                    new[j] = m + log_likelihood[b, t, j]
                    back[t, j] = arg
                for j in range(S):
                    delta[j] = new[j]
            m = -np.inf
            arg = 0
            for j in range(S):
                if delta[j] > m:
                    m = delta[j]
                    arg = j
            best[b] = m
            paths[b, n - 1] = arg
            for t in range(n - 1, 0, -1):
                arg = back[t, arg]
                paths[b, t - 1] = arg
            for t in range(n, T):
                paths[b, t] = 0

    _KERNELS["fb"] = fb
    _KERNELS["viterbi"] = vit
    return _KERNELS


def forward_backward_kernel(initial: np.ndarray, transition: np.ndarray, likelihood: np.ndarray, actions: np.ndarray,
                            lengths: np.ndarray, weights: np.ndarray | None = None,
                            emission_rows: np.ndarray | None = None, num_emission_rows: int = 0,
                            likelihood_rows: np.ndarray | None = None,
                            keep_posterior: bool = True) -> tuple[np.ndarray | None, ...]:
    """Run the compiled forward-backward; returns (log_lik (B,), gamma (B, T, S), xi (A, S, S),
    initial_counts (S,), status) with ``status = (b, t)`` of the first step of probability zero,
    or ``(-1, -1)``. ``weights`` (B,), default 1: the counts xi and initial_counts are
    sum_b weights[b] * (episode b's counts) (gamma is unweighted).

    With ``emission_rows`` (B, T) int64 in ``0..num_emission_rows - 1``, the result has a sixth
    element, ``emission_counts`` (num_emission_rows, S): sum over the steps of each episode
    (weighted) of gamma_t at row ``emission_rows[b, t]`` (the observation counts of the E-step,
    accumulated in the same pass).

    With ``likelihood_rows`` (B, T) int64, ``likelihood`` is a table (R, S) and step t of episode
    b has the likelihood ``likelihood[likelihood_rows[b, t]]`` (no (B, T, S) array is built).
    ``keep_posterior=False`` returns ``gamma = None`` (the pass keeps one episode's messages)."""
    k = _compile()["fb"]
    if likelihood_rows is None:
        B, T, S = likelihood.shape
        table = likelihood.reshape(B * T, S)
        rows_lik = np.arange(B * T, dtype=np.int64).reshape(B, T)
    else:
        (B, T), S = likelihood_rows.shape, likelihood.shape[1]
        table, rows_lik = likelihood, likelihood_rows
    A = transition.shape[0]
    gamma = np.empty((B if keep_posterior else 1, T, S))
    log_lik = np.zeros(B)
    xi = np.zeros((A, S, S))
    init_counts = np.zeros(S)
    status = np.full(2, -1, dtype=np.int64)
    if weights is None:
        weights = np.ones(B)
    if emission_rows is None:
        rows, emission_counts = np.zeros((B, 1), dtype=np.int64), np.zeros((0, S))
    else:
        rows, emission_counts = emission_rows, np.zeros((num_emission_rows, S))
    k(initial, transition, table, rows_lik, actions, lengths, weights, gamma, keep_posterior, log_lik, xi, init_counts,
      status, rows, emission_counts)
    xi *= transition
    gamma = gamma if keep_posterior else None
    if emission_rows is None:
        return log_lik, gamma, xi, init_counts, status
    return log_lik, gamma, xi, init_counts, status, emission_counts


def viterbi_kernel(log_initial: np.ndarray, log_transition: np.ndarray, log_likelihood: np.ndarray,
                   actions: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compiled max-product decoding; returns (paths (B, T) int64, best log joint (B,))."""
    k = _compile()["viterbi"]
    B, T, S = log_likelihood.shape
    paths = np.zeros((B, T), dtype=np.int64)
    best = np.empty(B)
    k(log_initial, log_transition, log_likelihood, actions, lengths, paths, best)
    return paths, best
