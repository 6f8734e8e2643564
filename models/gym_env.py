"""Gymnasium views of tabular POMDPs: an environment that samples exactly from the model.

The model stays the one explicit object (as gymnasium's FrozenLake keeps ``P``): planners and
learners read its tensors, :class:`POMDPEnv` only samples from them, with gymnasium's
``np_random`` so that ``reset(seed=...)`` makes an episode reproducible.

An episode follows thesis eq. 6.8: ``reset`` gives the first observation
``o_1 ~ initial_observation[s_1]`` with ``s_1 ~ b0``; each ``step(a)`` draws
``s' ~ T[a, s]``, ``o ~ O[a, s']`` and returns the full reward ``R(a, s, s', o)``.
``terminated`` is true on entering a terminal state, ``truncated`` when ``max_steps`` actions
have been taken (1000 by default). ``info`` holds the hidden ``state`` (its index,
``state_name`` and whether it is ``terminal``) and the number of ``steps`` taken, never a belief.

Every built-in world is registered as ``ignota/<CamelName>-v0`` (``tiger`` ->
``ignota/Tiger-v0``, ``grid-4x3`` -> ``ignota/Grid4x3-v0``) by ``import ignota``, hence
``gymnasium.make("ignota:ignota/Tiger-v0")`` in a fresh interpreter; :func:`make_env` opens a
world or a ``.POMDP`` file directly. :func:`run_episode` drives an environment with an
:class:`~ignota.models.Agent`, the same agent :func:`~ignota.models.sample_episode` drives.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from gymnasium.error import ResetNeeded

from ignota._gym_ids import NAMESPACE, env_id, register

from .agents import Agent
from .pomdp import Episode, TabularPOMDP

__all__ = ["POMDPEnv", "make_env", "register_envs", "env_id", "run_episode", "NAMESPACE"]


def _cumulative(probs: np.ndarray) -> np.ndarray:
    return np.cumsum(probs, axis=-1)


def _draw(cumulative: np.ndarray, rng: np.random.Generator) -> int:
    """Inverse-CDF draw from one row of cumulative probabilities (the row's own total is used,
    so rows within the model's tolerance of one are sampled exactly as written; an entry of
    probability zero is never drawn)."""
    x = rng.random() * cumulative[-1]
    return min(int(np.searchsorted(cumulative, x, side="right")), cumulative.shape[0] - 1)


class POMDPEnv(gymnasium.Env):
    """A gymnasium environment sampling from a :class:`~ignota.models.TabularPOMDP`.

    Parameters
    ----------
    pomdp : TabularPOMDP
    max_steps : int, episodes are truncated after this many actions (default 1000)
    render_mode : None or ``"ansi"`` (a one-line text description of the last step)

    Notes
    -----
    Spaces: ``observation_space = Discrete(O)``, ``action_space = Discrete(A)``.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, pomdp: TabularPOMDP, max_steps: int = 1000, render_mode: str | None = None):
        if not isinstance(pomdp, TabularPOMDP):
            raise TypeError(f"POMDPEnv needs a TabularPOMDP, got {type(pomdp).__name__}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.pomdp = pomdp
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(pomdp.num_observations)
        self.action_space = spaces.Discrete(pomdp.num_actions)
        cpu = pomdp.to("cpu")
        as_np = lambda x: x.detach().to(torch.float64).numpy()  # noqa: E731
        self._cum_b0 = _cumulative(as_np(cpu.initial_belief))
        self._cum_first_obs = _cumulative(as_np(cpu.initial_observation))
        self._cum_T = _cumulative(as_np(cpu.transition))
        self._cum_O = _cumulative(as_np(cpu.observation))
        reward = as_np(cpu.reward)
        shape = (pomdp.num_actions, pomdp.num_states, pomdp.num_states, pomdp.num_observations)
        self._R = np.broadcast_to(reward, shape)  # a read-only view, no copy
        self._terminal = cpu.terminal.numpy().astype(bool)
        self._state: int | None = None
        self._steps = 0
        self._done = True
        self._last: tuple[int | None, int, float] | None = None

    def _info(self) -> dict[str, Any]:
        return {"state": self._state, "state_name": self.pomdp.state_names[self._state],
                "terminal": bool(self._terminal[self._state]), "steps": self._steps}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[int, dict[str, Any]]:
        """Start an episode: ``s_1 ~ b0``, ``o_1 ~ initial_observation[s_1]``; returns ``(o_1, info)``."""
        super().reset(seed=seed)
        if options:
            raise ValueError(f"POMDPEnv.reset takes no options, got {sorted(options)}")
        rng = self.np_random
        self._state = _draw(self._cum_b0, rng)
        obs = _draw(self._cum_first_obs[self._state], rng)
        self._steps = 0
        self._done = False
        self._last = (None, obs, 0.0)
        return obs, self._info()

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        """One transition: ``s' ~ T[a, s]``, ``o ~ O[a, s']``, reward ``R(a, s, s', o)``.

        Returns ``(observation, reward, terminated, truncated, info)``.
        """
        if self._done:
            raise ResetNeeded("call reset() before step() (the episode has not started or has ended)")
        if isinstance(action, np.ndarray) and action.shape == ():
            action = action.item()
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not 0 <= action < self.action_space.n:
            raise ValueError(f"action must be an integer in 0..{self.action_space.n - 1}, got {action!r}")
        a = int(action)
        rng = self.np_random
        s = self._state
        nxt = _draw(self._cum_T[a, s], rng)
        obs = _draw(self._cum_O[a, nxt], rng)
        reward = float(self._R[a, s, nxt, obs])
        self._state = nxt
        self._steps += 1
        terminated = bool(self._terminal[nxt])
        truncated = not terminated and self._steps >= self.max_steps
        self._done = terminated or truncated
        self._last = (a, obs, reward)
        return obs, reward, terminated, truncated, self._info()

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        if self._last is None:
            return f"{self.pomdp.name}: not started\n"
        a, obs, reward = self._last
        p = self.pomdp
        act = "start" if a is None else f"action {p.action_names[a]}, reward {reward:g}"
        return (f"{p.name} step {self._steps}: {act}, observation {p.observation_names[obs]}, "
                f"hidden state {p.state_names[self._state]}\n")


def make_env(source: str | os.PathLike | TabularPOMDP, max_steps: int = 1000,
             render_mode: str | None = None, **world_options: Any) -> POMDPEnv:
    """A :class:`POMDPEnv` for a built-in world's name, a ``.POMDP`` path or a model.

    ``world_options`` go to the world's function (e.g. ``discount=0.9`` for ``tiger``)."""
    if isinstance(source, TabularPOMDP):
        if world_options:
            raise TypeError(f"world options {sorted(world_options)} apply only to a world's name")
        pomdp = source
    else:
        from .sources import load_source

        source = os.fspath(source)
        pomdp = load_source(source, **world_options)
    env = POMDPEnv(pomdp, max_steps=max_steps, render_mode=render_mode)
    if not isinstance(source, TabularPOMDP):
        # a spec lets gymnasium (and its checker) rebuild the same environment
        from .worlds import WORLDS

        ident = env_id(source) if source in WORLDS else f"{NAMESPACE}/POMDPFile-v0"
        env.spec = EnvSpec(id=ident, entry_point=make_env, max_episode_steps=None,
                           kwargs={"source": source, "max_steps": max_steps, **world_options})
    return env


def register_envs() -> list[str]:
    """Register every world in :data:`ignota.models.worlds.WORLDS` with gymnasium (ids from
    :func:`env_id`; worlds already registered are left alone). Returns the ids.

    ``import ignota`` has registered the worlds it lists already; this adds any world since added
    to ``WORLDS``. ``gymnasium.make("ignota/Tiger-v0", max_steps=200)`` then builds the
    environment; world options pass through ``make`` as keyword arguments too.
    """
    from .worlds import WORLDS

    return register(tuple(WORLDS))


def run_episode(env: gymnasium.Env, agent: Agent, generator: torch.Generator, seed: int | None = None,
                max_steps: int | None = None) -> Episode:
    """One episode of ``agent`` in a gymnasium environment with discrete observations and actions:
    ``agent.reset(o_1)``, then ``act`` / ``step`` / ``observe`` until the environment terminates
    or truncates (or ``max_steps`` actions). The agent draws from ``generator``, the environment
    from its own ``reset(seed=seed)``. ``Episode.states`` holds ``info["state"]`` where the
    environment reports it (a :class:`POMDPEnv` does), else stays empty."""
    obs, info = env.reset(seed=seed)
    state = info.get("state")
    ep = Episode([int(obs)], [], [], [] if state is None else [int(state)])
    agent.reset(int(obs), generator)
    steps = 0
    while max_steps is None or steps < max_steps:
        action = int(agent.act(generator))
        obs, reward, terminated, truncated, info = env.step(action)
        ep.actions.append(action)
        ep.rewards.append(float(reward))
        ep.observations.append(int(obs))
        if info.get("state") is not None and ep.states:
            ep.states.append(int(info["state"]))
        agent.observe(action, int(obs), float(reward))
        steps += 1
        if terminated or truncated:
            ep.terminated, ep.truncated = bool(terminated), bool(truncated)
            return ep
    ep.truncated = True
    return ep


register_envs()
