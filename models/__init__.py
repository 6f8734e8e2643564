"""What a world and a prior are: the tabular POMDP type, file formats, benchmark worlds,
the Pyro generative models and the sensor models (``ignota.models``)."""

from .pomdp import (  # first: pomdp.py imports the agent protocol from agents.py at its end
    Episode,
    POMDPError,
    TabularPOMDP,
    belief_update,
    check_pomdp,
    initial_belief_given,
    sample_episode,
    sample_episodes,
)
from .agents import Agent, BeliefAgent, BeliefPolicy, RandomAgent, as_agent  # noqa: I001
from .pomdp_file import POMDPParseError, format_pomdp, parse_pomdp, read_pomdp, write_pomdp
from .pomdpx import POMDPXError, parse_pomdpx, read_pomdpx

# The gymnasium view is imported on first use (it imports gymnasium and every world, and
# registers the worlds' gymnasium ids): ``from ignota.models import make_env`` works. The ids
# themselves are registered by ``import ignota`` (ignota/_gym_ids.py), so that
# ``gymnasium.make("ignota:ignota/Tiger-v0")`` needs no other import.
_GYM_EXPORTS = ("POMDPEnv", "make_env", "register_envs", "env_id", "run_episode")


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
    "POMDPXError",
    "parse_pomdpx",
    "read_pomdpx",
    "register_envs",
    "run_episode",
    "write_pomdp",
    "Agent",
    "BeliefAgent",
    "BeliefPolicy",
    "as_agent",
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
