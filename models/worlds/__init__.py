"""Built-in benchmark worlds, each a function returning a :class:`~ignota.models.TabularPOMDP`.

:data:`WORLDS` maps the command-line name to a :class:`WorldSpec`; :func:`make_world` builds one.
Each world's function documents its states, actions, observations, rewards, termination and
the thesis section it comes from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ..pomdp import TabularPOMDP
from .tiger import tiger


@dataclass(frozen=True)
class WorldSpec:
    factory: Callable[..., TabularPOMDP]
    description: str


WORLDS: dict[str, WorldSpec] = {
    "tiger": WorldSpec(tiger, "Tiger (Kaelbling, Littman and Cassandra 1998; thesis 6.4.1)"),
}


def make_world(name: str, **options) -> TabularPOMDP:
    """Build the built-in world ``name`` with keyword ``options`` passed to its function."""
    try:
        spec = WORLDS[name]
    except KeyError:
        raise ValueError(f"unknown world {name!r}; built-in worlds: {', '.join(WORLDS)}") from None
    return spec.factory(**options)


__all__ = ["WORLDS", "WorldSpec", "make_world", "tiger"]
