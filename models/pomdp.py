"""The tabular POMDP type shared by planners, learners and simulators.

Index order, fixed everywhere in ignota (thesis 2.5.1, generalised as in Cassandra's format):

- ``transition[a, s, s']``      P(s' | s, a), shape ``(A, S, S)``
- ``observation[a, s', o]``     P(o | a, s'), shape ``(A, S, O)``: the observation depends on the
  action and the state reached. The thesis' ``Z[s', o]`` is the case where all actions share a row.
- ``reward``                    broadcastable to ``(A, S, S, O)``: R(a, s, s', o). A reward that
  depends only on ``(a, s)`` is stored with shape ``(A, S, 1, 1)``; simulation uses the full
  form so that it is exact, planners use :attr:`TabularPOMDP.expected_reward` ``R[a, s]``.
- ``initial_belief[s]``         shape ``(S,)``
- ``initial_observation[s, o]`` P(o_1 | s_1), shape ``(S, O)``: the first observation of an
  episode (thesis eq. 6.8 starts an episode with an observation). Worlds with an action-free
  sensor ``Z`` use ``Z``; ``.POMDP`` files define none, and there it is uniform, so that it
  carries no information and V(b0) is that of the file.
- ``terminal[s]``               bool, shape ``(S,)``: entering such a state ends the episode
  (the goal-attainment tasks of chapter 5). Planners treat terminal states as absorbing with
  zero future value.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Sequence

import torch
from torch import Tensor

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = [
    "TabularPOMDP",
    "POMDPError",
    "check_pomdp",
    "belief_update",
    "Episode",
    "Agent",
    "RandomAgent",
    "BeliefAgent",
    "sample_episode",
    "sample_episodes",
]

DEFAULT_TOLERANCE = 1e-6

#: Models are float64 unless their tensors say otherwise: planners and learners compare values to
#: many digits, and a user's float32 default (torch's own) must not silently coarsen a world.
DEFAULT_DTYPE = torch.float64


class POMDPError(ValueError):
    """A model's tensors are inconsistent (wrong shape, negative or unnormalised probabilities)."""


def _names(names: Sequence[str] | None, count: int, prefix: str, what: str) -> tuple[str, ...]:
    if names is None:
        return tuple(f"{prefix}{i}" for i in range(count))
    names = tuple(str(n) for n in names)
    if len(names) != count:
        raise POMDPError(f"{what} names: expected {count}, got {len(names)}")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise POMDPError(f"{what} names must be distinct; repeated: {dup}")
    return names


def _check_stochastic(tensor: Tensor, name: str, index_names: Sequence[str], tolerance: float) -> None:
    """Non-negative, finite, and the last axis sums to one; messages name the offending indices."""
    if not torch.isfinite(tensor).all():
        bad = torch.nonzero(~torch.isfinite(tensor))[0].tolist()
        raise POMDPError(f"{name}[{_fmt_index(index_names, bad)}] is not finite")
    if (tensor < 0).any():
        bad = torch.nonzero(tensor < 0)[0].tolist()
        raise POMDPError(
            f"{name}[{_fmt_index(index_names, bad)}] = {tensor[tuple(bad)].item():.6g} is negative"
        )
    sums = tensor.sum(-1)
    wrong = (sums - 1).abs() > tolerance
    if wrong.any():
        bad = torch.nonzero(wrong)[0].tolist() if sums.dim() else []
        value = sums[tuple(bad)].item() if bad else sums.item()
        where = _fmt_index(index_names[:-1], bad)
        sep = ", " if where else ""
        raise POMDPError(
            f"{name}[{where}{sep}:] sums to {value:.9g}, expected 1 within {tolerance:g}"
        )


def _fmt_index(index_names: Sequence[str], index: Sequence[int]) -> str:
    return ", ".join(f"{n}={i}" for n, i in zip(index_names, index))


@dataclass(frozen=True, eq=False)
class TabularPOMDP:
    """A finite POMDP held as torch tensors (thesis 2.5.1; index order in the module docstring).

    Construct directly or through :meth:`from_arrays`; every path runs :func:`check_pomdp`.
    Instances are immutable: :meth:`replace` returns a checked copy with fields changed.

    Parameters
    ----------
    transition : Tensor, shape ``(A, S, S)``
    observation : Tensor, shape ``(A, S, O)``
    reward : Tensor, broadcastable to ``(A, S, S, O)``
    initial_belief : Tensor, shape ``(S,)``
    discount : float in ``[0, 1]``
    terminal : Tensor of bool, shape ``(S,)``, optional (default none terminal)
    initial_observation : Tensor, shape ``(S, O)``, optional (default uniform)
    state_names, action_names, observation_names : sequences of str, optional
    name : str, a label for summaries
    """

    transition: Tensor
    observation: Tensor
    reward: Tensor
    initial_belief: Tensor
    discount: float
    terminal: Tensor | None = None
    initial_observation: Tensor | None = None
    state_names: tuple[str, ...] | None = None
    action_names: tuple[str, ...] | None = None
    observation_names: tuple[str, ...] | None = None
    name: str = "pomdp"
    tolerance: float = field(default=DEFAULT_TOLERANCE, repr=False)

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        t = torch.as_tensor(self.transition)
        if not t.is_floating_point():
            t = t.to(DEFAULT_DTYPE)
        dtype, device = t.dtype, t.device
        conv = lambda x: torch.as_tensor(x, dtype=dtype, device=device)  # noqa: E731
        set_("transition", t)
        set_("observation", conv(self.observation))
        set_("reward", conv(self.reward))
        set_("initial_belief", conv(self.initial_belief))
        if t.dim() != 3:
            raise POMDPError(f"transition must have shape (A, S, S), got {tuple(t.shape)}")
        n_actions, n_states = t.shape[0], t.shape[1]
        n_obs = self.observation.shape[-1] if self.observation.dim() == 3 else -1
        if self.terminal is None:
            set_("terminal", torch.zeros(n_states, dtype=torch.bool, device=device))
        else:
            set_("terminal", torch.as_tensor(self.terminal, dtype=torch.bool, device=device))
        if self.initial_observation is None and n_obs > 0:
            set_("initial_observation", torch.full((n_states, n_obs), 1.0 / n_obs, dtype=dtype, device=device))
        elif self.initial_observation is not None:
            set_("initial_observation", conv(self.initial_observation))
        set_("discount", float(self.discount))
        set_("state_names", _names(self.state_names, n_states, "s", "state"))
        set_("action_names", _names(self.action_names, n_actions, "a", "action"))
        set_("observation_names", _names(self.observation_names, max(n_obs, 0), "o", "observation"))
        check_pomdp(self)

    # ----------------------------------------------------------------- sizes
    @property
    def num_states(self) -> int:
        return self.transition.shape[1]

    @property
    def num_actions(self) -> int:
        return self.transition.shape[0]

    @property
    def num_observations(self) -> int:
        return self.observation.shape[2]

    @property
    def dtype(self) -> torch.dtype:
        return self.transition.dtype

    @property
    def device(self) -> torch.device:
        return self.transition.device

    # ----------------------------------------------------------------- derived
    @property
    def full_reward(self) -> Tensor:
        """R(a, s, s', o) expanded to shape ``(A, S, S, O)`` (a view, no copy)."""
        return self.reward.expand(self.num_actions, self.num_states, self.num_states, self.num_observations)

    @property
    def expected_reward(self) -> Tensor:
        """R[a, s] = sum_{s', o} T[a, s, s'] O[a, s', o] R(a, s, s', o), shape ``(A, S)``."""
        r = self.reward
        if r.shape[-1] != 1:
            r = (r * self.observation.unsqueeze(1)).sum(-1, keepdim=True)
        if r.shape[-2] != 1:
            r = (r.squeeze(-1) * self.transition).sum(-1)
        else:
            r = r.squeeze(-1).squeeze(-1)
        return r.expand(self.num_actions, self.num_states).clone()

    @property
    def reward_depends_on_outcome(self) -> bool:
        """True when the reward depends on the next state or the observation."""
        return self.reward.shape[-1] != 1 or self.reward.shape[-2] != 1

    def replace(self, **changes: Any) -> "TabularPOMDP":
        """A checked copy with the given fields replaced (the type is immutable)."""
        return dataclasses.replace(self, **changes)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "TabularPOMDP":
        """The same model with its tensors on ``device`` and/or of floating type ``dtype``."""
        def move(x: Tensor | None, floating: bool = True) -> Tensor | None:
            if x is None:
                return None
            return x.to(device=device, dtype=dtype if floating else None)
        return dataclasses.replace(
            self,
            transition=move(self.transition),
            observation=move(self.observation),
            reward=move(self.reward),
            initial_belief=move(self.initial_belief),
            terminal=move(self.terminal, floating=False),
            initial_observation=move(self.initial_observation),
        )

    @classmethod
    def from_arrays(
        cls,
        transition: ArrayLike,
        observation: ArrayLike,
        reward: ArrayLike,
        initial_belief: ArrayLike | None = None,
        discount: float = 0.95,
        **kwargs: Any,
    ) -> "TabularPOMDP":
        """Build from array-likes; ``observation`` may be ``(S, O)`` (the thesis' Z) or ``(A, S, O)``;
        ``reward`` may be ``(A, S)``, ``(A, S, S)`` or ``(A, S, S, O)``; ``initial_belief``
        defaults to uniform. The floating type is ``dtype`` if given, else that of a floating
        ``transition`` tensor, else float64 (never torch's global default). With a ``Z`` of shape ``(S, O)`` the first observation of an episode
        is drawn from ``Z`` unless ``initial_observation`` is given."""
        dtype = kwargs.pop("dtype", None)
        if dtype is None:
            dtype = transition.dtype if torch.is_tensor(transition) and transition.is_floating_point() else DEFAULT_DTYPE
        t = torch.as_tensor(transition, dtype=dtype)
        if t.dim() != 3:
            raise POMDPError(f"transition must have shape (A, S, S), got {tuple(t.shape)}")
        n_actions, n_states = t.shape[0], t.shape[1]
        o = torch.as_tensor(observation, dtype=t.dtype)
        if o.dim() == 2:
            kwargs.setdefault("initial_observation", o)
            o = o.expand(n_actions, *o.shape).clone()
        r = torch.as_tensor(reward, dtype=t.dtype)
        if r.dim() == 2:
            r = r[:, :, None, None]
        elif r.dim() == 3:
            r = r[..., None]
        elif r.dim() != 4:
            raise POMDPError(f"reward must have 2 to 4 axes (A, S[, S[, O]]), got shape {tuple(r.shape)}")
        if initial_belief is None:
            initial_belief = torch.full((n_states,), 1.0 / n_states, dtype=t.dtype)
        return cls(t, o, r, torch.as_tensor(initial_belief, dtype=t.dtype), discount, **kwargs)

    def summary(self) -> dict:
        """A JSON-ready description (used by ``ignota info``)."""
        nonzero = int((self.transition > 0).sum().item())
        return {
            "name": self.name,
            "states": self.num_states,
            "actions": self.num_actions,
            "observations": self.num_observations,
            "discount": self.discount,
            "terminal_states": int(self.terminal.sum().item()),
            "transition_density": nonzero / float(self.transition.numel()),
            "reward_range": [float(self.reward.min().item()), float(self.reward.max().item())],
            "reward_depends_on_outcome": self.reward_depends_on_outcome,
            "initial_support": int((self.initial_belief > 0).sum().item()),
            "state_names": list(self.state_names[:20]),
            "action_names": list(self.action_names),
            "observation_names": list(self.observation_names[:20]),
        }

    def __repr__(self) -> str:
        return (
            f"TabularPOMDP(name={self.name!r}, states={self.num_states}, actions={self.num_actions}, "
            f"observations={self.num_observations}, discount={self.discount})"
        )


def check_pomdp(pomdp: TabularPOMDP, tolerance: float | None = None) -> None:
    """Validate shapes, non-negativity and normalisation; raise :class:`POMDPError` naming the
    offending indices and the value found (e.g. ``T[a=2, s=7, :] sums to 0.93``)."""
    tol = pomdp.tolerance if tolerance is None else tolerance
    t, o, r, b = pomdp.transition, pomdp.observation, pomdp.reward, pomdp.initial_belief
    if t.dim() != 3 or t.shape[1] != t.shape[2]:
        raise POMDPError(f"transition must have shape (A, S, S), got {tuple(t.shape)}")
    n_a, n_s = t.shape[0], t.shape[1]
    if n_a == 0 or n_s == 0:
        raise POMDPError(f"a POMDP needs at least one state and one action, got S={n_s}, A={n_a}")
    if o.dim() != 3 or o.shape[0] != n_a or o.shape[1] != n_s or o.shape[2] == 0:
        raise POMDPError(f"observation must have shape (A={n_a}, S={n_s}, O), got {tuple(o.shape)}")
    n_o = o.shape[2]
    if r.dim() != 4:
        raise POMDPError(f"reward must be broadcastable to (A, S, S, O) with 4 axes, got {tuple(r.shape)}")
    try:
        torch.broadcast_shapes(r.shape, (n_a, n_s, n_s, n_o))
    except RuntimeError:
        raise POMDPError(f"reward of shape {tuple(r.shape)} does not broadcast to (A={n_a}, S={n_s}, S={n_s}, O={n_o})") from None
    if torch.broadcast_shapes(r.shape, (n_a, n_s, n_s, n_o)) != (n_a, n_s, n_s, n_o):
        raise POMDPError(f"reward of shape {tuple(r.shape)} is larger than (A, S, S, O)")
    if not torch.isfinite(r).all():
        bad = torch.nonzero(~torch.isfinite(r))[0].tolist()
        raise POMDPError(f"R[{_fmt_index(['a', 's', 'next_s', 'o'], bad)}] is not finite")
    if b.shape != (n_s,):
        raise POMDPError(f"initial_belief must have shape (S={n_s},), got {tuple(b.shape)}")
    if not (0.0 <= pomdp.discount <= 1.0) or math.isnan(pomdp.discount):
        raise POMDPError(f"discount must lie in [0, 1], got {pomdp.discount}")
    if pomdp.terminal.shape != (n_s,):
        raise POMDPError(f"terminal must have shape (S={n_s},), got {tuple(pomdp.terminal.shape)}")
    io = pomdp.initial_observation
    if io is None or io.shape != (n_s, n_o):
        raise POMDPError(f"initial_observation must have shape (S={n_s}, O={n_o}), got {None if io is None else tuple(io.shape)}")
    _check_stochastic(t, "T", ["a", "s", "next_s"], tol)
    _check_stochastic(o, "O", ["a", "next_s", "o"], tol)
    _check_stochastic(b, "b0", ["s"], tol)
    _check_stochastic(io, "initial_observation", ["s", "o"], tol)


# --------------------------------------------------------------------------- belief
def belief_update(
    pomdp: TabularPOMDP, belief: Tensor, action: int | Tensor, observation: int | Tensor
) -> tuple[Tensor, Tensor]:
    """The state estimator SE(b, a, o) (thesis eq. 2.17), batched.

    Parameters
    ----------
    belief : Tensor, shape ``batch_shape + (S,)``
    action, observation : int or LongTensor broadcastable to ``batch_shape``

    Returns
    -------
    (new_belief, observation_probability) of shapes ``batch_shape + (S,)`` and ``batch_shape``:
    ``b'(s') = O[a, s', o] sum_s T[a, s, s'] b(s) / P(o | a, b)``.

    Raises
    ------
    ValueError
        if some observation has probability zero under its belief and action (the batch index,
        action and observation are named), instead of returning NaN.
    """
    belief = torch.as_tensor(belief, dtype=pomdp.dtype, device=pomdp.device)
    action = torch.as_tensor(action, device=pomdp.device)
    observation = torch.as_tensor(observation, device=pomdp.device)
    batch = torch.broadcast_shapes(belief.shape[:-1], action.shape, observation.shape)
    belief = belief.expand(batch + belief.shape[-1:])
    action = action.expand(batch)
    observation = observation.expand(batch)
    predicted = torch.einsum("...s,...st->...t", belief, pomdp.transition[action])
    likelihood = pomdp.observation[action, :, observation]  # batch + (S,)
    joint = predicted * likelihood
    prob = joint.sum(-1)
    if (prob <= 0).any():
        idx = torch.nonzero(prob <= 0)[0].tolist()
        a, o = int(action[tuple(idx)]), int(observation[tuple(idx)])
        where = f" at batch index {tuple(idx)}" if idx else ""
        raise ValueError(
            f"observation {o} ({pomdp.observation_names[o]!r}) has probability 0 after action {a} "
            f"({pomdp.action_names[a]!r}) from this belief{where}: SE(b, a, o) is undefined"
        )
    return joint / prob.unsqueeze(-1), prob


def initial_belief_given(pomdp: TabularPOMDP, observation: int) -> Tensor:
    """P(s_1 | o_1): the initial belief conditioned on the first observation of an episode."""
    joint = pomdp.initial_belief * pomdp.initial_observation[:, observation]
    total = joint.sum()
    if total <= 0:
        raise ValueError(f"first observation {observation} has probability 0 under b0")
    return joint / total


# --------------------------------------------------------------------------- simulation
@dataclass
class Episode:
    """One episode in the order of thesis eq. 6.8: o_1, a_1, r_1, o_2, ..., o_T.

    ``observations`` and ``states`` have T entries, ``actions`` and ``rewards`` T - 1.
    ``terminated`` is true when the last state is terminal, ``truncated`` when the step limit
    ended the episode.
    """

    observations: list[int]
    actions: list[int]
    rewards: list[float]
    states: list[int]
    terminated: bool = False
    truncated: bool = False

    def discounted_return(self, discount: float) -> float:
        return float(sum(r * discount**t for t, r in enumerate(self.rewards)))

    @property
    def total_reward(self) -> float:
        return float(sum(self.rewards))

    def to_json(self) -> dict:
        return {
            "observations": list(self.observations),
            "actions": list(self.actions),
            "rewards": list(self.rewards),
            "states": list(self.states),
            "terminated": self.terminated,
            "truncated": self.truncated,
        }


def _categorical(probs: Tensor, generator: torch.Generator) -> int:
    return int(torch.multinomial(probs, 1, generator=generator).item())


def sample_episode(
    pomdp: TabularPOMDP,
    agent: Agent,
    generator: torch.Generator,
    max_steps: int = 1000,
) -> Episode:
    """Simulate one episode exactly from the model (thesis eq. 6.8 ordering).

    s_1 ~ b0, o_1 ~ initial_observation[s_1]; then for each step a_t from the agent,
    s_{t+1} ~ T[a_t, s_t], o_{t+1} ~ O[a_t, s_{t+1}], r_t = R(a_t, s_t, s_{t+1}, o_{t+1}).
    The episode ends on entering a terminal state or after ``max_steps`` actions.
    """
    if max_steps < 0:
        raise ValueError(f"max_steps must be non-negative, got {max_steps}")
    cpu = pomdp.to("cpu") if pomdp.device.type != "cpu" else pomdp
    T, O, R = cpu.transition, cpu.observation, cpu.full_reward
    state = _categorical(cpu.initial_belief, generator)
    obs = _categorical(cpu.initial_observation[state], generator)
    ep = Episode([obs], [], [], [state])
    agent.reset(obs, generator)
    if bool(cpu.terminal[state]):
        ep.terminated = True
        return ep
    for _ in range(max_steps):
        action = int(agent.act(generator))
        if not 0 <= action < cpu.num_actions:
            raise ValueError(f"agent chose action {action}, expected 0..{cpu.num_actions - 1}")
        nxt = _categorical(T[action, state], generator)
        obs = _categorical(O[action, nxt], generator)
        reward = float(R[action, state, nxt, obs])
        ep.actions.append(action)
        ep.rewards.append(reward)
        ep.observations.append(obs)
        ep.states.append(nxt)
        agent.observe(action, obs, reward)
        state = nxt
        if bool(cpu.terminal[state]):
            ep.terminated = True
            return ep
    ep.truncated = True
    return ep


def sample_episodes(
    pomdp: TabularPOMDP,
    agent: Agent,
    num_episodes: int,
    generator: torch.Generator,
    max_steps: int = 1000,
) -> list[Episode]:
    """``num_episodes`` independent episodes from one generator (same seed, same episodes)."""
    return [sample_episode(pomdp, agent, generator, max_steps) for _ in range(num_episodes)]


# the agent protocol lives in agents.py (imported here last: agents.py uses belief_update)
from .agents import Agent, BeliefAgent, RandomAgent  # noqa: E402
