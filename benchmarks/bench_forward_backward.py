"""Per-iteration time of ignota's Baum-Welch and VBEM against hmmlearn's on the same data.

Data (issue 5; ../shared/reference/values.md has hmmlearn's figures on this machine): 100
sequences of 1000 symbols (100,000 in all), 10 symbols, a single action (so that hmmlearn runs
the same model), 11, 50 and 200 hidden states, float64, one thread. One EM iteration = E-step
(forward-backward and expected counts) + M-step, from the same starting parameters for both.

hmmlearn's 200-state runs are slow (about 16 s per iteration with ``implementation="scaling"``,
about 100 s with the default ``"log"``): by default we time ``--hmmlearn-iterations`` (1 at 200
states) and skip the log implementation at 200 states (``--log-at-200`` to run it).

``--long`` adds the one-long-sequence case (1 sequence x 10^5 steps, 11 states, one
Baum-Welch iteration) for each forward-backward implementation (``numba``, ``loop``, ``scan``
and what ``auto`` picks), against hmmlearn's scaling implementation measured in the same run.
The table says which implementation ``auto`` ran for each row.

``--cli``: instead, the per-iteration cost through ``ignota learn`` (Baum-Welch, shared
observations) as a difference of two fresh runs, against hmmlearn's fit in fresh processes.

Run: ``.venv/bin/python benchmarks/bench_forward_backward.py [--states 11 50 200] [--long] [--no-log] [--cli] [--device cuda]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch


def make_data(num_states: int, seed: int = 0, sequences: int = 100, length: int = 1000, symbols: int = 10):
    rng = np.random.default_rng(seed)
    X = rng.integers(symbols, size=(sequences * length, 1))
    lengths = np.full(sequences, length)
    pi = rng.dirichlet(np.ones(num_states))
    T = rng.dirichlet(np.ones(num_states), size=num_states)
    Z = rng.dirichlet(np.ones(symbols), size=num_states)
    return X, lengths, pi, T, Z


def time_ours(method: str, X, lengths, pi, T, Z, iterations: int, device: str, fb: str = "auto") -> list[float]:
    from ignota.inference.baum_welch import m_step
    from ignota.inference.forward_backward import expected_counts
    from ignota.inference.vbem import _vb_parameters, lower_bound, vb_m_step
    from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch, POMDPParameters

    e_step = lambda p, b: expected_counts(p, b, method=fb)  # noqa: E731
    vb_e_step = lambda q, b: expected_counts(_vb_parameters(q, None, None), b, method=fb)  # noqa: E731

    S, O = T.shape[0], Z.shape[1]
    obs = torch.as_tensor(X[:, 0].reshape(len(lengths), -1), device=device)
    batch = EpisodeBatch(obs, torch.zeros(obs.shape[0], obs.shape[1] - 1, dtype=torch.long, device=device),
                         torch.as_tensor(lengths, device=device), num_observations=O)
    t = lambda x: torch.as_tensor(x, dtype=torch.float64, device=device)  # noqa: E731
    params = POMDPParameters(t(pi), t(T)[None], t(Z))
    times = []
    if method == "baum-welch":
        for _ in range(iterations):
            start = time.perf_counter()
            counts = e_step(params, batch)
            float(counts.log_likelihood)
            params = m_step(counts, params)
            _sync(device)
            times.append(time.perf_counter() - start)
    else:
        n = X.shape[0]
        prior = DirichletPrior.uniform(S, 1, O, count=1.0 / S, device=device)
        q = DirichletPrior(t(pi) * len(lengths) + 1e-3, t(T)[None] * n / S, t(Z) * n / S)
        for _ in range(iterations):
            start = time.perf_counter()
            counts = vb_e_step(q, batch)
            float(lower_bound(q, prior, counts))
            q = vb_m_step(prior, counts)
            _sync(device)
            times.append(time.perf_counter() - start)
    return times


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_hmmlearn(method: str, X, lengths, pi, T, Z, iterations: int, implementation: str) -> float:
    """Seconds per iteration of hmmlearn's fit over ``iterations`` iterations (tol -inf)."""
    from hmmlearn import hmm, vhmm

    S, O = T.shape[0], Z.shape[1]
    if method == "baum-welch":
        model = hmm.CategoricalHMM(n_components=S, n_features=O, init_params="", params="ste", n_iter=iterations,
                                   tol=-np.inf, implementation=implementation)
        model.startprob_, model.transmat_, model.emissionprob_ = pi, T, Z
    else:
        n = X.shape[0]
        model = vhmm.VariationalCategoricalHMM(n_components=S, n_features=O, init_params="", params="ste",
                                               n_iter=iterations, tol=-np.inf, implementation=implementation)
        model.startprob_prior_, model.transmat_prior_ = np.full(S, 1.0 / S), np.full((S, S), 1.0 / S)
        model.emissionprob_prior_ = np.full((S, O), 1.0 / S)
        model.startprob_posterior_ = pi * len(lengths) + 1e-3
        model.transmat_posterior_, model.emissionprob_posterior_ = T * n / S, Z * n / S
    start = time.perf_counter()
    model.fit(X, lengths)
    return (time.perf_counter() - start) / iterations


def time_pomegranate(X, lengths, pi, T, Z, iterations: int = 2) -> float:
    """Seconds per Baum-Welch iteration of pomegranate's ``DenseHMM`` (PyTorch, float64), as the
    difference of fits of 1 and 1 + ``iterations`` iterations (its setup excluded)."""
    from pomegranate.distributions import Categorical
    from pomegranate.hmm import DenseHMM

    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)  # pomegranate builds its buffers in the default dtype
    try:
        S = T.shape[0]
        x = torch.as_tensor(X[:, 0].reshape(len(lengths), -1, 1))

        def fit(k):
            dists = [Categorical(torch.tensor(Z[i:i + 1])) for i in range(S)]
            m = DenseHMM(dists, edges=torch.tensor(T), starts=torch.tensor(pi), max_iter=k, tol=0.0, verbose=False)
            start = time.perf_counter()
            m.fit(x)
            return time.perf_counter() - start

        return (fit(1 + iterations) - fit(1)) / iterations
    finally:
        torch.set_default_dtype(old)


def long_sequence(args) -> None:
    """1 x 10^5 steps, 11 states: one Baum-Welch iteration per implementation against hmmlearn."""
    from ignota.inference.forward_backward import choose_method

    rng = np.random.default_rng(1)
    S, O, n = 11, 10, 100_000
    X = rng.integers(O, size=(n, 1))
    lengths = np.array([n])
    pi, T, Z = rng.dirichlet(np.ones(S)), rng.dirichlet(np.ones(S), size=S), rng.dirichlet(np.ones(O), size=S)
    ref = min(time_hmmlearn("baum-welch", X, lengths, pi, T, Z, 1, "scaling") for _ in range(3))
    if args.pomegranate:
        pg = time_pomegranate(X, lengths, pi, T, Z, 1)
        print(f"\npomegranate DenseHMM on the long sequence: {pg:.3f} s per iteration")
    print(f"\n1 sequence x {n} steps, {S} states, {O} symbols, one Baum-Welch iteration; hmmlearn scaling "
          f"{ref:.4f} s (best of 3); auto picks {choose_method(1, n, S, args.device)!r}")
    print("| implementation | ignota s/iter | hmmlearn / ignota |")
    print("|---|---|---|")
    for fb in ("numba", "scan", "loop", "auto"):
        if fb == "numba" and args.device != "cpu":
            continue
        reps = 2 if fb in ("scan", "loop") else 4
        ours = min(time_ours("baum-welch", X, lengths, pi, T, Z, reps, args.device, fb)[1:])
        print(f"| {fb} | {ours:.4f} | x{ref / ours:.2f} |", flush=True)


#: (ours, hmmlearn) iteration counts differenced by ``--cli`` per state count.
CLI_ITERATIONS = {11: ((5, 25), (5, 25)), 50: ((5, 20), (5, 20)), 200: ((3, 8), (1, 3))}


def cli_per_iteration(S: int) -> None:
    """Per iteration through ``ignota learn`` as a difference of two fresh runs (their JSON
    ``seconds`` and their wall time) against hmmlearn's fit in fresh processes, same data and
    iteration counts (:data:`CLI_ITERATIONS`); the data of ``bench_bayes_pomdp.py --cli``."""
    from bench_bayes_pomdp import learn_cli_harness

    (lo, hi), (hlo, hhi) = CLI_ITERATIONS.get(S, ((3, 8), (1, 3)))
    with learn_cli_harness(S) as (ours, hmmlearn):
        h_lo = hmmlearn(hlo)
        h_hi = hmmlearn(hhi)
        (w_lo, s_lo), (w_hi, s_hi) = ours(lo), ours(hi)
    hl, by_seconds, by_wall = (h_hi - h_lo) / (hhi - hlo), (s_hi - s_lo) / (hi - lo), (w_hi - w_lo) / (hi - lo)
    print(f"| {S} | {lo}, {hi} / {hlo}, {hhi} | {by_seconds:.4f} / {by_wall:.4f} | {hl:.4f} | "
          f"x{hl / by_seconds:.2f} / x{hl / by_wall:.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, nargs="+", default=[11, 50, 200])
    ap.add_argument("--iterations", type=int, default=5, help="our iterations per setting (median reported)")
    ap.add_argument("--hmmlearn-iterations", type=int, nargs="+", default=None,
                    help="hmmlearn iterations per state count (default 3, 2, 1 for 11, 50, 200)")
    ap.add_argument("--log-at-200", action="store_true", help="also time hmmlearn's log implementation at 200 states")
    ap.add_argument("--no-log", action="store_true", help="skip hmmlearn's (slow) log implementation everywhere")
    ap.add_argument("--cli", action="store_true",
                    help="only the per-iteration cost through `ignota learn` (difference of fresh runs) per --states")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--long", action="store_true", help="also the 1 x 10^5-step sequence per implementation")
    ap.add_argument("--long-only", action="store_true", help="only the long sequence")
    ap.add_argument("--pomegranate", action="store_true",
                    help="also pomegranate's DenseHMM (Baum-Welch rows; pip install pomegranate, the bench extra)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    defaults = {11: 3, 50: 2, 200: 1}
    hl_iters = args.hmmlearn_iterations or [defaults.get(s, 1) for s in args.states]
    if args.long_only:
        long_sequence(args)
        return
    if args.cli:
        print("| states | iterations differenced (ours / hmmlearn) | ignota s/iter (seconds / wall) | hmmlearn s/iter | "
              "ratio (seconds / wall) |")
        print("|---|---|---|---|---|")
        for S in args.states:
            cli_per_iteration(S)
        return
    from ignota.inference.forward_backward import choose_method

    print(f"100 sequences x 1000 symbols, 10 symbols, float64, {args.threads} thread(s), ignota on {args.device}")
    print("| states | method | auto picks | ignota s/iter | hmmlearn scaling s/iter | ratio | hmmlearn log s/iter | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for S, k in zip(args.states, hl_iters):
        data = make_data(S)
        for method in ("baum-welch", "vbem"):
            ours = statistics.median(time_ours(method, *data, args.iterations, args.device)[1:] or [float("nan")])
            ref = time_hmmlearn(method, *data, k, "scaling")
            if args.no_log or (S >= 200 and not args.log_at_200):
                log_cell, log_ratio = "skipped", ""
            else:
                ref_log = time_hmmlearn(method, *data, k, "log")
                log_cell, log_ratio = f"{ref_log:.3f}", f"x{ref_log / ours:.1f}"
            print(f"| {S} | {method} | {choose_method(100, 1000, S, args.device)} | {ours:.4f} | {ref:.3f} ({k} it) | "
                  f"x{ref / ours:.1f} | {log_cell} | {log_ratio} |", flush=True)
            if args.pomegranate and method == "baum-welch":
                pg = time_pomegranate(*data, 1 if S >= 200 else 2)
                print(f"|   | pomegranate DenseHMM | | {pg:.4f} s/iter | ratio pomegranate / ignota x{pg / ours:.1f} | | | |",
                      flush=True)
    if args.long:
        long_sequence(args)


if __name__ == "__main__":
    main()
