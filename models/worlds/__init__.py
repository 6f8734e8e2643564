"""Built-in benchmark worlds, each a function returning a :class:`~ignota.models.TabularPOMDP`.

:data:`WORLDS` maps the command-line name to a :class:`WorldSpec`; :func:`make_world` builds one.
Each world's function documents its states, actions, observations, rewards, termination and
the thesis section it comes from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from ..pomdp import TabularPOMDP
from .grid_4x3 import grid_4x3
from .load_unload import load_unload
from .m_maze import m_maze
from .mouse_maze import mouse_maze, mouse_maze_mdp
from .small_maze import small_maze, small_maze_stochastic
from .tiger import tiger
from .tunnels import tunnels


@dataclass(frozen=True)
class WorldSpec:
    factory: Callable[..., TabularPOMDP]
    description: str


WORLDS: dict[str, WorldSpec] = {
    "tiger": WorldSpec(tiger, "Tiger (Kaelbling, Littman and Cassandra 1998; thesis 6.4.1)"),
    "grid-4x3": WorldSpec(grid_4x3, "4x3 grid as in thesis fig. 6.2 (Russell and Norvig; thesis 6.4.2)"),
    "mouse-maze": WorldSpec(mouse_maze, "mouse maze POMDP, NESW wall observations (thesis 2.5.2)"),
    "mouse-maze-mdp": WorldSpec(mouse_maze_mdp, "mouse maze MDP, the state observed (thesis 2.3.3)"),
    "load-unload": WorldSpec(load_unload, "Load/Unload (Aberdeen 2003; thesis 5.4)"),
    "m-maze": WorldSpec(m_maze, "M-Maze (McCallum 1995; thesis 5.4, 6.4.3)"),
    "small-maze": WorldSpec(small_maze, "Small Maze, deterministic (thesis 5.4)"),
    "small-maze-stochastic": WorldSpec(small_maze_stochastic, "Small Maze, success 0.875, two starts (thesis 5.4)"),
    "tunnels": WorldSpec(tunnels, "Tunnels Maze, success 0.875 (thesis 5.4)"),
}


def make_world(name: str, **options: Any) -> TabularPOMDP:
    """Build the built-in world ``name`` with keyword ``options`` passed to its function."""
    try:
        spec = WORLDS[name]
    except KeyError:
        raise ValueError(f"unknown world {name!r}; built-in worlds: {', '.join(WORLDS)}") from None
    return spec.factory(**options)


__all__ = [
    "WORLDS", "WorldSpec", "make_world", "tiger", "grid_4x3", "mouse_maze", "mouse_maze_mdp",
    "load_unload", "m_maze", "small_maze", "small_maze_stochastic", "tunnels",
]
