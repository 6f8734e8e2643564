"""Summaries of topological-map samples (thesis 7.5): distinct samples (up to relabelling), the
log-likelihood trace and its variance, the distribution over the number of places, the best map,
connection probabilities, and what the thesis lacked: agreement with the ground-truth places
(adjusted Rand index, variation of information) for every sample. :func:`fit_map` runs a sampler
and summarises it in one call (used by the experiments and ``ignota map``)."""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch

from ignota.inference.gibbs_itm import ITMGibbs
from ignota.inference.gibbs_ptm import PTMGibbs
from ignota.inference.map_gibbs import MapGibbsKernel, run_mcmc
from ignota.models.itm import ITMPrior, poisson_binomial
from ignota.models.ptm import PTMPrior, canonical_partition, synthesised_edges

if TYPE_CHECKING:
    import os

    import networkx as nx

    from ignota.models.sensors import Sensor

__all__ = [
    "MapSummary",
    "adjusted_rand_index",
    "variation_of_information",
    "edge_probabilities",
    "summarise_samples",
    "chain_diagnostics",
    "chain_kernel",
    "fit_map",
    "default_split_merge",
    "map_graph",
    "write_graphml",
]


def _contingency(a: Sequence[int], b: Sequence[int]) -> np.ndarray:
    a = np.asarray(canonical_partition(a))
    b = np.asarray(canonical_partition(b))
    if a.shape != b.shape:
        raise ValueError(f"partitions of different lengths {a.shape[0]} and {b.shape[0]}")
    table = np.zeros((a.max() + 1, b.max() + 1))
    np.add.at(table, (a, b), 1.0)
    return table


def adjusted_rand_index(a: Sequence[int], b: Sequence[int]) -> float:
    """Hubert and Arabie's adjusted Rand index of two labelings of the same items (1 = same
    partition, about 0 = chance)."""
    table = _contingency(a, b)
    n = table.sum()
    comb = lambda x: x * (x - 1) / 2.0  # noqa: E731
    index = comb(table).sum()
    rows, cols = comb(table.sum(1)).sum(), comb(table.sum(0)).sum()
    expected = rows * cols / comb(n) if n > 1 else 0.0
    top = 0.5 * (rows + cols)
    if top == expected:
        return 1.0
    return float((index - expected) / (top - expected))


def variation_of_information(a: Sequence[int], b: Sequence[int]) -> float:
    """Meila's variation of information H(A|B) + H(B|A) in nats (0 = same partition)."""
    table = _contingency(a, b) / len(a)
    pa, pb = table.sum(1), table.sum(0)
    nz = table > 0
    mi = (table[nz] * np.log(table[nz] / np.outer(pa, pb)[nz])).sum()
    ha = -(pa * np.log(pa)).sum()
    hb = -(pb * np.log(pb)).sum()
    return float(max(ha + hb - 2.0 * mi, 0.0))


def edge_probabilities(places: Sequence[int], prior: ITMPrior | PTMPrior) -> np.ndarray:
    """Connection probabilities between the places of one map, shape ``(P, P)`` over its
    canonical labels, averaged over both directions (the thesis' figures draw the mean).

    ITM (exact network model): ``P(E_ij = 1 | walk)``, 1 for transitions taken, otherwise
    ``q_j E[(s+1+N_{-S-j})^-m] / E[(s+N_{-S})^-m]`` for place ``i`` with successor set ``S``
    (``|S| = s``) and ``m`` departures. PTM (or anything else): synthesised edges, the counts of
    consecutive observations in different places divided by the largest count."""
    z = np.asarray(places, dtype=np.int64)
    labels = sorted(set(z.tolist()))
    P = len(labels)
    if not isinstance(prior, ITMPrior):
        canon = canonical_partition(z)
        e = synthesised_edges(canon, P)
        return e / e.max() if e.max() > 0 else e
    q = prior.weights
    index = {k: i for i, k in enumerate(labels)}
    prob = np.zeros((P, P))
    for i, k in enumerate(labels):
        succ = [int(b) for a, b in zip(z[:-1], z[1:]) if a == k]
        if not succ:
            prob[i] = [q[j] for j in labels]  # no departures: the prior
            continue
        S = sorted(set(succ))
        s, m = len(S), len(succ)
        rest = [j for j in range(prior.capacity) if j not in S]
        pmf = poisson_binomial(q[rest])
        n = np.arange(len(pmf))
        denom = np.sum(pmf * (s + n) ** (-float(m)))
        for j in labels:
            if j in S:
                prob[i, index[j]] = 1.0
            else:
                rest_j = [r for r in rest if r != j]
                pmf_j = poisson_binomial(q[rest_j])
                nj = np.arange(len(pmf_j))
                prob[i, index[j]] = q[j] * np.sum(pmf_j * (s + 1 + nj) ** (-float(m))) / denom
    # reorder to canonical labels (order of first appearance)
    canon_order = list(dict.fromkeys(z.tolist()))
    perm = [index[k] for k in canon_order]
    prob = prob[np.ix_(perm, perm)]
    return 0.5 * (prob + prob.T)


@dataclass
class MapSummary:
    """What the thesis reports for a run, and more (JSON-ready through :meth:`to_json`)."""

    model: str
    iterations: int
    distinct_samples: int
    log_likelihood: list[float]
    log_likelihood_variance: float
    log_joint: list[float]
    places_histogram: dict[int, int]
    best_index: int
    best_places: list[int]
    best_num_places: int
    best_log_joint: float
    best_edge_probabilities: list[list[float]]
    adjusted_rand_index: list[float] | None = None
    variation_of_information: list[float] | None = None
    best_adjusted_rand_index: float | None = None
    mean_adjusted_rand_index: float | None = None
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)
    distinct_assignments: int | None = None
    """distinct labelled assignments (the ITM's labels carry weight ``g^j``, so two samples with
    one partition and different labels are different states; the thesis' "distinct samples"
    are comparable with this count, ``distinct_samples`` counts partitions)"""

    def to_json(self, traces: bool = True) -> dict:
        d = asdict(self)
        d["places_histogram"] = {str(k): v for k, v in sorted(self.places_histogram.items())}
        if not traces:
            for key in ("log_likelihood", "log_joint", "adjusted_rand_index", "variation_of_information"):
                d.pop(key)
        return d


def summarise_samples(samples: torch.Tensor, log_likelihood: Sequence[float], log_joint: Sequence[float], prior: ITMPrior | PTMPrior,
                      truth: Sequence[int] | None = None, model: str = "", seconds: float = 0.0) -> MapSummary:
    """Summarise ``samples`` (shape ``(N, T)``, labels) with their traces. The best map is the
    sample of highest log joint; distinct samples are counted up to relabelling."""
    z = samples.cpu().numpy() if isinstance(samples, torch.Tensor) else np.asarray(samples)
    N = len(z)
    if N == 0 or len(log_likelihood) != N or len(log_joint) != N:
        raise ValueError(f"summarise_samples: {N} samples, {len(log_likelihood)} log-likelihoods, {len(log_joint)} log joints")
    canon = [canonical_partition(row) for row in z]
    counts = Counter(len(set(c)) for c in canon)
    best = int(np.argmax(log_joint))
    ll = np.asarray(log_likelihood, dtype=np.float64)
    out = MapSummary(
        model=model,
        iterations=N,
        distinct_samples=len(set(canon)),
        log_likelihood=[float(v) for v in ll],
        log_likelihood_variance=float(ll.var(ddof=1)) if N > 1 else 0.0,
        log_joint=[float(v) for v in log_joint],
        places_histogram=dict(sorted(counts.items())),
        best_index=best,
        best_places=list(canon[best]),
        best_num_places=len(set(canon[best])),
        best_log_joint=float(log_joint[best]),
        best_edge_probabilities=edge_probabilities(z[best], prior).round(6).tolist(),
        seconds=float(seconds),
        distinct_assignments=len({tuple(int(v) for v in row) for row in z}),
    )
    if truth is not None:
        truth = list(truth)
        cache: dict[tuple, tuple[float, float]] = {}
        ari, vi = [], []
        for c in canon:
            if c not in cache:
                cache[c] = (adjusted_rand_index(c, truth), variation_of_information(c, truth))
            ari.append(cache[c][0])
            vi.append(cache[c][1])
        out.adjusted_rand_index = ari
        out.variation_of_information = vi
        out.best_adjusted_rand_index = ari[best]
        out.mean_adjusted_rand_index = float(np.mean(ari))
    return out


def map_graph(places: Sequence[int], edge_probabilities: np.ndarray | torch.Tensor,
              odometry: np.ndarray | torch.Tensor | None = None, min_probability: float = 0.0) -> nx.Graph:
    """The map as a ``networkx.Graph`` (needs the optional ``graph`` extra): one node per place
    of ``places`` (canonical labels ``0..P-1``, order of first appearance) with its
    ``observations`` (count) and, given ``odometry`` ``(T, 2)``, the mean ``x``, ``y`` of its
    readings; one edge per pair with connection probability above ``min_probability``
    (``edge_probabilities`` ``(P, P)``, e.g. :attr:`MapSummary.best_edge_probabilities`),
    attribute ``probability``. Self-loops are kept (the ITM allows them)."""
    import networkx as nx

    canon = np.asarray(canonical_partition(places))
    prob = np.asarray(edge_probabilities, dtype=np.float64)
    P = int(canon.max()) + 1 if len(canon) else 0
    if prob.shape != (P, P):
        raise ValueError(f"map_graph: {P} places need a ({P}, {P}) edge-probability matrix, got {prob.shape}")
    g = nx.Graph()
    odo = None if odometry is None else np.asarray(odometry, dtype=np.float64)
    for k in range(P):
        members = np.flatnonzero(canon == k)
        attrs = {"observations": int(len(members))}
        if odo is not None:
            attrs.update(x=float(odo[members, 0].mean()), y=float(odo[members, 1].mean()))
        g.add_node(k, **attrs)
    for i in range(P):
        for j in range(i, P):
            if prob[i, j] > min_probability:
                g.add_edge(i, j, probability=float(prob[i, j]))
    return g


def write_graphml(graph: nx.Graph, path: str | os.PathLike) -> None:
    """Write a :func:`map_graph` to ``path`` as GraphML (atomically)."""
    import networkx as nx

    from ignota.models.atomic import atomic_path

    with atomic_path(path, suffix=".graphml", make_parents=True) as tmp:
        nx.write_graphml(graph, tmp)


def chain_diagnostics(traces: dict[str, Sequence[Sequence[float]]]) -> tuple[dict, dict]:
    """Split R-hat and effective sample size (Pyro's ``split_gelman_rubin`` and
    ``effective_sample_size``, Gelman et al. BDA3 11.4-11.5) of each named trace, given as one
    list per chain (equal lengths). Returns ``(r_hat, effective_samples)`` dicts of floats; a
    constant trace has R-hat 1 and as many effective samples as draws."""
    from pyro.ops.stats import effective_sample_size, split_gelman_rubin

    r_hat, ess = {}, {}
    for name, chains in traces.items():
        x = torch.as_tensor(np.asarray(chains, dtype=np.float64))
        if x.dim() != 2 or x.shape[1] < 4:
            r_hat[name], ess[name] = None, None
            continue
        if float(x.max() - x.min()) == 0.0:
            r_hat[name], ess[name] = 1.0, float(x.numel())
            continue
        r_hat[name] = float(split_gelman_rubin(x, chain_dim=0, sample_dim=1))
        ess[name] = float(effective_sample_size(x, chain_dim=0, sample_dim=1))
    return r_hat, ess


def chain_kernel(sensor: Sensor, data: Any, model: str, seed: int, *, g: float = 0.5, alpha: float = 5.0,
                 edge_model: str = "exact", capacity: int | None = None, split_merge: int = 0, blocked: int = 0,
                 block_length: int = 8, allocation: str = "random", pair_temperature: float | None = None,
                 thesis_update: str = "gibbs") -> MapGibbsKernel:
    """The Gibbs kernel of one chain of :func:`fit_map`: the ITM's (``model="itm"``) or the PTM's
    (``"ptm"``) over prepared ``data``, seeded with ``seed``."""
    moves = dict(split_merge=split_merge, blocked=blocked, block_length=block_length, allocation=allocation,
                 pair_temperature=pair_temperature)
    if model == "itm":
        return ITMGibbs(sensor, data, g=g, capacity=capacity, edge_model=edge_model, seed=seed, prepared=True,
                        thesis_update=thesis_update, **moves)
    return PTMGibbs(sensor, data, alpha=alpha, seed=seed, prepared=True, **moves)


DEFAULT_SPLIT_MERGE = 40
"""Split-merge moves per sweep that :func:`fit_map` adds by default to the ITM's sweeps (with
the exact network model), with sequential allocation and half the pairs drawn by similarity
(:data:`DEFAULT_PAIR_TEMPERATURE`): measured better in effective samples per CPU second than
the single-site sweeps ``ignota map`` ran before, on Two Squares and Austin
(benchmarks/README.md); for the PTM (and the thesis' urn network, not measured) the default
stays 0."""

DEFAULT_PAIR_TEMPERATURE = 3.0
"""The split-merge moves' similarity temperature by default (:func:`ignota.inference.map_gibbs.pair_weights`)."""


def default_split_merge(model: str, edge_model: str = "exact") -> int:
    """The split-merge moves per sweep :func:`fit_map` uses when given ``split_merge=None``:
    :data:`DEFAULT_SPLIT_MERGE` for the ITM with the exact network model, otherwise 0."""
    return DEFAULT_SPLIT_MERGE if model == "itm" and edge_model == "exact" else 0


def fit_map(sensor: Sensor, observations: Any, model: str = "itm", iterations: int = 5000, seed: int = 0,
            truth: Sequence[int] | None = None,
            g: float = 0.5, alpha: float = 5.0, edge_model: str = "exact", capacity: int | None = None,
            warmup: int = 0, progress: bool = False, prepared: bool = False, chains: int = 1,
            split_merge: int | None = None, blocked: int = 0, block_length: int = 8, allocation: str = "sequential",
            pair_temperature: float | None = DEFAULT_PAIR_TEMPERATURE,
            thesis_update: str = "gibbs") -> tuple[MapSummary, torch.Tensor, MapGibbsKernel]:
    """Run the ITM (``model="itm"``) or PTM (``"ptm"``) Gibbs kernel under ``pyro.infer.MCMC``
    for ``iterations`` recorded sweeps and summarise. Returns ``(summary, samples, kernel)``.

    With ``chains > 1``, chain ``c`` runs with seed ``seed + c`` from its own random start; the
    summary pools every chain's samples (``samples`` is ``(chains * iterations, T)``, chain by
    chain; ``kernel`` is the last chain's), and ``summary.extra`` holds ``chains`` and the split
    R-hat and effective sample size of the log joint and the number of places
    (:func:`chain_diagnostics`; with one chain, its two halves). ``split_merge`` adds that many
    split-merge moves (:func:`ignota.inference.map_gibbs.split_merge`) to every sweep (default
    None: :func:`default_split_merge`, 40 for the ITM with the exact network, 0 otherwise), ``blocked``
    that many blocked sweeps (:func:`ignota.inference.map_gibbs.blocked_sweep`, runs of
    ``block_length`` observations); ``allocation`` and ``pair_temperature`` are the split-merge
    moves' (:class:`ignota.inference.map_gibbs.MapGibbsKernel`), ``thesis_update`` the ITM's
    update under ``edge_model="thesis"`` (``"gibbs"`` or ``"metropolis"``)."""
    if model not in ("itm", "ptm"):
        raise ValueError(f"fit_map: model must be 'itm' or 'ptm', got {model!r}")
    if iterations < 1:
        raise ValueError(f"fit_map: iterations must be positive, got {iterations}")
    if chains < 1:
        raise ValueError(f"fit_map: chains must be positive, got {chains}")
    split_merge = default_split_merge(model, edge_model) if split_merge is None else int(split_merge)
    data = observations if prepared else sensor.prepare(observations)
    all_samples, ll, lj, places = [], [], [], []
    start = time.perf_counter()
    kernel: MapGibbsKernel
    for c in range(int(chains)):
        kernel = chain_kernel(sensor, data, model, seed + c, g=g, alpha=alpha, edge_model=edge_model,
                              capacity=capacity, split_merge=split_merge, blocked=blocked, block_length=block_length,
                              allocation=allocation, pair_temperature=pair_temperature, thesis_update=thesis_update)
        all_samples.append(run_mcmc(kernel, iterations, warmup_steps=warmup, progress=progress))
        ll.append(list(kernel.history["log_likelihood"]))
        lj.append(list(kernel.history["log_joint"]))
        places.append(list(kernel.history["num_places"]))
    seconds = time.perf_counter() - start
    samples = torch.cat(all_samples, 0)
    name = f"itm-{edge_model}" if model == "itm" else "ptm"
    summary = summarise_samples(samples, sum(ll, []), sum(lj, []), kernel.data.prior, truth, name, seconds)
    r_hat, ess = chain_diagnostics({"log_joint": lj, "num_places": places})
    summary.extra.update(chains=int(chains), r_hat=r_hat, effective_samples=ess)
    return summary, samples, kernel
