"""Save and load what policy search returns, losslessly and without pickle (the format is
:mod:`ignota.models.serialize`'s ``.npz`` with a JSON manifest).

- an FSC population (thesis 5.3.1): :func:`save_population` / :func:`load_population` (kind
  ``fsc-population``);
- a population annealing run: :func:`save_annealing_result` / :func:`load_annealing_result`
  (``annealing-result``).

A population keeps its padded weights in their dtype, the sizes, the shared ``tau`` and the
initial states; an annealing result also keeps the estimated returns, the per-iteration
history, the counters and the :class:`~ignota.policies.annealing.AnnealingConfig`. (A single
controller has its own JSON format, :func:`ignota.policies.policy_files.write_fsc`, and pomdp-solve's
``.pg``.) Tensors come back on the CPU.
"""

from __future__ import annotations

import os
from pathlib import Path

from ignota.models.serialize import load_tree, save_tree

from .annealing import AnnealingConfig, AnnealingResult
from .fsc import FSCPopulation

__all__ = ["save_population", "load_population", "save_annealing_result", "load_annealing_result"]

_TYPES = {"FSCPopulation": FSCPopulation, "AnnealingResult": AnnealingResult, "AnnealingConfig": AnnealingConfig}


def _loaded(obj, cls, path):
    if not isinstance(obj, cls):
        raise ValueError(f"{path}: holds a {type(obj).__name__}, expected a {cls.__name__}")
    return obj


def save_population(population: FSCPopulation, path: str | os.PathLike) -> Path:
    """Write an :class:`~ignota.policies.fsc.FSCPopulation` to ``path`` (``.npz``)."""
    if not isinstance(population, FSCPopulation):
        raise TypeError(f"save_population takes an FSCPopulation, got {type(population).__name__}")
    return save_tree(path, population, "fsc-population", {"FSCPopulation": FSCPopulation})


def load_population(path: str | os.PathLike) -> FSCPopulation:
    """Read what :func:`save_population` wrote."""
    return _loaded(load_tree(path, "fsc-population", {"FSCPopulation": FSCPopulation}), FSCPopulation, path)


def save_annealing_result(result: AnnealingResult, path: str | os.PathLike) -> Path:
    """Write an :class:`~ignota.policies.annealing.AnnealingResult` (every field) to ``path``."""
    if not isinstance(result, AnnealingResult):
        raise TypeError(f"save_annealing_result takes an AnnealingResult, got {type(result).__name__}")
    return save_tree(path, result, "annealing-result", _TYPES)


def load_annealing_result(path: str | os.PathLike) -> AnnealingResult:
    """Read what :func:`save_annealing_result` wrote."""
    return _loaded(load_tree(path, "annealing-result", _TYPES), AnnealingResult, path)
