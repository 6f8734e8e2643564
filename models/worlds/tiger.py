"""The Tiger problem (Kaelbling, Littman and Cassandra 1998; thesis 6.4.1)."""

from __future__ import annotations

import torch

from ..pomdp import DEFAULT_DTYPE, TabularPOMDP


def tiger(discount: float = 0.95, accuracy: float = 0.85, episodic: bool = False,
          dtype: torch.dtype | None = None) -> TabularPOMDP:
    """The Tiger problem.

    - States: ``tiger-left``, ``tiger-right`` (b0 uniform).
    - Actions: ``listen``, ``open-left``, ``open-right``.
    - Observations: ``hear-left``, ``hear-right``; listening reports the tiger's side with
      probability ``accuracy``; after opening a door the observation is uniform.
    - Rewards: listen -1; opening the tiger's door -100, the other door +10.
    - Termination: with ``episodic=False`` (as in ``tiger.95.POMDP``) opening a door resets the
      tiger uniformly and the problem continues; with ``episodic=True`` (thesis 6.4.1: "an
      episode ends when the agent opens a door") opening a door moves to an absorbing terminal
      state ``done``.
    """
    dtype = dtype or DEFAULT_DTYPE
    p = accuracy
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"accuracy must lie in [0, 1], got {p}")
    if episodic:
        states = ("tiger-left", "tiger-right", "done")
        T = torch.zeros(3, 3, 3, dtype=dtype)
        T[0, 0, 0] = T[0, 1, 1] = 1.0
        T[1:, :, 2] = 1.0
        T[:, 2, 2] = 1.0
        O = torch.full((3, 3, 2), 0.5, dtype=dtype)
        O[0, 0] = torch.tensor([p, 1 - p])
        O[0, 1] = torch.tensor([1 - p, p])
        R = torch.tensor([[-1.0, -1.0, 0.0], [-100.0, 10.0, 0.0], [10.0, -100.0, 0.0]], dtype=dtype)
        b0 = torch.tensor([0.5, 0.5, 0.0], dtype=dtype)
        terminal = torch.tensor([False, False, True])
        initial_obs = torch.full((3, 2), 0.5, dtype=dtype)
    else:
        states = ("tiger-left", "tiger-right")
        T = torch.zeros(3, 2, 2, dtype=dtype)
        T[0] = torch.eye(2, dtype=dtype)
        T[1:] = 0.5
        O = torch.full((3, 2, 2), 0.5, dtype=dtype)
        O[0] = torch.tensor([[p, 1 - p], [1 - p, p]])
        R = torch.tensor([[-1.0, -1.0], [-100.0, 10.0], [10.0, -100.0]], dtype=dtype)
        b0 = torch.tensor([0.5, 0.5], dtype=dtype)
        terminal = None
        initial_obs = torch.full((2, 2), 0.5, dtype=dtype)
    return TabularPOMDP(
        transition=T,
        observation=O,
        reward=R[:, :, None, None],
        initial_belief=b0,
        discount=discount,
        terminal=terminal,
        initial_observation=initial_obs,
        state_names=states,
        action_names=("listen", "open-left", "open-right"),
        observation_names=("hear-left", "hear-right"),
        name="tiger" + ("-episodic" if episodic else ""),
    )
