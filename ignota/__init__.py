"""ignota: learning and acting in unknown, partially observable worlds.

The library installs as one import package with four subpackages, in the order
imports flow: ``ignota.models`` (worlds and priors) <- ``ignota.inference``
(posteriors) <- ``ignota.policies`` (acting) <- ``ignota.experiments`` (the
thesis' tables and figures).

Importing ``ignota`` registers the built-in worlds with gymnasium (``ignota/Tiger-v0``, ...;
no torch import until an environment is made), so ``gymnasium.make("ignota:ignota/Tiger-v0")``
works with no other import.
"""

__version__ = "0.2.0"  # the one source of the version (pyproject.toml reads it); CHANGELOG.md

__all__ = ["__version__"]

from ignota._gym_ids import register as _register_gym_ids  # noqa: E402

_register_gym_ids()
