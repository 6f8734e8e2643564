"""What a world and a prior are: the tabular POMDP type, file formats, benchmark worlds,
the Pyro generative models and the sensor models (``ignota.models``)."""

from .pomdp import (
    Agent,
    BeliefAgent,
    Episode,
    POMDPError,
    RandomAgent,
    TabularPOMDP,
    belief_update,
    check_pomdp,
    initial_belief_given,
    sample_episode,
    sample_episodes,
)
from .pomdp_file import POMDPParseError, format_pomdp, parse_pomdp, read_pomdp, write_pomdp

# The gymnasium view is imported on first use (it imports gymnasium and every world, and
# registers the worlds' gymnasium ids): ``from ignota.models import make_env`` works, and so
# does ``gymnasium.make("ignota.models.gym_env:ignota/Tiger-v0")``.
_GYM_EXPORTS = ("POMDPEnv", "make_env", "register_envs", "env_id")


def __getattr__(name):
    if name in _GYM_EXPORTS:
        from . import gym_env

        return getattr(gym_env, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "POMDPEnv",
    "POMDPParseError",
    "env_id",
    "format_pomdp",
    "make_env",
    "parse_pomdp",
    "read_pomdp",
    "register_envs",
    "write_pomdp",
    "Agent",
    "BeliefAgent",
    "Episode",
    "POMDPError",
    "RandomAgent",
    "TabularPOMDP",
    "belief_update",
    "check_pomdp",
    "initial_belief_given",
    "sample_episode",
    "sample_episodes",
]
