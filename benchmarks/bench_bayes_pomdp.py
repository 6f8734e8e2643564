"""The Bayesian POMDP model's cost under Pyro, and a whole ``ignota learn`` run against hmmlearn.

1. One SVI step (``TraceEnum_ELBO``, an ``AutoDelta`` guide) on 100 episodes x 300 steps, 11
   states, 3 actions, 10 symbols, per-action observations: the collapsed model with its compiled
   likelihood, with the log-space scan, and the per-step model (``hidden="enumerate"``, one Pyro
   site per step, the construction before issue 12), against one VBEM iteration (``vbem`` on the
   same data), all in the same run.
2. ``--cli``: a whole ``ignota learn --method baum-welch --iterations 20 --tolerance 0
   --observations shared`` at 50 states on 100 sequences x 1000 symbols (one action), in a fresh
   process, imports and fixed costs included, against a fresh process running hmmlearn's
   ``CategoricalHMM`` (scaling) for 20 iterations on the same data; and the per-iteration cost
   through the command line as a difference of runs (20 and 5 iterations).

Run: ``.venv/bin/python benchmarks/bench_bayes_pomdp.py [--cli] [--skip-enumerate]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch


def svi_steps(args) -> None:
    import pyro
    from pyro.infer import SVI, TraceEnum_ELBO
    from pyro.infer.autoguide import AutoDelta
    from pyro.optim import Adam

    from ignota.inference.vbem import vbem
    from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch, bayes_pomdp_model

    torch.set_default_dtype(torch.float64)
    g = torch.Generator().manual_seed(0)
    B, T, S, A, O = 100, 300, 11, 3, 10
    batch = EpisodeBatch(torch.randint(O, (B, T), generator=g), torch.randint(A, (B, T - 1), generator=g),
                         torch.full((B,), T), num_observations=O, num_actions=A)
    prior = DirichletPrior.uniform(S, A, O, tied=False)
    vbem(batch, prior, generator=g, iterations=1)  # warm-up: numba's import and first call
    start = time.perf_counter()
    res = vbem(batch, prior, generator=g, iterations=6, tolerance=-1.0)
    vb = (time.perf_counter() - start) / 7  # 6 iterations + the final VBE step
    rows = [("VBEM iteration (vbem)", vb)]
    settings = [("collapsed, compiled likelihood", dict(likelihood="compiled")),
                ("collapsed, log-space scan", dict(likelihood="scan"))]
    if not args.skip_enumerate:
        settings.append(("per-step sites (hidden='enumerate')", dict(hidden="enumerate")))
    for name, kw in settings:
        pyro.clear_param_store()
        model = lambda kw=kw: bayes_pomdp_model(batch, prior, **kw)  # noqa: E731
        elbo = TraceEnum_ELBO(max_plate_nesting=1, strict_enumeration_warning=False)
        from pyro import poutine

        guide = AutoDelta(poutine.block(model, expose=list(prior.tables())))  # the state sites are enumerated
        svi = SVI(model, guide, Adam({"lr": 0.01}), elbo)
        svi.step()
        reps = 1 if "enumerate" in kw.get("hidden", "") else 5
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            svi.step()
            times.append(time.perf_counter() - t0)
        rows.append((f"SVI step, {name}", min(times)))
    print(f"{B} episodes x {T} steps, {S} states, {A} actions, {O} symbols, float64, {torch.get_num_threads()} thread(s)")
    print("| what | seconds | / VBEM iteration |")
    print("|---|---|---|")
    for name, sec in rows:
        print(f"| {name} | {sec:.4f} | x{sec / vb:.2f} |", flush=True)
    del res


HMMLEARN_SCRIPT = """
import sys, time, json
import numpy as np
from hmmlearn import hmm
data = np.load(sys.argv[1])
X, lengths, pi, T, Z = data["X"], data["lengths"], data["pi"], data["T"], data["Z"]
m = hmm.CategoricalHMM(n_components=T.shape[0], n_features=Z.shape[1], init_params="", params="ste",
                       n_iter=int(sys.argv[2]), tol=-np.inf, implementation="scaling")
m.startprob_, m.transmat_, m.emissionprob_ = pi, T, Z
m.fit(X, lengths)
"""


@contextmanager
def learn_cli_harness(S: int, O: int = 10, n_seq: int = 100, length: int = 1000):
    """Fresh-process runs of ``ignota learn`` (Baum-Welch, shared observations, tolerance 0) and of
    hmmlearn's scaling ``CategoricalHMM.fit`` on one random data set of ``n_seq`` x ``length``
    symbols, one thread each. Yields ``(ours, hmmlearn)``: ``ours(k)`` is (wall time, the JSON's
    ``seconds``) of a k-iteration run, ``hmmlearn(k)`` the wall time of k iterations. The numba
    cache is warmed first."""
    rng = np.random.default_rng(0)
    X = rng.integers(O, size=(n_seq * length, 1))
    lengths = np.full(n_seq, length)
    pi, T, Z = rng.dirichlet(np.ones(S)), rng.dirichlet(np.ones(S), size=S), rng.dirichlet(np.ones(O), size=S)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        npz, episodes, script = tmp / "data.npz", tmp / "episodes.jsonl", tmp / "hl.py"
        np.savez(npz, X=X, lengths=lengths, pi=pi, T=T, Z=Z)
        episodes.write_text("".join(json.dumps({"observations": X[i * length:(i + 1) * length, 0].tolist()}) + "\n"
                                    for i in range(n_seq)))
        script.write_text(HMMLEARN_SCRIPT)

        def run(cmd):
            t0 = time.perf_counter()
            out = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if out.returncode != 0:
                raise RuntimeError(out.stderr)
            return time.perf_counter() - t0, out.stdout

        def ours(k):
            wall, out = run([sys.executable, "-m", "ignota", "learn", str(episodes), "--states", str(S), "--method",
                             "baum-welch", "--iterations", str(k), "--tolerance", "0", "--observations", "shared",
                             "--json"])
            return wall, json.loads(out)["seconds"]

        def hmmlearn(k):
            return run([sys.executable, str(script), str(npz), str(k)])[0]

        run([sys.executable, "-m", "ignota", "learn", str(episodes), "--states", "2", "--method", "baum-welch",
             "--iterations", "1"])  # warm the numba cache and the page cache
        yield ours, hmmlearn


def cli_run(args) -> None:
    S, O, n_seq, length = 50, 10, 100, 1000
    with learn_cli_harness(S, O, n_seq, length) as (ours, hmmlearn):
        hl20 = hmmlearn(20)
        hl5 = hmmlearn(5)
        o20, in20 = ours(20)
        o5, in5 = ours(5)
    print(f"\nWhole runs in fresh processes, {S} states, {n_seq} x {length} symbols, {O} symbols, one thread")
    print("| what | ignota learn | hmmlearn | hmmlearn / ignota |")
    print("|---|---|---|---|")
    print(f"| 20 iterations, wall time of the process | {o20:.2f} s | {hl20:.2f} s | x{hl20 / o20:.2f} |")
    print(f"| 5 iterations, wall time of the process | {o5:.2f} s | {hl5:.2f} s | x{hl5 / o5:.2f} |")
    per_ours, per_hl = (o20 - o5) / 15, (hl20 - hl5) / 15
    print(f"| per iteration (difference of the runs / 15) | {per_ours:.3f} s | {per_hl:.3f} s | x{per_hl / per_ours:.2f} |")
    print(f"| fixed cost (20-iteration run - 20 x per iteration) | {o20 - 20 * per_ours:.2f} s | "
          f"{hl20 - 20 * per_hl:.2f} s | |")
    print(f"\n(ignota's reported 'seconds' for the 20 and 5 iteration runs: {in20:.2f} s, {in5:.2f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cli", action="store_true", help="also the whole-run comparison through ignota learn")
    ap.add_argument("--cli-only", action="store_true")
    ap.add_argument("--skip-enumerate", action="store_true", help="skip the slow per-step model")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if not args.cli_only:
        svi_steps(args)
    if args.cli or args.cli_only:
        cli_run(args)


if __name__ == "__main__":
    main()
