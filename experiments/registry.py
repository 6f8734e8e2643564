"""The registry of thesis experiments, and the unit of work the runner schedules.

An experiment is split into independent :class:`Unit` s (one seed of one configuration, say),
each a call of a top-level, picklable function with JSON-ready keyword arguments returning a
JSON-ready dict. The runner (:mod:`ignota.experiments.runner`) stores each unit's result as it
finishes (atomically), skips finished units on a restart, runs units on a local process pool or
on Ray, and then calls the experiment's ``summarise`` to build its tables, figures and report
section beside the thesis' own numbers.

To add an experiment, define it in ``experiments/<module>.py``, call :func:`register` at import
time, and add the module's name to :data:`EXPERIMENT_MODULES`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

SCALES = ("quick", "paper")

#: Modules that define and register experiments (imported lazily by :func:`experiments`).
EXPERIMENT_MODULES: list[str] = ["bayesian_pomdp", "policy_search", "topological_maps", "planning"]


@dataclass(frozen=True)
class Unit:
    """One independent run: ``fn(**kwargs)`` returns a JSON-ready dict.

    ``key`` is unique within its experiment and safe as a file name (letters, digits, ``-_=.``)."""

    key: str
    fn: Callable[..., dict]
    kwargs: dict = field(default_factory=dict)


@dataclass
class Section:
    """What an experiment contributes to the report: markdown (tables beside the thesis'
    numbers, saying where we agree and differ), JSON-ready data, and figure paths (PNG)."""

    markdown: str
    data: dict = field(default_factory=dict)
    figures: list[Path] = field(default_factory=list)
    summary_rows: list[dict] = field(default_factory=list)
    """Rows for the report's summary table: {"experiment", "quantity", "ours", "thesis", "agrees"}."""


@dataclass(frozen=True)
class Experiment:
    """A thesis table or figure.

    Parameters
    ----------
    name : the command-line name, e.g. ``"table-5.3"``
    chapter : ``"ch2"``, ``"ch5"``, ``"ch6"`` or ``"ch7"``
    title : one line
    units : ``scale -> list[Unit]``
    summarise : ``(scale, results, out_dir) -> Section`` with ``results`` mapping unit key to
        that unit's dict; figures are written under ``out_dir``.
    estimated_seconds : ``scale -> float``, a rough cost for the time-left estimate
    revision : int, bumped by a change that alters this experiment's results, so that results
        stored by an earlier revision are recomputed rather than reused (the runner's store keys
        on the arguments, the ignota version and this)
    """

    name: str
    chapter: str
    title: str
    units: Callable[[str], list[Unit]]
    summarise: Callable[[str, dict[str, dict], Path], Section]
    estimated_seconds: Callable[[str], float] = lambda scale: 1.0
    revision: int = 0


_REGISTRY: dict[str, Experiment] = {}


def register(experiment: Experiment) -> Experiment:
    if experiment.chapter not in ("ch2", "ch5", "ch6", "ch7"):
        raise ValueError(f"experiment {experiment.name!r}: unknown chapter {experiment.chapter!r}")
    _REGISTRY[experiment.name] = experiment
    return experiment


def experiments() -> dict[str, Experiment]:
    """All registered experiments, in chapter order."""
    for module in EXPERIMENT_MODULES:
        importlib.import_module(f"ignota.experiments.{module}")
    return dict(sorted(_REGISTRY.items(), key=lambda kv: (kv[1].chapter, kv[0])))


def select(target: str) -> list[Experiment]:
    """``all``, a chapter (``ch5``) or an experiment's name; ``ValueError`` otherwise."""
    known = experiments()
    if target == "all":
        return list(known.values())
    if target in ("ch2", "ch5", "ch6", "ch7"):
        return [e for e in known.values() if e.chapter == target]
    if target in known:
        return [known[target]]
    raise ValueError(
        f"unknown experiment {target!r}; expected all, ch2, ch5, ch6, ch7 or one of: {', '.join(known) or '(none registered)'}"
    )


def check_scale(scale: str) -> str:
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; expected one of {', '.join(SCALES)}")
    return scale


__all__ = ["Experiment", "Unit", "Section", "register", "experiments", "select", "check_scale", "SCALES", "EXPERIMENT_MODULES"]
