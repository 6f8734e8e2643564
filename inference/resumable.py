"""VBEM and Baum-Welch that checkpoint after every iteration and resume from the checkpoint.

:func:`resumable_vbem` and :func:`resumable_baum_welch` run :func:`~ignota.inference.vbem.vbem`
and :func:`~ignota.inference.baum_welch.baum_welch` one iteration at a time (``init`` = the last
iteration's posterior or point model; the random start is drawn from ``generator`` on the first
iteration only, as the uninterrupted learners draw it) and keep the convergence monitor over
the whole run. After each iteration the whole result and the bound's history are written to
``checkpoint`` (atomically; the pickle-free ``.npz`` of :mod:`ignota.models.serialize`). Started
again with the same data and settings, a run continues from its last iteration, and ends with the
trace, posterior (or point model), counts and reward function that one uninterrupted call of
``vbem``/``baum_welch`` with the same arguments returns. A rerun with a larger ``iterations``
continues a run that stopped at its limit. One random start only (``restarts`` 1); each
iteration costs one extra E-step (the learners' closing E-step).
"""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path
from typing import Callable

import torch

from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch, FixedParts, POMDPParameters
from ignota.models.serialize import encode, load_tree, save_tree

from .baum_welch import EMResult, baum_welch
from .estep import ConvergenceMonitor
from .io import _TABLES
from .vbem import VBEMResult, vbem

__all__ = ["resumable_vbem", "resumable_baum_welch", "data_fingerprint"]


def data_fingerprint(*objects: object) -> str:
    """A SHA-256 of episodes, priors, known rows and masks (tensors by dtype, shape and bytes)."""
    h = hashlib.sha256()
    arrays: list = []
    tree = encode([_plain(o) for o in objects], arrays, _TABLES)
    h.update(repr(tree).encode())
    for a in arrays:
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _plain(obj):
    if isinstance(obj, EpisodeBatch):
        return {k: getattr(obj, k) for k in ("observations", "actions", "lengths", "rewards")}
    return obj


def _run(checkpoint, kind: str, types: dict, settings: dict, iterations: int, step, tolerance: float,
         round_off: float, what: str, progress):
    """The shared loop: ``step(previous_result or None) -> result`` runs one iteration."""
    if iterations < 1:
        raise ValueError(f"iterations must be at least 1, got {iterations}")
    path = Path(checkpoint)
    start = time.perf_counter()
    result, history = None, []
    if path.exists():
        state = load_tree(path, kind, types)
        if not isinstance(state, dict) or state.get("settings") != settings:
            raise ValueError(f"{path}: a checkpoint of other data or settings; remove it or give another file")
        result, history = state["result"], list(state["history"])
    monitor = ConvergenceMonitor(tolerance, round_off, what=what)
    for value in history:
        monitor.report(value)
    while len(monitor.history) < iterations and not monitor.converged:
        result = step(result)
        monitor.report(result.trace[0])
        if progress is not None:
            progress(len(monitor.history) - 1, monitor.history[-1])
        save_tree(path, {"settings": settings, "result": result, "history": list(monitor.history)}, kind, types)
    result.trace = list(monitor.history)
    result.iterations = len(monitor.history)
    result.converged = monitor.converged
    result.seconds = time.perf_counter() - start
    return result


def resumable_vbem(batch: EpisodeBatch, prior: DirichletPrior, checkpoint: str | os.PathLike, *, generator: torch.Generator | None = None,
                   iterations: int = 100, tolerance: float = 1e-6, fixed: FixedParts | None = None,
                   known: POMDPParameters | None = None, rewards: str | None = None,
                   monitor_round_off: float = 1e-9, progress: Callable | None = None, settings: dict | None = None) -> VBEMResult:
    """:func:`~ignota.inference.vbem.vbem` (one random start), checkpointed to ``checkpoint``
    after every iteration and resumed from it. ``settings`` (e.g. the seed) is stored with the
    data's fingerprint; a checkpoint made with other data, prior, known rows, masks, tolerance,
    reward treatment or settings is refused (``ValueError``)."""
    keyed = {"data": data_fingerprint(batch, prior, known, fixed), "tolerance": float(tolerance), "rewards": rewards,
             "round_off": float(monitor_round_off), "extra": settings or {}}

    def step(previous: VBEMResult | None) -> VBEMResult:
        init = None if previous is None else previous.posterior
        return vbem(batch, prior, init=init, generator=generator if init is None else None, iterations=1,
                    tolerance=tolerance, fixed=fixed, known=known, rewards=rewards, monitor_round_off=monitor_round_off)

    return _run(checkpoint, "vbem-checkpoint", {**_TABLES, "VBEMResult": VBEMResult}, keyed, iterations, step,
                tolerance, monitor_round_off, "lower bound F", progress)


def resumable_baum_welch(batch: EpisodeBatch, num_states: int, checkpoint: str | os.PathLike, *,
                         generator: torch.Generator | None = None, iterations: int = 100, tolerance: float = 1e-6,
                         prior_count: float = 0.0, tied: bool = True, fixed: FixedParts | None = None,
                         known: POMDPParameters | None = None, rewards: str | None = None,
                         monitor_round_off: float = 1e-9, progress: Callable | None = None,
                         settings: dict | None = None) -> EMResult:
    """:func:`~ignota.inference.baum_welch.baum_welch` (one random start), checkpointed and
    resumed as :func:`resumable_vbem`."""
    keyed = {"data": data_fingerprint(batch, known, fixed), "states": int(num_states), "tolerance": float(tolerance),
             "prior_count": float(prior_count), "tied": bool(tied), "rewards": rewards,
             "round_off": float(monitor_round_off), "extra": settings or {}}

    def step(previous: EMResult | None) -> EMResult:
        init = None if previous is None else previous.params
        return baum_welch(batch, num_states, init=init, generator=generator if init is None else None, iterations=1,
                          tolerance=tolerance, prior_count=prior_count, tied=tied, fixed=fixed, known=known,
                          rewards=rewards, monitor_round_off=monitor_round_off)

    return _run(checkpoint, "em-checkpoint", {**_TABLES, "EMResult": EMResult}, keyed, iterations, step,
                tolerance, monitor_round_off, "log-likelihood", progress)
