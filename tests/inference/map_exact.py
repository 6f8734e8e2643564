"""Exact posteriors of tiny topological-map problems by enumeration, and a total-variation
check with a bound derived for the number of samples (shared by the Gibbs tests)."""

from __future__ import annotations

import itertools
import math
from collections import Counter

import numpy as np

from ignota.inference.map_gibbs import log_joint_parts, run_mcmc
from ignota.models.ptm import canonical_partition


def exact_partition_posterior(data, labels, labelled: bool = True):
    """P(partition | x) by summing the labelled joint over all ``labels ** T`` assignments (the
    ITM), or, ``labelled=False``, the partition joint over each partition once (the PTM)."""
    logs: dict[tuple, list[float]] = {}
    for z in itertools.product(range(labels), repeat=data.num_observations):
        if not labelled and tuple(z) != canonical_partition(z):
            continue
        ll, lp = log_joint_parts(np.array(z), data)
        if lp > -math.inf:
            logs.setdefault(canonical_partition(z), []).append(ll + lp)
    keys = sorted(logs)
    lse = np.array([np.logaddexp.reduce(logs[k]) for k in keys])
    p = np.exp(lse - np.logaddexp.reduce(lse))
    return dict(zip(keys, p))


def tv_bound(posterior: dict, n: int, inflation: float = 6.0, delta: float = 1e-3) -> float:
    """Bound on TV(empirical, posterior) for ``n`` samples: with ``n_eff = n / inflation`` (the
    chain's autocorrelation, checked loose for these tiny chains), E[TV] <= 1/2 sum_i
    sqrt(p_i / n_eff), and McDiarmid adds sqrt(log(1/delta) / (2 n_eff)) for failure rate delta."""
    n_eff = n / inflation
    p = np.array(list(posterior.values()))
    return float(0.5 * np.sqrt(p * (1 - p) / n_eff).sum() + math.sqrt(math.log(1 / delta) / (2 * n_eff)))


def empirical(samples) -> dict:
    c = Counter(canonical_partition(z) for z in samples.tolist())
    n = sum(c.values())
    return {k: v / n for k, v in c.items()}


def tv(p: dict, q: dict) -> float:
    keys = set(p) | set(q)
    return 0.5 * sum(abs(p.get(k, 0.0) - q.get(k, 0.0)) for k in keys)


def sample_partitions(kernel, n: int, thin: int = 2, warmup: int = 50):
    samples = run_mcmc(kernel, n * thin, warmup_steps=warmup)
    return samples[thin - 1::thin]


def sampled_within_bound(kernel, exact: dict, n: int) -> tuple[dict, float]:
    """Draw ``n`` thinned samples of ``kernel``, check that their empirical distribution is within
    :func:`tv_bound` of ``exact`` in total variation, and return ``(empirical, bound)`` (for the
    tests' negative controls against the same bound)."""
    emp = empirical(sample_partitions(kernel, n))
    bound = tv_bound(exact, n)
    distance = tv(emp, exact)
    assert distance < bound, f"TV {distance:.4f} to the exact posterior is not below the bound {bound:.4f}"
    return emp, bound


def move_samples(kernel, n: int, thin: int = 2, warmup: int = 60, seed: int = 12, **moves):
    """``n`` thinned samples of a chain of ``ignota.inference.map_gibbs.step`` with no Gibbs sweep
    (``gibbs=False``) and the moves named in ``moves`` (e.g. ``blocked_sweeps=1``), from the
    kernel's initial state: for testing a move alone against :func:`exact_partition_posterior`."""
    import torch

    from ignota.inference.map_gibbs import step

    g = torch.Generator().manual_seed(seed)
    kernel.setup(0)
    state, out = kernel.state, []
    for i in range(n * thin + warmup):
        state = step(state, kernel.data, g, gibbs=False, **moves)
        if i >= warmup and (i - warmup) % thin == 0:
            out.append([int(v) for v in state.assignment])
    return torch.tensor(out)
