"""Subcommands of the ``ignota`` command line, one module each (see :mod:`ignota.cli`)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

#: Subcommand modules, in the order ``ignota --help`` lists them. Add a module here when you
#: add ``ignota/commands/<name>.py`` (it must define ``register(subparsers)``).
COMMANDS: list[str] = [
    "worlds",     # models: the built-in worlds
    "info",       # models: summarise a world or .POMDP file
    "simulate",   # models: episodes to JSONL (thesis eq. 6.8 order)
    "solve",      # ch. 2: value iteration, exact VI, HSVI
    "anneal",     # ch. 5: population simulated annealing of FSCs
    "learn",      # ch. 6: Baum-Welch and VBEM from episodes
    "map",        # ch. 7: topological maps by collapsed Gibbs sampling
    "reproduce",  # every thesis table and figure, with a report
]


class CLIError(Exception):
    """A user error on the command line: reported as one line, exit status 2."""


def add_common(parser: argparse.ArgumentParser, *, seed: bool = True, json: bool = True) -> None:
    """Options that every subcommand spells the same way."""
    if seed:
        parser.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    if json:
        parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def check_writable(path: str | os.PathLike, *, directory: bool = False) -> Path:
    """Fail before any work starts when ``path`` cannot be written."""
    p = Path(path)
    parent = p if directory else p.parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK):
        raise CLIError(f"cannot write {p}: {probe} is not a writable directory")
    if not directory and p.is_dir():
        raise CLIError(f"cannot write {p}: it is a directory")
    return p
