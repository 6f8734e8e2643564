"""The gymnasium ids of the built-in worlds, registered by ``import ignota``.

Registration uses an entry-point string, so it imports neither torch nor the worlds: the first
``gymnasium.make("ignota/Tiger-v0")`` imports :mod:`ignota.models.gym_env`. With gymnasium 1.x
(no plugin entry points) ``gymnasium.make("ignota:ignota/Tiger-v0")`` imports ``ignota`` first,
so it works in a fresh interpreter with no other import.
"""

from __future__ import annotations

from collections.abc import Iterable

NAMESPACE = "ignota"

#: the names of :data:`ignota.models.worlds.WORLDS`, in its order (``tests/models/test_gym_env.py``
#: holds the two equal, so a new world fails a test until it is added here)
WORLD_NAMES = (
    "tiger",
    "grid-4x3",
    "mouse-maze",
    "mouse-maze-mdp",
    "load-unload",
    "m-maze",
    "small-maze",
    "small-maze-stochastic",
    "tunnels",
)

ENTRY_POINT = "ignota.models.gym_env:make_env"


def env_id(world: str, version: int = 0) -> str:
    """The gymnasium id of a built-in world: ``small-maze-stochastic`` -> ``ignota/SmallMazeStochastic-v0``."""
    camel = "".join(part[:1].upper() + part[1:] for part in world.replace("_", "-").split("-") if part)
    return f"{NAMESPACE}/{camel}-v{version}"


def register(worlds: Iterable[str] = WORLD_NAMES) -> list[str]:
    """Register ``worlds`` with gymnasium (ids from :func:`env_id`, kwargs ``{"source": world}``);
    ids already registered are left alone. Returns the ids (none if gymnasium is missing)."""
    try:
        import gymnasium
    except ImportError:  # a core dependency, but ``import ignota`` must not fail without it
        return []
    ids = []
    for world in worlds:
        ident = env_id(world)
        if ident not in gymnasium.registry:
            gymnasium.register(id=ident, entry_point=ENTRY_POINT, kwargs={"source": world},
                               max_episode_steps=None, disable_env_checker=False)
        ids.append(ident)
    return ids
