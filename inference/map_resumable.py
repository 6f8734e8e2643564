"""Topological-map sampling that checkpoints every few sweeps and resumes from its checkpoint.

:func:`resumable_fit_map` is :func:`~ignota.inference.map_summary.fit_map` with a checkpoint: it
drives the same Gibbs kernels (:class:`~ignota.inference.gibbs_itm.ITMGibbs`,
:class:`~ignota.inference.gibbs_ptm.PTMGibbs`) the way ``pyro.infer.MCMC`` drives them
(``setup``, ``initial_params``, then ``sample`` once per sweep, warmup sweeps discarded) and
every ``every`` sweeps writes the sampler state, the kernel generator's state, the traces and
the samples so far to ``checkpoint`` (atomically; :mod:`ignota.models.serialize`'s ``.npz``). Run
again with the same arguments it continues from the last checkpoint and returns the summary and
samples of one uninterrupted ``fit_map`` call (the kernel's randomness is its own generator, which
the checkpoint restores).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import torch

from ignota.models.serialize import load_tree, save_tree

from .map_gibbs import MapGibbsKernel, MapState
from .map_summary import (DEFAULT_PAIR_TEMPERATURE, MapSummary, chain_diagnostics, chain_kernel, default_split_merge,
                          summarise_samples)

__all__ = ["resumable_fit_map"]

_KIND = "map-checkpoint"
_TYPES = {"MapState": MapState}


def resumable_fit_map(sensor: Any, observations: Any, checkpoint: str | os.PathLike, *, model: str = "itm",
                      iterations: int = 5000, seed: int = 0, truth: Any = None, g: float = 0.5, alpha: float = 5.0,
                      edge_model: str = "exact", capacity: int | None = None, warmup: int = 0, prepared: bool = False,
                      chains: int = 1, split_merge: int | None = None, every: int = 100,
                      settings: dict | None = None, blocked: int = 0,
                      block_length: int = 8, allocation: str = "sequential",
                      pair_temperature: float | None = DEFAULT_PAIR_TEMPERATURE,
                      thesis_update: str = "gibbs") -> tuple[MapSummary, torch.Tensor, MapGibbsKernel]:
    """:func:`~ignota.inference.map_summary.fit_map` (same arguments and returns), checkpointed to
    ``checkpoint`` every ``every`` sweeps and resumed from it. ``settings`` names the data (e.g.
    the data set and its options); a checkpoint of other data or arguments is refused
    (``ValueError``)."""
    if model not in ("itm", "ptm"):
        raise ValueError(f"fit_map: model must be 'itm' or 'ptm', got {model!r}")
    if iterations < 1 or chains < 1 or every < 1:
        raise ValueError(f"iterations, chains and every must be positive, got {iterations}, {chains}, {every}")
    split_merge = default_split_merge(model, edge_model) if split_merge is None else int(split_merge)
    keyed = {"model": model, "iterations": int(iterations), "seed": int(seed), "g": float(g), "alpha": float(alpha),
             "edge_model": edge_model, "capacity": capacity, "warmup": int(warmup), "chains": int(chains),
             "split_merge": int(split_merge), "extra": settings or {}}
    if blocked:  # keyed only when used, so that checkpoints written before the blocked move still resume
        keyed.update(blocked=int(blocked), block_length=int(block_length))
    # the same for the split-merge allocation, the similar pairs and the urn's update
    if split_merge and allocation != "random":
        keyed.update(allocation=allocation)
    if split_merge and pair_temperature is not None:
        keyed.update(pair_temperature=float(pair_temperature))
    if thesis_update != "gibbs":
        keyed.update(thesis_update=thesis_update)
    path = Path(checkpoint)
    done: list[dict] = []
    current = None
    if path.exists():
        state = load_tree(path, _KIND, _TYPES)
        if not isinstance(state, dict) or state.get("settings") != keyed:
            raise ValueError(f"{path}: a checkpoint of other data or arguments; remove it or give another file")
        done, current = list(state["done"]), state["current"]
    data = observations if prepared else sensor.prepare(observations)
    start = time.perf_counter()
    kernel = None
    for c in range(int(chains)):
        kernel = chain_kernel(sensor, data, model, seed + c, g=g, alpha=alpha, edge_model=edge_model,
                              capacity=capacity, split_merge=split_merge, blocked=blocked, block_length=block_length,
                              allocation=allocation, pair_temperature=pair_temperature, thesis_update=thesis_update)
        if c < len(done):
            continue
        kernel.setup(warmup)
        params = kernel.initial_params
        sweep, samples = 0, []
        if current is not None and current["chain"] == c:
            kernel.state = current["state"]
            kernel.generator.set_state(current["generator"])
            kernel.history = {k: list(v) for k, v in current["history"].items()}
            params = kernel._params()
            sweep, samples = current["sweep"], list(current["samples"])
        while sweep < warmup + iterations:
            params = kernel.sample(params)
            sweep += 1
            if sweep > warmup:
                samples.append(params["assignment"].long())
            if sweep % every == 0 or sweep == warmup + iterations:
                finished = sweep == warmup + iterations
                chain = {"samples": torch.stack(samples) if samples else torch.zeros(0, dtype=torch.long),
                         "history": kernel.history}
                save_tree(path, {"settings": keyed, "done": done + [chain] if finished else done,
                                 "current": None if finished else {
                                     "chain": c, "sweep": sweep, "state": kernel.state,
                                     "generator": kernel.generator.get_state(), "history": kernel.history,
                                     "samples": chain["samples"]}}, _KIND, _TYPES)
        done.append({"samples": torch.stack(samples), "history": kernel.history})
        current = None
    seconds = time.perf_counter() - start
    samples = torch.cat([d["samples"] for d in done], 0)
    name = f"itm-{edge_model}" if model == "itm" else "ptm"
    ll = [list(d["history"]["log_likelihood"]) for d in done]
    lj = [list(d["history"]["log_joint"]) for d in done]
    places = [list(d["history"]["num_places"]) for d in done]
    summary = summarise_samples(samples, sum(ll, []), sum(lj, []), kernel.data.prior, truth, name, seconds)
    r_hat, ess = chain_diagnostics({"log_joint": lj, "num_places": places})
    summary.extra.update(chains=int(chains), r_hat=r_hat, effective_samples=ess)
    return summary, samples, kernel
