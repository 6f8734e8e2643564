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

__all__ = [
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
