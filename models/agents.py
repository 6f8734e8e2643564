"""The one agent protocol of ignota: what :func:`~ignota.models.sample_episode` and
:func:`~ignota.models.gym_env.run_episode` drive.

An agent is told the first observation of an episode (``reset``), then alternately chooses an
action (``act``) and is told what followed (``observe``)::

    agent.reset(observation, generator)      # o_1, at the start of every episode
    action = agent.act(generator)            # a_t, an int in 0..A-1
    agent.observe(action, observation, reward)   # a_t, o_{t+1}, r_t

Randomness comes only from the ``generator`` passed in (a ``torch.Generator``). Every planner in
``ignota.policies`` answers ``planner.action(belief) -> int`` for a belief of shape ``(S,)``
(:class:`BeliefPolicy`); :class:`BeliefAgent` tracks the belief with the state estimator
(thesis eq. 2.17) and turns such a planner into an agent, and :func:`as_agent` accepts either
(an agent is returned unchanged). Policies with their own memory (a finite-state controller, a
tree search) implement :class:`Agent` directly.
"""

from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

import torch
from torch import Tensor

from .pomdp import TabularPOMDP, belief_update, initial_belief_given

__all__ = ["Agent", "BeliefPolicy", "RandomAgent", "BeliefAgent", "as_agent"]


@runtime_checkable
class Agent(Protocol):
    """What :func:`sample_episode` drives: ``reset`` with the first observation, then alternately
    ``act`` (choose an action) and ``observe`` (the action's observation and reward)."""

    def reset(self, observation: int, generator: torch.Generator) -> None: ...

    def act(self, generator: torch.Generator) -> int: ...

    def observe(self, action: int, observation: int, reward: float) -> None: ...


@runtime_checkable
class BeliefPolicy(Protocol):
    """What every planner answers: the action to take at ``belief`` (shape ``(S,)``)."""

    def action(self, belief: Tensor) -> int: ...


class RandomAgent:
    """Chooses actions uniformly at random."""

    def __init__(self, num_actions: int):
        self.num_actions = num_actions

    def reset(self, observation: int, generator: torch.Generator) -> None:
        pass

    def act(self, generator: torch.Generator) -> int:
        return int(torch.randint(self.num_actions, (), generator=generator))

    def observe(self, action: int, observation: int, reward: float) -> None:
        pass


class BeliefAgent:
    """An :class:`Agent` over a planner: tracks the belief with :func:`belief_update` and acts by
    the planner's ``action(belief)``.

    Parameters
    ----------
    pomdp : TabularPOMDP, the model the belief is tracked in (usually the planner's own)
    choose : a :class:`BeliefPolicy` (its ``action`` method is used) or a callable
        ``belief (S,) -> action``

    Attributes
    ----------
    belief : Tensor ``(S,)``, the belief after the last observation
    """

    def __init__(self, pomdp: TabularPOMDP, choose: BeliefPolicy | Callable[[Tensor], int]):
        if not isinstance(pomdp, TabularPOMDP):
            raise TypeError(f"BeliefAgent tracks a belief in a TabularPOMDP, got {type(pomdp).__name__}")
        # ``action`` first: some planners are callable with another meaning (AlphaVectors(b) is V(b))
        action = getattr(choose, "action", None)
        if callable(action):
            choose = action
        elif not callable(choose):
            raise TypeError(f"choose must have an action(belief) method or be callable, got {type(choose).__name__}")
        self.pomdp = pomdp
        self.choose = choose
        self.belief = pomdp.initial_belief

    def reset(self, observation: int, generator: torch.Generator) -> None:
        self.belief = initial_belief_given(self.pomdp, observation)

    def act(self, generator: torch.Generator) -> int:
        return int(self.choose(self.belief))

    def observe(self, action: int, observation: int, reward: float) -> None:
        self.belief, _ = belief_update(self.pomdp, self.belief, action, observation)


def as_agent(policy: Agent | BeliefPolicy | Callable[[Tensor], int], pomdp: TabularPOMDP | None = None) -> Agent:
    """``policy`` as an :class:`Agent`: an agent is returned as it is; a planner (anything with
    ``action(belief)``, or a callable on beliefs) is wrapped in a :class:`BeliefAgent` over
    ``pomdp`` (default: the planner's own ``pomdp`` attribute)."""
    if isinstance(policy, Agent):
        return policy
    if pomdp is None:
        pomdp = getattr(policy, "pomdp", None)
        if pomdp is None:
            raise ValueError(f"{type(policy).__name__} does not know its model: pass as_agent(policy, pomdp)")
    return BeliefAgent(pomdp, policy)
