"""Save and load what the learners return, losslessly and without pickle (the format is
:mod:`ignota.models.serialize`'s ``.npz`` with a JSON manifest).

- VBEM (thesis 6.3.3): :func:`save_vbem` / :func:`load_vbem` (kind ``vbem-result``);
- Baum-Welch (6.3.2): :func:`save_em` / :func:`load_em` (``em-result``);
- a Dirichlet prior or posterior: :func:`save_dirichlet` / :func:`load_dirichlet` (``dirichlet``);
- point parameters: :func:`save_parameters` / :func:`load_parameters` (``pomdp-parameters``);
- BAPOMDP hyperbeliefs: :func:`save_hyperbelief` / :func:`load_hyperbelief` (``hyperbelief``);
- topological map samples: :func:`save_map_samples` / :func:`load_map_samples` (``map-samples``).

Every field of the result is kept: for VBEM the full posterior q(theta) (every Dirichlet table,
including the first-observation row ``initial_observation`` and the reward table when there is
one), the prior, the bound trace, the last expected counts, the learned reward function
``R[a, s]`` and the reward symbols' values, the known rows and the fixed-row masks; for
Baum-Welch the point model (with its first-observation row), trace, counts, reward function and
the restarts' log-likelihoods. ``load_vbem(save_vbem(r, p))`` equals ``r`` field by field
(:func:`ignota.models.serialize.tree_equal`). Tensors come back on the CPU.
"""

from __future__ import annotations

import os
from pathlib import Path

from torch import Tensor

from ignota.models.bayes_pomdp import DirichletPrior, ExpectedCounts, FixedParts, POMDPParameters
from ignota.models.serialize import load_tree, save_tree

from .bapomdp import HyperBelief
from .baum_welch import EMResult
from .map_summary import MapSummary
from .vbem import VBEMResult

__all__ = ["save_vbem", "load_vbem", "save_em", "load_em", "save_dirichlet", "load_dirichlet", "save_parameters",
           "load_parameters", "save_hyperbelief", "load_hyperbelief", "save_map_samples", "load_map_samples"]

_TABLES = {"DirichletPrior": DirichletPrior, "POMDPParameters": POMDPParameters, "ExpectedCounts": ExpectedCounts,
           "FixedParts": FixedParts}


def _check(obj, cls, what: str) -> None:
    if not isinstance(obj, cls):
        raise TypeError(f"{what} takes a {cls.__name__}, got {type(obj).__name__}")


def _loaded(obj, cls, path):
    if not isinstance(obj, cls):
        raise ValueError(f"{path}: holds a {type(obj).__name__}, expected a {cls.__name__}")
    return obj


def save_vbem(result: VBEMResult, path: str | os.PathLike) -> Path:
    """Write a :class:`~ignota.inference.vbem.VBEMResult` (every field) to ``path`` (``.npz``)."""
    _check(result, VBEMResult, "save_vbem")
    return save_tree(path, result, "vbem-result", {**_TABLES, "VBEMResult": VBEMResult})


def load_vbem(path: str | os.PathLike) -> VBEMResult:
    """Read what :func:`save_vbem` wrote."""
    return _loaded(load_tree(path, "vbem-result", {**_TABLES, "VBEMResult": VBEMResult}), VBEMResult, path)


def save_em(result: EMResult, path: str | os.PathLike) -> Path:
    """Write a Baum-Welch :class:`~ignota.inference.baum_welch.EMResult` (every field) to ``path``."""
    _check(result, EMResult, "save_em")
    return save_tree(path, result, "em-result", {**_TABLES, "EMResult": EMResult})


def load_em(path: str | os.PathLike) -> EMResult:
    """Read what :func:`save_em` wrote."""
    return _loaded(load_tree(path, "em-result", {**_TABLES, "EMResult": EMResult}), EMResult, path)


def save_dirichlet(posterior: DirichletPrior, path: str | os.PathLike) -> Path:
    """Write Dirichlet concentrations (a prior or a posterior, every table) to ``path``."""
    _check(posterior, DirichletPrior, "save_dirichlet")
    return save_tree(path, posterior, "dirichlet", _TABLES)


def load_dirichlet(path: str | os.PathLike) -> DirichletPrior:
    """Read what :func:`save_dirichlet` wrote."""
    return _loaded(load_tree(path, "dirichlet", _TABLES), DirichletPrior, path)


def save_parameters(params: POMDPParameters, path: str | os.PathLike) -> Path:
    """Write point parameters (with the first-observation row and reward table, when present)."""
    _check(params, POMDPParameters, "save_parameters")
    return save_tree(path, params, "pomdp-parameters", _TABLES)


def load_parameters(path: str | os.PathLike) -> POMDPParameters:
    """Read what :func:`save_parameters` wrote."""
    return _loaded(load_tree(path, "pomdp-parameters", _TABLES), POMDPParameters, path)


def save_hyperbelief(belief: HyperBelief, path: str | os.PathLike) -> Path:
    """Write a BAPOMDP :class:`~ignota.inference.bapomdp.HyperBelief` (weights, states, counts)."""
    _check(belief, HyperBelief, "save_hyperbelief")
    return save_tree(path, belief, "hyperbelief", {"HyperBelief": HyperBelief})


def load_hyperbelief(path: str | os.PathLike) -> HyperBelief:
    """Read what :func:`save_hyperbelief` wrote."""
    return _loaded(load_tree(path, "hyperbelief", {"HyperBelief": HyperBelief}), HyperBelief, path)


def save_map_samples(path: str | os.PathLike, samples: Tensor, summary: MapSummary | None = None) -> Path:
    """Write topological map samples (``samples``: shape ``(N, T)``, the place of each of ``T``
    observations in each of ``N`` sweeps, as :func:`~ignota.inference.map_summary.fit_map`
    returns them) and, optionally, their :class:`MapSummary` (with its traces)."""
    if not isinstance(samples, Tensor) or samples.dim() != 2:
        raise ValueError(f"save_map_samples: samples must be a tensor of shape (N, T), got "
                         f"{getattr(samples, 'shape', type(samples).__name__)}")
    if summary is not None:
        _check(summary, MapSummary, "save_map_samples")
    return save_tree(path, {"samples": samples, "summary": summary}, "map-samples", {"MapSummary": MapSummary})


def load_map_samples(path: str | os.PathLike) -> tuple[Tensor, MapSummary | None]:
    """Read what :func:`save_map_samples` wrote: ``(samples, summary)``."""
    tree = load_tree(path, "map-samples", {"MapSummary": MapSummary})
    if not isinstance(tree, dict) or not isinstance(tree.get("samples"), Tensor):
        raise ValueError(f"{path}: malformed map-samples file")
    return tree["samples"], tree.get("summary")
