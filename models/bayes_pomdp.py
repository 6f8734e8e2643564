"""The Bayesian POMDP (thesis 6.2, eq. 6.1-6.3): data, parameters, Dirichlet priors, the Pyro model.

Index order as in :mod:`ignota.models.pomdp` (``transition[a, s, s']``; the thesis writes
``T[s, a, s']``). Tables of one model, all torch tensors:

- ``initial[s]``, shape ``(S,)``: I (eq. 6.1).
- ``transition[a, s, s']``, shape ``(A, S, S)``: T (eq. 6.2), one Dirichlet per row ``(a, s)``.
- ``observation``: either the thesis' action-free ``Z[s, o]``, shape ``(S, O)`` (eq. 6.3; it also
  emits the first observation), or ignota's action-dependent ``O[a, s', o]``, shape ``(A, S, O)``
  (o_{t+1} after a_t), together with ``initial_observation[s, o]``, shape ``(S, O)``, for o_1.
- ``reward[a, s, k]``, shape ``(A, S, K)``, optional: P(r_t = v_k | s_t, a_t) for the K distinct
  reward values ``v`` of the data ("rewards as another observation", thesis 6.3.3,
  "Incorporating Rewards"; the thesis' reward is a function of (s, a), section 6.2).

Inference runs in float64 by default (whatever torch's default dtype): the constructors here
(:meth:`DirichletPrior.uniform`, :meth:`POMDPParameters.random`, rewards of :class:`EpisodeBatch`)
make float64 tensors unless given ``dtype``.

The same structure holds three kinds of numbers, each its own type: probabilities
(:class:`POMDPParameters`), Dirichlet concentrations (:class:`DirichletPrior`, prior and posterior
alike) and expected counts (:class:`ExpectedCounts`, the sufficient statistics of an E-step).

Episodes (thesis eq. 6.8: o_1, a_1, r_1, ..., o_T; T observations, T - 1 actions and rewards) are
batched, right-padded, in :class:`EpisodeBatch`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import torch
from torch import Tensor

from .pomdp import Episode, TabularPOMDP

__all__ = [
    "EpisodeBatch",
    "POMDPParameters",
    "DirichletPrior",
    "ExpectedCounts",
    "FixedParts",
    "mixed_prior",
    "biased_prior",
    "bayes_pomdp_model",
    "sample_tables",
    "HIDDEN",
    "TABLES",
]

#: The names of the tables, in a fixed order.
TABLES = ("initial", "transition", "observation", "initial_observation", "reward")


# --------------------------------------------------------------------------- data
@dataclass(frozen=True, eq=False)
class EpisodeBatch:
    """A batch of episodes, right-padded (thesis eq. 6.8 order).

    Attributes
    ----------
    observations : LongTensor, shape ``(B, T)``; 0 past each episode's end
    actions : LongTensor, shape ``(B, T - 1)``; 0 past the end; all 0 for action-free (HMM) data
    lengths : LongTensor, shape ``(B,)``: T_b, the number of observations of episode b (>= 1)
    rewards : Tensor, shape ``(B, T - 1)``, optional; 0 past the end
    states : LongTensor, shape ``(B, T)``, optional: the true states, when known (fully
        observable learning, thesis 3.3.1, and tests)
    num_observations, num_actions : int; at least 1 + the largest symbol in the data
    """

    observations: Tensor
    actions: Tensor
    lengths: Tensor
    rewards: Tensor | None = None
    states: Tensor | None = None
    num_observations: int = 0
    num_actions: int = 1

    def __post_init__(self) -> None:
        o, a, n = self.observations, self.actions, self.lengths
        if o.dim() != 2:
            raise ValueError(f"observations must have shape (B, T), got {tuple(o.shape)}")
        B, T = o.shape
        if a.shape != (B, max(T - 1, 0)):
            raise ValueError(f"actions must have shape (B={B}, T-1={T - 1}), got {tuple(a.shape)}")
        if n.shape != (B,):
            raise ValueError(f"lengths must have shape (B={B},), got {tuple(n.shape)}")
        if B and (n.min() < 1 or n.max() > T):
            raise ValueError(f"lengths must lie in 1..{T}, got {n.min().item()}..{n.max().item()}")
        if self.rewards is not None and self.rewards.shape != a.shape:
            raise ValueError(f"rewards must have shape {tuple(a.shape)}, got {tuple(self.rewards.shape)}")
        if self.states is not None and self.states.shape != o.shape:
            raise ValueError(f"states must have shape {tuple(o.shape)}, got {tuple(self.states.shape)}")
        if o.numel() and o.min() < 0:
            raise ValueError("observations must be non-negative symbols")
        if a.numel() and a.min() < 0:
            raise ValueError("actions must be non-negative")
        need_o = int(o.max().item()) + 1 if o.numel() else 1
        need_a = int(a.max().item()) + 1 if a.numel() else 1
        if self.num_observations < need_o:
            object.__setattr__(self, "num_observations", need_o)
        if self.num_actions < need_a:
            object.__setattr__(self, "num_actions", need_a)

    # ------------------------------------------------------------- sizes and views
    @property
    def num_episodes(self) -> int:
        return self.observations.shape[0]

    @property
    def max_length(self) -> int:
        return self.observations.shape[1]

    @property
    def device(self) -> torch.device:
        return self.observations.device

    @property
    def mask(self) -> Tensor:
        """Bool, shape ``(B, T)``: step t is inside episode b."""
        return torch.arange(self.max_length, device=self.device) < self.lengths.unsqueeze(1)

    @property
    def action_mask(self) -> Tensor:
        """Bool, shape ``(B, T - 1)``: action t is inside episode b."""
        return torch.arange(self.max_length - 1, device=self.device) < (self.lengths - 1).unsqueeze(1)

    @property
    def num_steps(self) -> int:
        """The number of observations in all episodes together."""
        return int(self.lengths.sum().item())

    def reward_values(self) -> Tensor:
        """The distinct rewards in the data, sorted, shape ``(K,)``."""
        if self.rewards is None:
            raise ValueError("this batch has no rewards")
        return torch.unique(self.rewards[self.action_mask])

    def reward_symbols(self, values: Tensor | None = None) -> Tensor:
        """Each reward as the index of its value in ``values`` (default :meth:`reward_values`),
        shape ``(B, T - 1)``, 0 past the end. Raises ``ValueError`` for a reward not in ``values``."""
        values = self.reward_values() if values is None else torch.as_tensor(values, dtype=self.rewards.dtype)
        r = self.rewards
        idx = torch.searchsorted(values, r.contiguous()).clamp(max=max(len(values) - 1, 0))
        ok = (values[idx] == r) | ~self.action_mask
        if not bool(ok.all()):
            b, t = torch.nonzero(~ok)[0].tolist()
            raise ValueError(f"reward {r[b, t].item()} of episode {b} step {t} is not among the values {values.tolist()}")
        return torch.where(self.action_mask, idx, torch.zeros_like(idx))

    def to(self, device: torch.device | str) -> "EpisodeBatch":
        mv = lambda x: None if x is None else x.to(device)  # noqa: E731
        return dataclasses.replace(self, observations=mv(self.observations), actions=mv(self.actions),
                                   lengths=mv(self.lengths), rewards=mv(self.rewards), states=mv(self.states))

    def __getitem__(self, index) -> "EpisodeBatch":
        """A sub-batch (index by a slice or a LongTensor of episodes), trimmed to its longest episode."""
        lengths = self.lengths[index]
        T = int(lengths.max().item()) if lengths.numel() else 1
        sl = lambda x, n: None if x is None else x[index][:, :n]  # noqa: E731
        return EpisodeBatch(sl(self.observations, T), sl(self.actions, T - 1), lengths,
                            sl(self.rewards, T - 1), sl(self.states, T), self.num_observations, self.num_actions)

    # ------------------------------------------------------------- constructors
    @classmethod
    def from_lists(
        cls,
        observations: Sequence[Sequence[int]],
        actions: Sequence[Sequence[int]] | None = None,
        rewards: Sequence[Sequence[float]] | None = None,
        states: Sequence[Sequence[int]] | None = None,
        num_observations: int = 0,
        num_actions: int = 1,
        device: torch.device | str | None = None,
        where: str = "episode",
    ) -> "EpisodeBatch":
        """From per-episode lists; ``actions``/``rewards``/``states`` optional (None: HMM data).

        ``where`` names the source in error messages (e.g. a file name)."""
        B = len(observations)
        if B == 0:
            raise ValueError(f"{where}: no episodes")
        lengths = [len(o) for o in observations]
        for b, n in enumerate(lengths):
            if n == 0:
                raise ValueError(f"{where} {b + 1}: an episode needs at least one observation")
            for name, seqs, want in (("actions", actions, n - 1), ("rewards", rewards, n - 1), ("states", states, n)):
                if seqs is not None and len(seqs[b]) != want:
                    raise ValueError(f"{where} {b + 1}: {n} observations need {want} {name}, got {len(seqs[b])}")
        T = max(lengths)

        def pad(seqs, width, dtype, name):
            out = torch.zeros(B, width, dtype=dtype)
            for b, s in enumerate(seqs):
                if len(s):
                    values = torch.as_tensor(list(s))  # its own dtype first: 0.7 and True are not symbols
                    if dtype == torch.long and (values.dtype == torch.bool or values.is_floating_point()
                                                or values.is_complex()):
                        raise ValueError(f"{where} {b + 1}: {name} must be integers, got {values.dtype} values")
                    if dtype != torch.long and not bool(torch.isfinite(values.to(dtype)).all()):
                        t = int(torch.nonzero(~torch.isfinite(values.to(dtype)))[0])
                        raise ValueError(f"{where} {b + 1}: {name}[{t}] is {values[t].item()}, expected a finite number")
                    out[b, : len(s)] = values.to(dtype)
            return out

        try:
            obs = pad(observations, T, torch.long, "observations")
            acts = (pad(actions, T - 1, torch.long, "actions") if actions is not None
                    else torch.zeros(B, T - 1, dtype=torch.long))
            rew = pad(rewards, T - 1, torch.float64, "rewards") if rewards is not None else None
            sts = pad(states, T, torch.long, "states") if states is not None else None
        except ValueError as error:
            if str(error).startswith(where):
                raise
            raise ValueError(f"{where}: observations, actions and states must be integers, rewards numbers ({error})") from None
        except (TypeError, RuntimeError, OverflowError) as error:
            raise ValueError(f"{where}: observations, actions and states must be integers, rewards numbers ({error})") from None
        batch = cls(obs, acts, torch.tensor(lengths, dtype=torch.long), rew, sts, num_observations, num_actions)
        return batch.to(device) if device is not None else batch

    @classmethod
    def from_episodes(cls, episodes: Iterable[Episode], num_observations: int = 0, num_actions: int = 1,
                      with_states: bool = False, device: torch.device | str | None = None) -> "EpisodeBatch":
        """From :class:`ignota.models.Episode` objects (as :func:`ignota.models.sample_episodes` makes)."""
        eps = list(episodes)
        return cls.from_lists([e.observations for e in eps], [e.actions for e in eps], [e.rewards for e in eps],
                              [e.states for e in eps] if with_states else None,
                              num_observations, num_actions, device)

    @classmethod
    def from_jsonl(cls, path: str | Path, num_observations: int | None = None, num_actions: int | None = None,
                   with_states: bool = False, device: torch.device | str | None = None) -> "EpisodeBatch":
        """From the JSONL that ``ignota simulate`` writes: one object per line with a list
        ``observations`` and optional lists ``actions``, ``rewards`` (and ``states``). Episodes
        without actions are plain HMM data (one action).

        Every field is checked (integers for symbols, not booleans or floats; finite numbers for
        rewards; the lengths of eq. 6.8); with ``num_observations`` / ``num_actions`` given, a
        symbol outside ``0..n-1`` is an error, where without them the counts are one more than the
        largest symbol. Errors are ``ValueError`` naming the file, line and step."""
        path = Path(path)
        obs, acts, rews, sts, lines = [], [], [], [], []
        try:
            f = open(path, "rb")  # bytes, decoded line by line, so that a bad byte's line is known
        except IsADirectoryError:
            raise ValueError(f"{path} is a directory, expected a JSONL file") from None
        with f:
            for line_no, raw in enumerate(f, 1):
                try:
                    line = raw.decode("utf-8-sig" if line_no == 1 else "utf-8")
                except UnicodeDecodeError as error:
                    raise ValueError(f"{path}:{line_no}: not UTF-8 text ({error.reason} at byte {error.start})") from None
                if not line.strip():
                    continue
                where = f"{path}:{line_no}"
                rec = _json_record(line, where)
                where = f"{where}: episode {len(obs) + 1}"
                n = _check_symbols(rec.get("observations"), "observations", where, num_observations, None)
                obs.append(rec["observations"])
                acts.append(rec.get("actions"))
                rews.append(rec.get("rewards"))
                sts.append(rec.get("states"))
                lines.append(line_no)
                if acts[-1] is not None:
                    _check_symbols(acts[-1], "actions", where, num_actions, n - 1)
                if rews[-1] is not None:
                    _check_rewards(rews[-1], where, n - 1)
                if sts[-1] is not None and with_states:
                    _check_symbols(sts[-1], "states", where, None, n)
        if not obs:
            raise ValueError(f"{path}: no episodes")

        def column(values, name):
            present = [v is not None for v in values]
            if not any(present):
                return None
            if not all(present):
                line = lines[present.index(False)]
                raise ValueError(f"{path}:{line}: this episode has no '{name}' but others do")
            return values

        return cls.from_lists(obs, column(acts, "actions"), column(rews, "rewards"),
                              column(sts, "states") if with_states else None,
                              num_observations or 0, num_actions or 1, device, where=f"{path}: episode")


def _json_record(line: str, where: str) -> dict:
    """One JSONL line as an object; a ``ValueError`` naming ``where`` for anything else."""
    try:
        rec = json.loads(line)
    except json.JSONDecodeError as error:
        raise ValueError(f"{where}: not valid JSON ({error.msg} at column {error.colno})") from None
    except RecursionError:
        raise ValueError(f"{where}: JSON nested too deeply") from None
    if not isinstance(rec, dict):
        raise ValueError(f"{where}: expected a JSON object with a list 'observations', got {type(rec).__name__}")
    return rec


def _check_symbols(values, name: str, where: str, limit: int | None, length: int | None) -> int:
    """``values`` is a list of non-negative ints (not bools) below ``limit``, of ``length``; returns its length."""
    if not isinstance(values, list):
        got = "nothing" if values is None else f"{type(values).__name__} {json.dumps(values)[:40]}"
        raise ValueError(f"{where}: '{name}' must be a list of integers, got {got}")
    if length is not None and len(values) != length:
        raise ValueError(f"{where}: {length + (1 if name == 'actions' else 0)} observations need {length} {name}, "
                         f"got {len(values)}")
    if name == "observations" and not values:
        raise ValueError(f"{where}: an episode needs at least one observation")
    for t, v in enumerate(values):
        if type(v) is not int:
            raise ValueError(f"{where}: {name}[{t}] (step {t}) is {json.dumps(v)[:40]}, expected an integer symbol")
        if v < 0 or (limit is not None and v >= limit):
            bound = "non-negative" if limit is None else f"in 0..{limit - 1}"
            raise ValueError(f"{where}: {name}[{t}] (step {t}) is {v}, expected {bound}")
    return len(values)


def _check_rewards(values, where: str, length: int) -> None:
    if not isinstance(values, list):
        raise ValueError(f"{where}: 'rewards' must be a list of numbers, got {type(values).__name__}")
    if len(values) != length:
        raise ValueError(f"{where}: {length + 1} observations need {length} rewards, got {len(values)}")
    for t, v in enumerate(values):
        if type(v) not in (int, float) or not math.isfinite(v):
            raise ValueError(f"{where}: rewards[{t}] (step {t}) is {json.dumps(v)[:40]}, expected a finite number")


# --------------------------------------------------------------------------- tables
@dataclass(frozen=True, eq=False)
class _Tables:
    initial: Tensor
    transition: Tensor
    observation: Tensor
    initial_observation: Tensor | None = None
    reward: Tensor | None = None

    def __post_init__(self) -> None:
        t = self.transition
        if t.dim() != 3 or t.shape[1] != t.shape[2]:
            raise ValueError(f"transition must have shape (A, S, S), got {tuple(t.shape)}")
        A, S = t.shape[0], t.shape[1]
        if self.initial.shape != (S,):
            raise ValueError(f"initial must have shape (S={S},), got {tuple(self.initial.shape)}")
        o = self.observation
        if o.dim() == 2:
            if o.shape[0] != S:
                raise ValueError(f"observation Z must have shape (S={S}, O), got {tuple(o.shape)}")
            if self.initial_observation is not None:
                raise ValueError("an action-free observation Z (S, O) also emits o_1: give no initial_observation")
        elif o.dim() == 3:
            if o.shape[:2] != (A, S):
                raise ValueError(f"observation must have shape (A={A}, S={S}, O), got {tuple(o.shape)}")
            if self.initial_observation is None or self.initial_observation.shape != (S, o.shape[2]):
                got = None if self.initial_observation is None else tuple(self.initial_observation.shape)
                raise ValueError(f"an action-dependent observation (A, S, O) needs initial_observation of shape (S={S}, O={o.shape[2]}), got {got}")
        else:
            raise ValueError(f"observation must have shape (S, O) or (A, S, O), got {tuple(o.shape)}")
        if self.reward is not None and (self.reward.dim() != 3 or self.reward.shape[:2] != (A, S)):
            raise ValueError(f"reward must have shape (A={A}, S={S}, K), got {tuple(self.reward.shape)}")

    @property
    def num_states(self) -> int:
        return self.transition.shape[1]

    @property
    def num_actions(self) -> int:
        return self.transition.shape[0]

    @property
    def num_observations(self) -> int:
        return self.observation.shape[-1]

    @property
    def tied(self) -> bool:
        """True for the thesis' action-free Z[s, o]."""
        return self.observation.dim() == 2

    def tables(self) -> dict[str, Tensor]:
        """The tables that are present, by name (in :data:`TABLES` order)."""
        return {k: getattr(self, k) for k in TABLES if getattr(self, k) is not None}

    def map(self, fn, other: "_Tables | None" = None, cls=None):
        """Apply ``fn(name, table[, other_table])`` to each present table."""
        out = {}
        for k, v in self.tables().items():
            out[k] = fn(k, v) if other is None else fn(k, v, getattr(other, k))
        return (cls or type(self))(**out)

    def to(self, device=None, dtype=None):
        return self.map(lambda k, v: v.to(device=device, dtype=dtype))


@dataclass(frozen=True, eq=False)
class POMDPParameters(_Tables):
    """Point parameters of a POMDP (probabilities; rows may be sub-normalised for the VB E-step,
    eq. 6.49-6.51). Shapes in the module docstring."""

    def likelihood(self, batch: EpisodeBatch, reward_symbols: Tensor | None = None) -> Tensor:
        """Everything emitted at each step given the state there, shape ``(B, T, S)``:
        o_t's probability, times r_t's when this model has a reward table (then
        ``reward_symbols`` (B, T - 1) from :meth:`EpisodeBatch.reward_symbols` are needed).
        Padded steps hold arbitrary values (the forward-backward ignores them)."""
        obs = batch.observations
        if obs.numel() and int(obs.max()) >= self.num_observations:
            raise ValueError(f"observation symbol {int(obs.max())} in the data, but the model has {self.num_observations}")
        if batch.num_actions > self.num_actions:
            raise ValueError(f"the data has {batch.num_actions} actions, the model {self.num_actions}")
        # Built time-major, (T, B, S), and returned as a (B, T, S) view, so that the
        # forward-backward's time loop reads contiguous slices without a copy.
        obs_t = obs.transpose(0, 1)
        if self.tied:
            lik = self.observation.transpose(0, 1)[obs_t]  # (T, B, S)
        else:
            table = torch.cat([self.initial_observation.unsqueeze(0), self.observation], 0)  # (A + 1, S, O)
            e = torch.cat([torch.zeros_like(obs[:, :1]), batch.actions + 1], 1).transpose(0, 1)  # (T, B)
            lik = table[e, :, obs_t]  # (T, B, S)
        if self.reward is not None:
            if reward_symbols is None:
                raise ValueError("this model has a reward table: pass the reward symbols")
            if batch.max_length > 1:
                a_t, k_t = batch.actions.transpose(0, 1), reward_symbols.transpose(0, 1)
                r = self.reward[a_t, :, k_t]  # (T - 1, B, S)
                r = torch.where(batch.action_mask.transpose(0, 1).unsqueeze(-1), r, torch.ones_like(r))
                lik = torch.cat([lik[:-1] * r, lik[-1:]], 0)
        return lik.transpose(0, 1)

    def expected_reward(self, values: Tensor) -> Tensor:
        """R[a, s] = sum_k reward[a, s, k] v_k, shape ``(A, S)``."""
        if self.reward is None:
            raise ValueError("these parameters have no reward table")
        return self.reward @ torch.as_tensor(values, dtype=self.reward.dtype, device=self.reward.device)

    def to_pomdp(self, template: TabularPOMDP | None = None, reward: Tensor | None = None,
                 reward_values: Tensor | None = None, discount: float | None = None, name: str = "learned") -> TabularPOMDP:
        """This point model as a :class:`TabularPOMDP` for the planners.

        The reward is, in order of preference: ``reward`` (``(A, S)`` or broadcastable to
        ``(A, S, S, O)``), the expected value of this model's reward table under
        ``reward_values``, or ``template``'s reward (the known part of a model). ``template``
        also gives the discount, terminal states and names when its sizes match."""
        A, S, O = self.num_actions, self.num_states, self.num_observations
        if self.tied:
            obs = self.observation.expand(A, S, O).clone()
            init_obs = self.observation
        else:
            obs, init_obs = self.observation, self.initial_observation
        if reward is None and self.reward is not None and reward_values is not None:
            reward = self.expected_reward(reward_values)
        if reward is None:
            reward = template.reward if template is not None else torch.zeros(A, S, dtype=self.transition.dtype)
        reward = torch.as_tensor(reward, dtype=self.transition.dtype, device=self.transition.device)
        if reward.dim() == 2:
            reward = reward[:, :, None, None]
        extra = {}
        if template is not None:
            if (template.num_actions, template.num_states, template.num_observations) != (A, S, O):
                raise ValueError(f"template has (A, S, O) = {(template.num_actions, template.num_states, template.num_observations)}, "
                                 f"the learned model {(A, S, O)}")
            extra = dict(terminal=template.terminal, state_names=template.state_names, action_names=template.action_names,
                         observation_names=template.observation_names)
            discount = template.discount if discount is None else discount
        return TabularPOMDP(self.transition, obs, reward, self.initial, 0.95 if discount is None else discount,
                            initial_observation=init_obs, name=name, tolerance=1e-6, **extra)

    @classmethod
    def from_pomdp(cls, pomdp: TabularPOMDP, tied: bool = False) -> "POMDPParameters":
        """The tables of a :class:`TabularPOMDP` (with ``tied``: Z = its initial_observation)."""
        if tied:
            return cls(pomdp.initial_belief, pomdp.transition, pomdp.initial_observation)
        return cls(pomdp.initial_belief, pomdp.transition, pomdp.observation, pomdp.initial_observation)

    @classmethod
    def random(cls, num_states: int, num_actions: int, num_observations: int, generator: torch.Generator,
               tied: bool = True, num_rewards: int = 0, concentration: float = 1.0, dtype: torch.dtype | None = None,
               device: torch.device | str | None = None) -> "POMDPParameters":
        """Rows drawn from a symmetric Dirichlet(``concentration``) with ``generator`` (seeded inits)."""
        dtype = dtype or torch.float64

        def rows(*shape):
            x = _dirichlet(torch.full(shape, float(concentration), dtype=dtype), generator)
            return x.to(device) if device is not None else x

        S, A, O = num_states, num_actions, num_observations
        return cls(rows(S), rows(A, S, S), rows(S, O) if tied else rows(A, S, O),
                   None if tied else rows(S, O), rows(A, S, num_rewards) if num_rewards else None)


@dataclass(frozen=True, eq=False)
class ExpectedCounts(_Tables):
    """Sufficient statistics of an E-step (thesis eq. 6.29-6.34, 6.41-6.43): expected counts in the
    tables' shapes, plus the data's (log-likelihood or VB normaliser) and, for the "distribute
    the reward by state occupancy" treatment, ``reward_sum[a, s] = sum_t gamma_t(s) [a_t = a] r_t``
    and ``reward_weight[a, s] = sum_t gamma_t(s) [a_t = a]``, shapes ``(A, S)``."""

    log_likelihood: Tensor | None = None
    reward_sum: Tensor | None = None
    reward_weight: Tensor | None = None
    posterior: Tensor | None = field(default=None, repr=False)

    def occupancy_reward(self, default: float = 0.0) -> Tensor:
        """R[a, s] = reward_sum / reward_weight, ``default`` where (a, s) was never occupied."""
        if self.reward_sum is None:
            raise ValueError("these counts carry no rewards")
        w = self.reward_weight
        return torch.where(w > 0, self.reward_sum / w.clamp_min(1e-300), torch.full_like(w, default))


@dataclass(frozen=True, eq=False)
class FixedParts:
    """Which rows are known (held at given values) rather than learned.

    Each field is ``False`` (learn the table), ``True`` (hold all of it) or a bool tensor over the
    table's rows: shape ``(A, S)`` for transition, ``(S,)`` or ``(A, S)`` for observation, etc.
    (The chapter 6 experiments learn only O[listen] for Tiger, only T for the 4x3.)"""

    initial: bool | Tensor = False
    transition: bool | Tensor = False
    observation: bool | Tensor = False
    initial_observation: bool | Tensor = False
    reward: bool | Tensor = False

    def mask(self, name: str, table: Tensor) -> Tensor:
        """Bool over the rows of ``table`` (shape ``table.shape[:-1]``): True where fixed."""
        m = getattr(self, name)
        rows = table.shape[:-1]
        if isinstance(m, bool):
            return torch.full(rows, m, dtype=torch.bool, device=table.device)
        m = torch.as_tensor(m, dtype=torch.bool, device=table.device)
        if m.shape != rows:
            raise ValueError(f"fixed {name} mask must have shape {tuple(rows)}, got {tuple(m.shape)}")
        return m

    @classmethod
    def learn_only(cls, *names: str) -> "FixedParts":
        """Everything fixed except the named tables."""
        for n in names:
            if n not in TABLES:
                raise ValueError(f"unknown table {n!r}; tables: {', '.join(TABLES)}")
        return cls(**{k: k not in names for k in TABLES})

    def any(self) -> bool:
        return any((v if isinstance(v, bool) else bool(torch.as_tensor(v).any())) for v in
                   (self.initial, self.transition, self.observation, self.initial_observation, self.reward))


def _dirichlet_log_norm(alpha: Tensor) -> Tensor:
    """ln B(alpha) = sum ln Gamma(alpha_i) - ln Gamma(sum alpha_i), over the last axis."""
    return torch.lgamma(alpha).sum(-1) - torch.lgamma(alpha.sum(-1))


@dataclass(frozen=True, eq=False)
class DirichletPrior(_Tables):
    """Dirichlet concentrations for every row of every table (thesis eq. 6.1-6.3); the same type
    holds a posterior (prior + expected counts, eq. 6.41-6.43). Shapes in the module docstring."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for k, v in self.tables().items():
            if not bool((v > 0).all()) or not bool(torch.isfinite(v).all()):
                bad = torch.nonzero(~(v > 0) | ~torch.isfinite(v))[0].tolist()
                raise ValueError(f"Dirichlet concentrations must be positive and finite: {k}{bad} = {v[tuple(bad)].item()}")

    @classmethod
    def uniform(cls, num_states: int, num_actions: int, num_observations: int, count: float = 1.0,
                tied: bool = True, num_rewards: int = 0, dtype: torch.dtype | None = None,
                device: torch.device | str | None = None) -> "DirichletPrior":
        """Every concentration equal to ``count``."""
        f = lambda *s: torch.full(s, float(count), dtype=dtype or torch.float64, device=device)  # noqa: E731
        S, A, O = num_states, num_actions, num_observations
        return cls(f(S), f(A, S, S), f(S, O) if tied else f(A, S, O), None if tied else f(S, O),
                   f(A, S, num_rewards) if num_rewards else None)

    def update(self, counts: ExpectedCounts) -> "DirichletPrior":
        """The VBM step (eq. 6.41-6.43): concentrations + expected counts."""
        return self.map(lambda k, a, n: a + n, counts)

    def mean(self) -> POMDPParameters:
        """The posterior-mean model E[theta] = alpha / sum alpha."""
        return self.map(lambda k, a: a / a.sum(-1, keepdim=True), cls=POMDPParameters)

    def mode(self) -> POMDPParameters:
        """The MAP model, argmax of each Dirichlet density on the simplex: (alpha - 1)/(sum alpha - K)
        when every alpha > 1. Where some alpha_i <= 1 the density is unbounded (alpha_i < 1) or
        maximal on the face alpha_i = 0, so those entries get 0 and the rest (alpha - 1)^+ renormalised;
        a row whose concentrations are all <= 1 has no unique mode and gets its mean."""
        def mode(k, a):
            m = (a - 1).clamp_min(0)
            s = m.sum(-1, keepdim=True)
            return torch.where(s > 0, m / s.clamp_min(1e-300), a / a.sum(-1, keepdim=True))
        return self.map(mode, cls=POMDPParameters)

    def expected_log(self) -> POMDPParameters:
        """E[ln theta] = psi(alpha) - psi(sum alpha) (eq. 6.48), returned exponentiated: the
        sub-normalised parameters of the VBE step (eq. 6.49-6.51)."""
        return self.map(lambda k, a: (torch.digamma(a) - torch.digamma(a.sum(-1, keepdim=True))).exp(),
                        cls=POMDPParameters)

    def kl(self, prior: "DirichletPrior", fixed: FixedParts | None = None) -> Tensor:
        """KL(q || p) summed over all rows (the Dirichlet terms of F), skipping ``fixed`` rows.

        KL(Dir(a) || Dir(b)) = ln B(b) - ln B(a) + sum (a_i - b_i)(psi(a_i) - psi(sum a))."""
        total = self.transition.new_zeros(())
        for k, a in self.tables().items():
            b = getattr(prior, k)
            kl = (_dirichlet_log_norm(b) - _dirichlet_log_norm(a)
                  + ((a - b) * (torch.digamma(a) - torch.digamma(a.sum(-1, keepdim=True)))).sum(-1))
            if fixed is not None:
                kl = torch.where(fixed.mask(k, a), torch.zeros_like(kl), kl)
            total = total + kl.sum()
        return total

    def log_prob(self, params: POMDPParameters) -> Tensor:
        """ln p(theta) under these Dirichlets (all rows)."""
        total = self.transition.new_zeros(())
        for k, a in self.tables().items():
            x = getattr(params, k)
            total = total + (((a - 1) * x.log()).sum(-1) - _dirichlet_log_norm(a)).sum()
        return total

    def sample(self, generator: torch.Generator) -> POMDPParameters:
        """One model theta ~ Dir(alpha) per row, from ``generator`` (Gamma variates normalised).

        torch's Gamma sampler takes no generator, so the Gamma variates are drawn from
        ``generator`` with Marsaglia and Tsang's method (boosted for alpha < 1)."""
        return self.map(lambda k, a: _dirichlet(a, generator), cls=POMDPParameters)


def _standard_gamma(alpha: Tensor, generator: torch.Generator) -> Tensor:
    """Gamma(alpha, 1) variates from ``generator`` (Marsaglia and Tsang 2000)."""
    boost = alpha < 1
    a = torch.where(boost, alpha + 1, alpha)
    d = a - 1.0 / 3.0
    c = 1.0 / torch.sqrt(9.0 * d)
    out = torch.empty_like(a)
    todo = torch.ones_like(a, dtype=torch.bool)
    while bool(todo.any()):
        x = torch.randn(a.shape, generator=generator, dtype=a.dtype, device=a.device)
        u = torch.rand(a.shape, generator=generator, dtype=a.dtype, device=a.device)
        v = (1 + c * x) ** 3
        ok = (v > 0) & (torch.log(u.clamp_min(1e-300)) < 0.5 * x * x + d - d * v + d * torch.log(v.clamp_min(1e-300)))
        take = todo & ok
        out = torch.where(take, d * v, out)
        todo = todo & ~ok
    u = torch.rand(a.shape, generator=generator, dtype=a.dtype, device=a.device).clamp_min(1e-300)
    return torch.where(boost, out * u.pow(1.0 / alpha), out)


def _dirichlet(alpha: Tensor, generator: torch.Generator) -> Tensor:
    g = _standard_gamma(alpha, generator).clamp_min(1e-300)
    return g / g.sum(-1, keepdim=True)


# --------------------------------------------------------------------------- prior helpers
def mixed_prior(true: Tensor, p: float, n: float) -> Tensor:
    """Thesis eq. 6.52: ``n / 2 * (p * true + (1 - p) * U)`` with U uniform over the last axis
    (1/|S| for a transition matrix). ``true`` is any stochastic table (rows on the last axis)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"mixing proportion p must lie in [0, 1], got {p}")
    if n <= 0:
        raise ValueError(f"prior strength n must be positive, got {n}")
    true = torch.as_tensor(true, dtype=torch.float64) if not torch.is_tensor(true) else true
    uniform = torch.full_like(true, 1.0 / true.shape[-1])
    return n / 2.0 * (p * true + (1 - p) * uniform)


def biased_prior(true: Tensor, samples: float, bias: float) -> Tensor:
    """Thesis eq. 6.53: ``(v * B + S) / (|v| + B)`` row-wise, with v a row of the true table,
    |v| its length, S ``samples`` and B ``bias``; eq. 6.54: v = (0, 1, 0, 0), S = 1, B = 0.5
    gives (0.22, 0.33, 0.22, 0.22). A zero result (S = 0 with v_i = 0) is not a valid
    Dirichlet concentration and raises."""
    true = torch.as_tensor(true, dtype=torch.float64) if not torch.is_tensor(true) else true
    if bias < 0 or samples < 0:
        raise ValueError(f"samples and bias must be non-negative, got samples={samples}, bias={bias}")
    out = (true * bias + samples) / (true.shape[-1] + bias)
    if not bool((out > 0).all()):
        raise ValueError(f"prior(v, S={samples}, B={bias}) has zero entries: need samples > 0")
    return out


# --------------------------------------------------------------------------- Pyro model
#: How :func:`bayes_pomdp_model` treats the hidden states.
HIDDEN = ("collapsed", "enumerate")


def sample_tables(prior: DirichletPrior, known: _Tables | None = None, fixed: FixedParts | None = None) -> dict[str, Tensor]:
    """The Dirichlet sites of the Bayesian POMDP (thesis eq. 6.1-6.3), one per table, and the
    tables they make, by name.

    Only learned rows are latent: a table with no fixed rows is one site ``Dirichlet(alpha)``
    over the whole table (``to_event``, so that it sits outside every plate); a table fixed
    entirely is no site and takes ``known``'s values; a table with some rows fixed is a site over
    its learned rows only, shape ``(n_learned, K)`` in row-major order of the table's rows, and
    the fixed rows take ``known``'s values. Tables keep any batch shape of the sampled values on
    the left (vectorised particles), so ``transition`` is ``batch + (A, S, S)``."""
    import pyro
    import pyro.distributions as dist

    theta = {}
    for k, a in prior.tables().items():
        mask = fixed.mask(k, a) if fixed is not None else torch.zeros(a.shape[:-1], dtype=torch.bool, device=a.device)
        if bool(mask.any()) and known is None:
            raise ValueError(f"fixed rows of {k} need their values: pass known=POMDPParameters(...)")
        if bool(mask.all()):
            theta[k] = getattr(known, k).to(a.dtype)
            continue
        if not bool(mask.any()):
            theta[k] = pyro.sample(k, dist.Dirichlet(a).to_event(a.dim() - 1))
            continue
        K = a.shape[-1]
        free = torch.nonzero(~mask.reshape(-1)).squeeze(1)
        x = pyro.sample(k, dist.Dirichlet(a.reshape(-1, K)[free]).to_event(1))  # batch + (n_learned, K)
        base = getattr(known, k).to(x.dtype).reshape(-1, K)
        full = base.expand(x.shape[:-2] + base.shape).index_copy(-2, free, x)
        theta[k] = full.reshape(x.shape[:-2] + a.shape)
    return theta


def bayes_pomdp_model(
    batch: EpisodeBatch,
    prior: DirichletPrior,
    known: POMDPParameters | None = None,
    fixed: FixedParts | None = None,
    reward_symbols: Tensor | None = None,
    hidden: str = "collapsed",
    likelihood: str = "auto",
) -> None:
    """The Bayesian POMDP as a Pyro generative model (thesis 6.2, eq. 6.1-6.3 and 6.26).

    Sites: the Dirichlet sites of :func:`sample_tables` (``initial``, ``transition``,
    ``observation``, and ``initial_observation``, ``reward`` when the prior has them; fixed rows
    are not latent), then, in the plate ``episodes`` (dim -1):

    - ``hidden="collapsed"`` (default): one observed site ``observations`` whose distribution
      (:func:`~ignota.models.action_hmm.episode_likelihood`) sums the hidden chain out in one
      vectorised pass, a parallel scan over time with each step's transition indexed by its
      action; the rewards (with a reward table) are scored there too. Cost: a few batched
      matrix products, not one Pyro site per step. ``likelihood`` picks its implementation
      ("auto", "compiled" or "scan"; see ``episode_likelihood``).
    - ``hidden="enumerate"``: the hidden states as sites ``s_t`` (marked for parallel
      enumeration, inside ``pyro.markov``) with observed ``o_t`` (and ``r_t``), for
      ``infer_discrete`` and guides that sample the states. Padded steps past an episode's end
      keep the state (identity transition) and mask their observations.

    Both are batch-shape aware (``TraceEnum_ELBO(vectorize_particles=True)`` works) and score
    the same: with ``TraceEnum_ELBO(max_plate_nesting=1)`` and the tables conditioned, the loss
    is minus the forward-backward log-likelihood. Shapes: ``batch`` of B episodes of at most T
    steps.
    """
    import pyro
    import pyro.distributions as dist
    from pyro import poutine
    from pyro.ops.indexing import Vindex

    from .action_hmm import episode_likelihood

    if hidden not in HIDDEN:
        raise ValueError(f"hidden must be one of {HIDDEN}, got {hidden!r}")
    theta = sample_tables(prior, known, fixed)
    tied = prior.tied
    obs, acts, lengths = batch.observations, batch.actions, batch.lengths
    B, Tmax = obs.shape
    if prior.reward is not None and reward_symbols is None:
        reward_symbols = batch.reward_symbols()
    if hidden == "collapsed":
        with pyro.plate("episodes", B, dim=-1):
            pyro.sample("observations", episode_likelihood(
                theta["initial"], theta["transition"], theta["observation"], acts, lengths, tied=tied,
                initial_observation=theta.get("initial_observation"), reward=theta.get("reward"),
                reward_symbols=reward_symbols if prior.reward is not None else None, method=likelihood), obs=obs)
        return
    I, T = theta["initial"], theta["transition"]
    A, S = T.shape[-3], T.shape[-1]
    eye = torch.eye(S, dtype=T.dtype, device=T.device).expand(T.shape[:-3] + (1, S, S))
    T_ext = torch.cat([T, eye], -3)  # action A: the padding "action"
    Z = theta["observation"]
    with pyro.plate("episodes", B, dim=-1):
        s = pyro.sample("s_0", dist.Categorical(I), infer={"enumerate": "parallel"})
        first = Z if tied else theta["initial_observation"]
        pyro.sample("o_0", dist.Categorical(Vindex(first)[..., s, :]), obs=obs[:, 0])
        for t in pyro.markov(range(1, Tmax)):
            inside = t < lengths  # (B,)
            a_prev = torch.where(inside, acts[:, t - 1], torch.full_like(acts[:, t - 1], A))
            if prior.reward is not None:
                with poutine.mask(mask=inside):
                    pyro.sample(f"r_{t - 1}", dist.Categorical(Vindex(theta["reward"])[..., acts[:, t - 1], s, :]),
                                obs=reward_symbols[:, t - 1])
            s = pyro.sample(f"s_{t}", dist.Categorical(Vindex(T_ext)[..., a_prev, s, :]),
                            infer={"enumerate": "parallel"})
            with poutine.mask(mask=inside):
                row = Vindex(Z)[..., s, :] if tied else Vindex(Z)[..., acts[:, t - 1], s, :]
                pyro.sample(f"o_{t}", dist.Categorical(row), obs=obs[:, t])
