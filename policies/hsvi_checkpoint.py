"""HSVI that checkpoints every few trials and resumes from its checkpoint.

:func:`resumable_hsvi` runs an :class:`~ignota.policies.hsvi.HSVI` solver in chunks of ``every``
trials and writes its whole state (:func:`hsvi_state`: the lower-bound vectors and their actions, the
sawtooth's points with their cached inverses, masks and value offsets, the fast informed bound and
corner values, the visited beliefs, the pruning sizes, the trial count, the trace and the seconds)
to ``checkpoint`` after each chunk and at the end, atomically (the pickle-free ``.npz`` of
:mod:`ignota.models.serialize`). HSVI keeps no random state: a trial is a function of the bounds,
the visited beliefs and the trial count (ties go to the first index, numpy's and torch's ``argmax``
on CPU), so a run that stops and is started again with the same model and settings continues to
the bounds an uninterrupted run with the same trial budget reaches, bit for bit. (Splitting
:meth:`HSVI.run` into chunks changes nothing: each call starts from the bounds the last one ended
with.) The wall-clock limit is the one thing that is not reproducible: use ``max_trials``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ignota.models.pomdp import TabularPOMDP
from ignota.models.serialize import load_tree, save_tree

from .exact_checkpoint import model_fingerprint
from .hsvi import HSVI, HSVIResult

__all__ = ["resumable_hsvi", "hsvi_state", "load_hsvi_state"]

_KIND = "hsvi-checkpoint"
_SAWTOOTH = ("_points", "_delta", "_support", "_ids")  # row-major (size, ...)
_SAWTOOTH_T = ("_inv", "_mask")  # state-major (S, size)
_SAWTOOTH_LISTS = ("_list_index", "_list_inverse", "_list_value")  # (entries,): a sawtooth without dense arrays


def _sparse_state(solver: HSVI) -> dict[str, Any]:
    """The visited beliefs and the sawtooth of a solver with sparse beliefs, as sparse rows."""
    up = solver.upper
    n, used = up.size, up._list_used
    visited = solver._visited_sparse[: solver._n_visited]
    pointer = np.zeros(len(visited) + 1, np.int64)
    pointer[1:] = np.cumsum([b[0].shape[0] for b in visited])
    state = {"sparse_beliefs": True, "visited": np.zeros((0, solver._shape[2])), "visited_pointer": pointer,
             "visited_states": np.concatenate([b[0] for b in visited] or [np.zeros(0, np.int64)]),
             "visited_values": np.concatenate([b[1] for b in visited] or [np.zeros(0)]),
             "upper_delta": up._delta[:n].copy(), "upper_ids": up._ids[:n].copy(),
             "upper_list_length": up._list_length[:n].copy()}
    for name in _SAWTOOTH_LISTS:
        state["upper" + name] = getattr(up, name)[:used].copy()
    return state


def _load_sparse_state(solver: HSVI, state: dict[str, Any]) -> None:
    pointer = np.asarray(state["visited_pointer"]).astype(np.int64)
    states, values = np.asarray(state["visited_states"]).astype(np.int64), np.asarray(state["visited_values"])
    solver._visited_sparse = [(states[pointer[i]:pointer[i + 1]].copy(), values[pointer[i]:pointer[i + 1]].copy())
                              for i in range(pointer.shape[0] - 1)]
    solver._n_visited = len(solver._visited_sparse)
    up = solver.upper
    n = int(state["upper_size"])
    length = np.asarray(state["upper_list_length"]).astype(np.int64).reshape(-1)
    up._list_length = np.concatenate([length, np.zeros(max(1, n), np.int64)])
    up._list_start = np.concatenate([np.cumsum(length) - length, np.zeros(max(1, n), np.int64)])
    up._delta = np.concatenate([np.asarray(state["upper_delta"]).reshape(-1), np.zeros(max(1, n))])
    up._ids = np.concatenate([np.asarray(state["upper_ids"]).astype(np.int64).reshape(-1), np.zeros(max(1, n), np.int64)])
    for name in _SAWTOOTH_LISTS:
        t = np.asarray(state["upper" + name]).reshape(-1)
        setattr(up, name, np.concatenate([t.astype(np.int64) if name == "_list_index" else t, np.zeros(max(1, t.shape[0]), t.dtype if name != "_list_index" else np.int64)]))
    up._list_used = int(length.sum())
    up.size = up._listed = n


def hsvi_state(solver: HSVI) -> dict[str, Any]:
    """Everything :meth:`HSVI.run` reads or changes, as numpy arrays and plain numbers (copies of
    the used part of each buffer)."""
    up = solver.upper
    n = up.size
    state: dict[str, Any] = {
        "vectors": solver._vec[: solver._n_vec].copy(), "actions": solver._act[: solver._n_vec].copy(),
        "visited": solver._visited[: solver._n_visited].copy(), "pruned_sizes": list(solver._pruned_sizes),
        "fib": solver._fib.copy(), "corners": up._c.copy(), "upper_size": n, "upper_next_id": int(up.next_id),
        "trials": int(solver.trials), "seconds": float(solver.seconds), "trace": [dict(t) for t in solver.trace],
    }
    if solver.sparse_beliefs:
        return {**state, **_sparse_state(solver)}
    for name in _SAWTOOTH:
        state["upper" + name] = getattr(up, name)[:n].copy()
    for name in _SAWTOOTH_T:
        state["upper" + name] = getattr(up, name)[:, :n].copy()
    return state


def load_hsvi_state(solver: HSVI, state: dict[str, Any]) -> None:
    """Put ``state`` (from :func:`hsvi_state`, possibly through a file) into ``solver``, a fresh
    :class:`HSVI` of the same model and settings."""
    vec, act = np.asarray(state["vectors"]), np.asarray(state["actions"]).astype(np.int64)
    if vec.ndim != 2 or vec.shape[1] != solver._shape[2] or act.shape != (vec.shape[0],):
        raise ValueError(f"an HSVI state of {vec.shape[-1]} states does not fit a model of {solver._shape[2]}")
    solver._vec, solver._act, solver._n_vec = vec.copy(), act.copy(), vec.shape[0]
    solver._set_vectors_t()
    if bool(state.get("sparse_beliefs", False)) != solver.sparse_beliefs:
        raise ValueError("an HSVI state with sparse beliefs does not fit a solver with dense ones, or the reverse "
                         "(HSVI's sparse_beliefs)")
    visited = np.asarray(state["visited"]).reshape(-1, solver._shape[2])
    solver._visited = np.zeros((max(1024, visited.shape[0]) if not solver.sparse_beliefs else 0, solver._shape[2]),
                               solver._b0.dtype)
    solver._visited[: visited.shape[0]] = visited
    solver._n_visited = visited.shape[0]
    solver._pruned_sizes = tuple(int(x) for x in state["pruned_sizes"])
    solver._fib = np.asarray(state["fib"]).copy()
    solver.fib = torch.from_numpy(solver._fib.copy()).to(solver._device)
    up = solver.upper
    up._c = np.asarray(state["corners"]).copy()
    up.corners = torch.from_numpy(up._c.copy()).to(solver._device)
    n = int(state["upper_size"])
    solver.trials = int(state["trials"])
    solver.seconds = float(state["seconds"])
    solver.trace = [dict(t) for t in state["trace"]]
    if solver.sparse_beliefs:
        up.next_id = int(state["upper_next_id"])
        _load_sparse_state(solver, state)
        return
    if "upper_ids" not in state:  # a checkpoint from before point ids: number the points in order
        state = {**state, "upper_ids": np.arange(n, dtype=np.int64), "upper_next_id": n}
    for name in _SAWTOOTH:
        setattr(up, name, np.asarray(state["upper" + name]).copy())
    up._ids = up._ids.astype(np.int64)
    up.next_id = int(state["upper_next_id"])
    for name in _SAWTOOTH_T:
        setattr(up, name, np.ascontiguousarray(state["upper" + name]))
    if n == 0:  # empty buffers: give them room to grow (SawtoothUpperBound.add doubles them)
        s = solver._shape[2]
        up._points, up._delta, up._support = np.zeros((1, s)), np.zeros(1), np.zeros((1, s))
        up._ids = np.zeros(1, np.int64)
        up._inv, up._mask = np.zeros((s, 1)), np.zeros((s, 1))
    up.size = n
    solver.trials = int(state["trials"])
    solver.seconds = float(state["seconds"])
    solver.trace = [dict(t) for t in state["trace"]]


def resumable_hsvi(pomdp: TabularPOMDP, checkpoint: str | os.PathLike, *, gap: float = 0.01,
                   time_limit: float | None = None, max_trials: int | None = None, every: int = 10,
                   progress: bool = False, log_every: float = 1.0, **options: Any) -> HSVIResult:
    """HSVI as :func:`~ignota.policies.hsvi.hsvi` (same arguments; ``options`` go to :class:`HSVI`),
    checkpointed to ``checkpoint`` every ``every`` trials and at the end, and resumed from it when it
    exists. ``max_trials`` is the total over all runs (the trial counter continues); ``time_limit``
    counts this call only. Raises ``ValueError`` when the checkpoint belongs to another model or
    other settings (``gap`` and the :class:`HSVI` options)."""
    if every < 1:
        raise ValueError(f"every must be positive, got {every}")
    path = Path(checkpoint)
    solver_options = {"zeta": 0.5, "max_depth": None, "prune_every": 50, "sweeps": True, **options}
    settings = {"model": model_fingerprint(pomdp), "gap": float(gap),
                "zeta": float(solver_options["zeta"]), "max_depth": None if solver_options["max_depth"] is None else int(solver_options["max_depth"]),
                "prune_every": int(solver_options["prune_every"]), "sweeps": bool(solver_options["sweeps"])}
    start = time.perf_counter()
    state = None
    if path.exists():
        tree = load_tree(path, _KIND)
        if not isinstance(tree, dict) or tree.get("settings") != settings:
            raise ValueError(f"{path}: a checkpoint of another model or other settings (gap, zeta, max depth, "
                             f"pruning); remove it or give another file")
        state = tree["state"]
    # as hsvi(): the fast informed bound gets at most a tenth of the limit (a resumed run loads its own)
    fib_deadline = None if time_limit is None or state is not None else start + time_limit / 10
    mdp_deadline = None if fib_deadline is None else start + time_limit / 3
    solver = HSVI(pomdp, deadline=fib_deadline, mdp_deadline=mdp_deadline, **solver_options)
    if state is not None:
        load_hsvi_state(solver, state)
    else:
        solver.seconds = time.perf_counter() - start
    deadline = None if time_limit is None else start + time_limit
    while True:
        target = solver.trials + every if max_trials is None else min(max_trials, solver.trials + every)
        left = None if deadline is None else max(deadline - time.perf_counter(), 1e-9)
        result = solver.run(gap=gap, time_limit=left, max_trials=target, progress=progress, log_every=log_every)
        save_tree(path, {"settings": settings, "state": hsvi_state(solver)}, _KIND)
        if result.converged or (max_trials is not None and solver.trials >= max_trials):
            break
        if deadline is not None and time.perf_counter() >= deadline:
            break
    return result
