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

Sparse models: ``transition`` and ``observation`` may each be a coalesced torch sparse COO
tensor of the same shape (:meth:`TabularPOMDP.to_sparse`, or a reader given a large sparse
file), holding only the non-zero entries; everything else stays dense (the reward in its
compact broadcast shape). Validation, :attr:`~TabularPOMDP.expected_reward`, :func:`belief_update`
and :func:`sample_episode` work on either form without forming the dense tables; the planners'
belief-state MDP (``policies/belief_mdp.py``) keeps the sparse form. :func:`choose_sparse` is the
rule readers use to pick the form.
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
    "choose_sparse",
    "sparse_tensor",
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


def _check_stochastic_sparse(tensor: Tensor, name: str, index_names: Sequence[str], tolerance: float) -> None:
    """:func:`_check_stochastic` for a coalesced sparse COO tensor (only its entries are read)."""
    values, index = tensor.values(), tensor.indices()
    if not torch.isfinite(values).all():
        bad = index[:, torch.nonzero(~torch.isfinite(values))[0, 0]].tolist()
        raise POMDPError(f"{name}[{_fmt_index(index_names, bad)}] is not finite")
    if (values < 0).any():
        k = int(torch.nonzero(values < 0)[0, 0])
        bad = index[:, k].tolist()
        raise POMDPError(f"{name}[{_fmt_index(index_names, bad)}] = {values[k].item():.6g} is negative")
    shape = tensor.shape[:-1]
    rows = torch.zeros(math.prod(shape), dtype=values.dtype, device=values.device)
    flat = torch.zeros(index.shape[1], dtype=torch.long, device=values.device)
    for axis, size in enumerate(shape):
        flat = flat * size + index[axis]
    rows.index_add_(0, flat, values)
    wrong = (rows - 1).abs() > tolerance
    if wrong.any():
        k = int(torch.nonzero(wrong)[0, 0])
        bad = list(torch.unravel_index(torch.tensor(k), shape)) if shape else []
        bad = [int(i) for i in bad]
        where = _fmt_index(index_names[:-1], bad)
        raise POMDPError(f"{name}[{where}, :] sums to {rows[k].item():.9g}, expected 1 within {tolerance:g}")


def sparse_tensor(tensor: Tensor) -> Tensor:
    """``tensor`` (dense or sparse) as a coalesced sparse COO tensor without explicit zeros."""
    if tensor.layout == torch.strided:
        index = torch.nonzero(tensor).T
        values = tensor[tuple(index)]
    else:
        coo = (tensor if tensor.layout == torch.sparse_coo else tensor.to_sparse_coo()).coalesce()
        keep = coo.values() != 0
        index, values = coo.indices()[:, keep], coo.values()[keep]
    return torch.sparse_coo_tensor(index, values, tensor.shape, check_invariants=True).coalesce()


#: :func:`choose_sparse`: sparse when the dense tables would hold more entries than this ...
SPARSE_MIN_ENTRIES = 2_000_000
#: ... and at most this fraction of them is non-zero
SPARSE_MAX_DENSITY = 0.05


def choose_sparse(num_entries: int, nonzeros: int) -> bool:
    """Whether a table of ``num_entries`` entries with ``nonzeros`` non-zeros is kept sparse:
    when it is large (over :data:`SPARSE_MIN_ENTRIES`) and sparse (density at most
    :data:`SPARSE_MAX_DENSITY`). Small problems stay dense, where the dense products are fastest."""
    return num_entries > SPARSE_MIN_ENTRIES and nonzeros <= SPARSE_MAX_DENSITY * num_entries


def _is_sparse(t: Tensor) -> bool:
    return t.layout != torch.strided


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
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        t = torch.as_tensor(self.transition)
        if not t.is_floating_point():
            t = t.to(DEFAULT_DTYPE)
        dtype, device = t.dtype, t.device
        conv = lambda x: torch.as_tensor(x, dtype=dtype, device=device)  # noqa: E731
        if _is_sparse(t):
            t = sparse_tensor(t)
        set_("transition", t)
        o = self.observation
        if torch.is_tensor(o) and _is_sparse(o):
            set_("observation", sparse_tensor(o.to(dtype=dtype, device=device)))
        else:
            set_("observation", conv(o))
        set_("_cache", {})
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

    @property
    def is_sparse(self) -> bool:
        """True when ``transition`` or ``observation`` is held as a sparse tensor."""
        return _is_sparse(self.transition) or _is_sparse(self.observation)

    def to_sparse(self) -> "TabularPOMDP":
        """The same model with ``transition`` and ``observation`` as sparse COO tensors."""
        return dataclasses.replace(self, transition=sparse_tensor(self.transition),
                                   observation=sparse_tensor(self.observation))

    def to_dense(self) -> "TabularPOMDP":
        """The same model with dense ``transition`` and ``observation`` (allocates ``A S^2``)."""
        dense = lambda x: x.to_dense() if _is_sparse(x) else x  # noqa: E731
        return dataclasses.replace(self, transition=dense(self.transition), observation=dense(self.observation))

    def transition_rows(self) -> tuple[Tensor, Tensor, Tensor]:
        """``transition`` as CSR arrays over the rows ``(a, s)``: ``(row_pointer (A S + 1,),
        columns, values)`` (CPU tensors, cached): row ``a S + s`` holds ``T[a, s, :]``."""
        if "rows" not in self._cache:
            coo = sparse_tensor(self.transition).cpu()
            index, values = coo.indices(), coo.values()
            n_a, n_s = self.num_actions, self.num_states
            flat = index[0] * n_s + index[1]  # sorted: coalesced COO is in row-major order
            pointer = torch.zeros(n_a * n_s + 1, dtype=torch.long)
            pointer[1:] = torch.cumsum(torch.bincount(flat, minlength=n_a * n_s), 0)
            self._cache["rows"] = (pointer, index[2].contiguous(), values.contiguous())
        return self._cache["rows"]

    def transition_row(self, action: int, state: int) -> Tensor:
        """``T[action, state, :]`` as a dense ``(S,)`` tensor (either form)."""
        if not _is_sparse(self.transition):
            return self.transition[action, state]
        pointer, columns, values = self.transition_rows()
        r = action * self.num_states + state
        lo, hi = int(pointer[r]), int(pointer[r + 1])
        row = torch.zeros(self.num_states, dtype=self.dtype)
        row[columns[lo:hi]] = values[lo:hi]
        return row.to(self.device)

    def observation_matrix(self, action: int) -> Tensor:
        """``O[action]`` as a dense ``(S, O)`` tensor (either form)."""
        o = self.observation
        return o.select(0, action).to_dense() if _is_sparse(o) else o[action]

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
            obs = self.observation.to_dense() if _is_sparse(self.observation) else self.observation
            r = (r * obs.unsqueeze(1)).sum(-1, keepdim=True)
        if r.shape[-2] != 1 and _is_sparse(self.transition):
            # sum over T's entries only: r[a, s, s'] at each (a, s, s') of T
            index, values = self.transition.indices(), self.transition.values()
            r3 = r.squeeze(-1).expand(self.num_actions, self.num_states, self.num_states)
            out = torch.zeros(self.num_actions * self.num_states, dtype=self.dtype, device=self.device)
            out.index_add_(0, index[0] * self.num_states + index[1], values * r3[index[0], index[1], index[2]])
            r = out.reshape(self.num_actions, self.num_states)
        elif r.shape[-2] != 1:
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
        t = self.transition
        nonzero = int((t.values() > 0).sum().item()) if _is_sparse(t) else int((t > 0).sum().item())
        return {
            "name": self.name,
            "states": self.num_states,
            "actions": self.num_actions,
            "observations": self.num_observations,
            "discount": self.discount,
            "terminal_states": int(self.terminal.sum().item()),
            "transition_density": nonzero / float(math.prod(t.shape)),
            "sparse": self.is_sparse,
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
    for table, name, axes in ((t, "T", ["a", "s", "next_s"]), (o, "O", ["a", "next_s", "o"])):
        if _is_sparse(table):
            if table.layout != torch.sparse_coo or not table.is_coalesced():
                raise POMDPError(f"a sparse {name} must be a coalesced COO tensor (use ignota.models.pomdp.sparse_tensor)")
            _check_stochastic_sparse(table, name, axes, tol)
        else:
            _check_stochastic(table, name, axes, tol)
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
    joint = _predict_and_weigh(pomdp, belief.reshape(-1, belief.shape[-1]), action.reshape(-1),
                               observation.reshape(-1)).reshape(belief.shape)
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


def _predict_and_weigh(pomdp: TabularPOMDP, belief: Tensor, action: Tensor, observation: Tensor) -> Tensor:
    """``O[a_n, s', o_n] sum_s T[a_n, s, s'] b_n(s)`` for ``belief`` ``(N, S)``, one product per
    action present (never an ``(N, S, S)`` gather of transition matrices); shape ``(N, S)``."""
    sparse_t, sparse_o = _is_sparse(pomdp.transition), _is_sparse(pomdp.observation)
    if belief.shape[0] == 1 and not (sparse_t or sparse_o):  # one belief: no grouping
        a = int(action[0])
        return (belief @ pomdp.transition[a]) * pomdp.observation[a, :, observation].T
    out = torch.empty_like(belief)
    for a in torch.unique(action).tolist():
        rows = torch.nonzero(action == a).flatten()
        if sparse_t:
            t_a = pomdp.transition.select(0, a)  # sparse (S, S)
            predicted = torch.sparse.mm(t_a.t(), belief[rows].T).T
        else:
            predicted = belief[rows] @ pomdp.transition[a]
        z = pomdp.observation_matrix(a) if sparse_o else pomdp.observation[a]  # (S, O)
        out[rows] = predicted * z[:, observation[rows]].T
    return out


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
    O, R = cpu.observation, cpu.full_reward
    if cpu.is_sparse:
        row_of = cpu.transition_row
        obs_of = lambda a, s: cpu.observation_matrix(a)[s]  # noqa: E731
    else:
        row_of = lambda a, s: cpu.transition[a, s]  # noqa: E731
        obs_of = lambda a, s: O[a, s]  # noqa: E731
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
        nxt = _categorical(row_of(action, state), generator)
        obs = _categorical(obs_of(action, nxt), generator)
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
