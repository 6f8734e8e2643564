"""Finite state controllers (thesis 4.4 and 5.3.1) as torch modules.

A controller with ``N`` internal states for a POMDP with ``A`` actions and ``O`` observations
holds real-valued weights mapped to probabilities by the Boltzmann (softmax) function with
temperature ``tau`` (thesis 4.4):

- ``action_weights[m, a]``, shape ``(N, A)``: ``mu_a(m, a) = softmax_a(w / tau)``
- ``transition_weights[m, o, m']``, shape ``(N, O, N)``: ``mu_c(m, o, m') = softmax_m'(w / tau)``
- ``initial_state`` ``m_0``.

Dynamics (thesis 4.4.1, with ``mu_c(m_{-1}, o_0, m_0) = m_0``): the controller starts in
``m_0`` whatever the first observation; at each step it draws ``a_t ~ mu_a(m_t, .)``, the world
answers with ``o_{t+1}``, and the controller moves to ``m_{t+1} ~ mu_c(m_t, o_{t+1}, .)``.

:class:`FSCPopulation` holds controllers of different sizes as one padded, masked batch
(capacity ``N_max``): rows and columns beyond a member's size are masked out of the softmax,
so that a population can be simulated and updated together.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from torch import Tensor, nn

from ignota.models.atomic import write_text_atomic

__all__ = ["FSC", "FSCAgent", "FSCPopulation", "write_pg"]


def _check_tau(tau: float) -> float:
    tau = float(tau)
    if not tau > 0:
        raise ValueError(f"Boltzmann temperature tau must be positive, got {tau}")
    return tau


class FSC(nn.Module):
    """A stochastic finite state controller (thesis 4.4) with Boltzmann-parametrised weights.

    Parameters
    ----------
    action_weights : Tensor, shape ``(N, A)``
    transition_weights : Tensor, shape ``(N, O, N)``
    tau : float, the Boltzmann temperature (default 1)
    initial_state : int, ``m_0`` (default 0)
    """

    def __init__(self, action_weights: Tensor, transition_weights: Tensor, tau: float = 1.0,
                 initial_state: int = 0):
        super().__init__()
        aw = torch.as_tensor(action_weights)
        tw = torch.as_tensor(transition_weights, dtype=aw.dtype, device=aw.device)
        if not aw.is_floating_point():
            aw = aw.to(torch.get_default_dtype())
            tw = tw.to(aw.dtype)
        if aw.dim() != 2 or aw.shape[0] == 0 or aw.shape[1] == 0:
            raise ValueError(f"action_weights must have shape (N, A) with N, A >= 1, got {tuple(aw.shape)}")
        n = aw.shape[0]
        if tw.dim() != 3 or tw.shape[0] != n or tw.shape[2] != n or tw.shape[1] == 0:
            raise ValueError(f"transition_weights must have shape (N={n}, O, N={n}), got {tuple(tw.shape)}")
        if not 0 <= int(initial_state) < n:
            raise ValueError(f"initial_state must lie in 0..{n - 1}, got {initial_state}")
        self.action_weights = nn.Parameter(aw.clone())
        self.transition_weights = nn.Parameter(tw.clone())
        self.tau = _check_tau(tau)
        self.initial_state = int(initial_state)

    @classmethod
    def uniform(cls, num_states: int, num_actions: int, num_observations: int, value: float = 1.0,
                tau: float = 1.0, dtype: torch.dtype | None = None,
                device: torch.device | str | None = None) -> "FSC":
        """All weights equal to ``value`` (the thesis' initial controller uses one, 5.5)."""
        if num_states < 1:
            raise ValueError(f"num_states must be at least 1, got {num_states}")
        dtype = dtype or torch.get_default_dtype()
        aw = torch.full((num_states, num_actions), float(value), dtype=dtype, device=device)
        tw = torch.full((num_states, num_observations, num_states), float(value), dtype=dtype, device=device)
        return cls(aw, tw, tau)

    @classmethod
    def random(cls, num_states: int, num_actions: int, num_observations: int, generator: torch.Generator,
               low: float = 0.1, high: float = 2.0, tau: float = 1.0, dtype: torch.dtype | None = None,
               device: torch.device | str | None = None) -> "FSC":
        """Weights drawn from ``U[low, high]`` (the jumping operator's range, thesis 5.3.2)."""
        dtype = dtype or torch.get_default_dtype()
        aw = low + (high - low) * torch.rand((num_states, num_actions), generator=generator, dtype=dtype)
        tw = low + (high - low) * torch.rand((num_states, num_observations, num_states), generator=generator, dtype=dtype)
        return cls(aw.to(device), tw.to(device), tau)

    @property
    def num_states(self) -> int:
        return self.action_weights.shape[0]

    @property
    def num_actions(self) -> int:
        return self.action_weights.shape[1]

    @property
    def num_observations(self) -> int:
        return self.transition_weights.shape[1]

    def action_probs(self) -> Tensor:
        """``mu_a[m, a]``, shape ``(N, A)``."""
        return torch.softmax(self.action_weights / self.tau, dim=-1)

    def transition_probs(self) -> Tensor:
        """``mu_c[m, o, m']``, shape ``(N, O, N)``."""
        return torch.softmax(self.transition_weights / self.tau, dim=-1)

    def forward(self) -> tuple[Tensor, Tensor]:
        """``(mu_a, mu_c)`` of shapes ``(N, A)`` and ``(N, O, N)``."""
        return self.action_probs(), self.transition_probs()

    def is_deterministic(self, tolerance: float = 1e-9) -> bool:
        """True when every row of ``mu_a`` and ``mu_c`` puts mass 1 on one entry."""
        mu_a, mu_c = self()
        return bool((mu_a.max(-1).values > 1 - tolerance).all() and (mu_c.max(-1).values > 1 - tolerance).all())

    def to_pg(self, path: str | Path, tolerance: float = 1e-9) -> Path:
        """Write this (deterministic) controller as a pomdp-solve ``.pg`` policy graph; see :func:`write_pg`."""
        return write_pg(self, path, tolerance)

    def extra_repr(self) -> str:
        return f"states={self.num_states}, actions={self.num_actions}, observations={self.num_observations}, tau={self.tau}"


class FSCAgent:
    """An agent (``ignota.models.agents.Agent``) acting with a controller (thesis 4.4.1).

    ``reset`` puts the controller in ``m_0`` (the first observation is not used, as in the
    rollout engine); ``act`` draws ``a ~ mu_a(m, .)``; ``observe`` moves ``m ~ mu_c(m, o, .)``.
    The probabilities are read from the module at every ``reset``, so an FSC being trained is
    followed episode by episode. In a gymnasium loop::

        agent = FSCAgent(fsc, generator)
        obs, info = env.reset(seed=0)
        agent.reset(obs)
        while True:
            a = agent.act()
            obs, r, terminated, truncated, info = env.step(a)
            if terminated or truncated:
                break
            agent.observe(a, obs, r)

    Parameters
    ----------
    fsc : FSC
    generator : torch.Generator, used when ``reset``/``act`` are called without one (and for
        the memory moves of ``observe``, which takes none: the generator of the last ``reset``
        or ``act`` call is used)
    """

    def __init__(self, fsc: FSC, generator: torch.Generator | None = None):
        if not isinstance(fsc, FSC):
            raise TypeError(f"FSCAgent needs an FSC, got {type(fsc).__name__}")
        self.fsc = fsc
        self.generator = generator
        self.node = fsc.initial_state
        self._read()

    def _read(self) -> None:
        with torch.no_grad():
            mu_a, mu_c = self.fsc()
        self._mu_a = mu_a.detach().to("cpu", torch.float64)
        self._mu_c = mu_c.detach().to("cpu", torch.float64)

    def _draw(self, probs: Tensor, generator: torch.Generator | None) -> int:
        if generator is not None:
            self.generator = generator
        if self.generator is None:
            raise ValueError("FSCAgent needs a torch.Generator: pass one to FSCAgent(fsc, generator) or to reset/act")
        return int(torch.multinomial(probs, 1, generator=self.generator))

    def reset(self, observation: int | None = None, generator: torch.Generator | None = None) -> None:
        if generator is not None:
            self.generator = generator
        self._read()
        self.node = self.fsc.initial_state

    def act(self, generator: torch.Generator | None = None) -> int:
        return self._draw(self._mu_a[self.node], generator)

    def observe(self, action: int, observation: int, reward: float = 0.0) -> None:
        o = int(observation)
        if not 0 <= o < self.fsc.num_observations:
            raise ValueError(f"observation {o} outside 0..{self.fsc.num_observations - 1} of the controller")
        self.node = self._draw(self._mu_c[self.node, o], None)


def write_pg(fsc: FSC, path: str | Path, tolerance: float = 1e-9) -> Path:
    """Export a deterministic controller in pomdp-solve's policy-graph format.

    Each line is ``node action next_node_for_o_0 ... next_node_for_o_{O-1}`` (pomdp-solve's
    ``.pg`` files; node 0 is ``m_0``, so nodes are renumbered to put the initial state first).
    Raises ``ValueError`` when some row of ``mu_a`` or ``mu_c`` has no entry of probability at
    least ``1 - tolerance`` (a stochastic controller has no policy graph).
    """
    with torch.no_grad():
        mu_a, mu_c = fsc()
    best_a = mu_a.max(-1)
    best_c = mu_c.max(-1)
    if (best_a.values < 1 - tolerance).any():
        m = int(torch.nonzero(best_a.values < 1 - tolerance)[0, 0])
        raise ValueError(f"controller is not deterministic: mu_a[m={m}] has largest probability "
                         f"{float(best_a.values[m]):.6g} < 1 - {tolerance:g}; only deterministic FSCs have a .pg form")
    if (best_c.values < 1 - tolerance).any():
        m, o = torch.nonzero(best_c.values < 1 - tolerance)[0].tolist()
        raise ValueError(f"controller is not deterministic: mu_c[m={m}, o={o}] has largest probability "
                         f"{float(best_c.values[m, o]):.6g} < 1 - {tolerance:g}; only deterministic FSCs have a .pg form")
    n = fsc.num_states
    order = [fsc.initial_state] + [m for m in range(n) if m != fsc.initial_state]
    new_index = {m: i for i, m in enumerate(order)}
    lines = []
    for m in order:
        nxt = " ".join(str(new_index[int(best_c.indices[m, o])]) for o in range(fsc.num_observations))
        lines.append(f"{new_index[m]} {int(best_a.indices[m])}  {nxt}")
    return write_text_atomic(path, "\n".join(lines) + "\n")


class FSCPopulation(nn.Module):
    """A padded, masked batch of ``P`` controllers of sizes ``1..N_max`` (thesis 5.3.1), as a
    torch module: ``action_weights`` and ``transition_weights`` are parameters (an optimiser
    steps them; annealing with ``in_place=True`` writes into them), ``sizes`` and
    ``initial_states`` buffers, ``tau`` extra state, so ``state_dict``/``load_state_dict``
    round-trip the whole population.

    Parameters
    ----------
    action_weights : Tensor, shape ``(P, N_max, A)``
    transition_weights : Tensor, shape ``(P, N_max, O, N_max)``
    sizes : LongTensor, shape ``(P,)``, each in ``1..N_max``
    tau : float, the Boltzmann temperature shared by the population
    initial_states : LongTensor, shape ``(P,)``, optional (default zeros)
    requires_grad : whether the weight parameters take gradients (default True; annealing
        returns populations with False: call ``requires_grad_()`` to train one)

    Notes
    -----
    Entries beyond a member's size are ignored: their probabilities are zero (masked out of
    the softmax) and :meth:`member` drops them.
    """

    def __init__(self, action_weights: Tensor, transition_weights: Tensor, sizes: Tensor | Sequence[int],
                 tau: float = 1.0, initial_states: Tensor | Sequence[int] | None = None,
                 requires_grad: bool = True):
        aw = torch.as_tensor(action_weights)
        if not aw.is_floating_point():
            aw = aw.to(torch.get_default_dtype())
        tw = torch.as_tensor(transition_weights, dtype=aw.dtype, device=aw.device)
        if aw.dim() != 3:
            raise ValueError(f"action_weights must have shape (P, N_max, A), got {tuple(aw.shape)}")
        p, n_max, _ = aw.shape
        if tw.dim() != 4 or tw.shape[0] != p or tw.shape[1] != n_max or tw.shape[3] != n_max:
            raise ValueError(f"transition_weights must have shape (P={p}, N_max={n_max}, O, N_max={n_max}), "
                             f"got {tuple(tw.shape)}")
        sizes = torch.as_tensor(sizes, dtype=torch.long, device=aw.device)
        if sizes.shape != (p,):
            raise ValueError(f"sizes must have shape (P={p},), got {tuple(sizes.shape)}")
        if p and (sizes.min() < 1 or sizes.max() > n_max):
            raise ValueError(f"sizes must lie in 1..N_max={n_max}, got {sizes.tolist()}")
        if initial_states is None:
            initial_states = torch.zeros(p, dtype=torch.long, device=aw.device)
        initial_states = torch.as_tensor(initial_states, dtype=torch.long, device=aw.device)
        if initial_states.shape != (p,) or (p and ((initial_states < 0) | (initial_states >= sizes)).any()):
            raise ValueError(f"initial_states must have shape (P={p},) with entries below each size, got {initial_states.tolist()}")
        super().__init__()
        self.action_weights = nn.Parameter(aw.detach(), requires_grad=requires_grad)
        self.transition_weights = nn.Parameter(tw.detach(), requires_grad=requires_grad)
        self.register_buffer("sizes", sizes)
        self.register_buffer("initial_states", initial_states)
        self.tau = _check_tau(tau)

    # --------------------------------------------------------------- building
    @classmethod
    def from_fscs(cls, fscs: Sequence[FSC], max_states: int | None = None) -> "FSCPopulation":
        """Pad controllers (same ``A``, ``O`` and ``tau``) into one batch of capacity ``max_states``."""
        if not fscs:
            raise ValueError("from_fscs needs at least one controller")
        a, o, tau = fscs[0].num_actions, fscs[0].num_observations, fscs[0].tau
        n_max = max(f.num_states for f in fscs) if max_states is None else int(max_states)
        for i, f in enumerate(fscs):
            if (f.num_actions, f.num_observations) != (a, o):
                raise ValueError(f"controller {i} has (A, O) = {(f.num_actions, f.num_observations)}, expected {(a, o)}")
            if f.tau != tau:
                raise ValueError(f"controller {i} has tau {f.tau}, expected the population's {tau}")
            if f.num_states > n_max:
                raise ValueError(f"controller {i} has {f.num_states} states, more than max_states={n_max}")
        ref = fscs[0].action_weights
        aw = torch.zeros(len(fscs), n_max, a, dtype=ref.dtype, device=ref.device)
        tw = torch.zeros(len(fscs), n_max, o, n_max, dtype=ref.dtype, device=ref.device)
        for i, f in enumerate(fscs):
            n = f.num_states
            aw[i, :n] = f.action_weights.detach()
            tw[i, :n, :, :n] = f.transition_weights.detach()
        sizes = [f.num_states for f in fscs]
        return cls(aw, tw, sizes, tau, [f.initial_state for f in fscs])

    @classmethod
    def uniform(cls, population: int, num_states: int, max_states: int, num_actions: int,
                num_observations: int, value: float = 1.0, tau: float = 1.0, dtype: torch.dtype | None = None,
                device: torch.device | str | None = None) -> "FSCPopulation":
        """``population`` copies of the controller with ``num_states`` states and all weights ``value``."""
        if not 1 <= num_states <= max_states:
            raise ValueError(f"num_states must lie in 1..max_states={max_states}, got {num_states}")
        dtype = dtype or torch.get_default_dtype()
        aw = torch.zeros(population, max_states, num_actions, dtype=dtype, device=device)
        tw = torch.zeros(population, max_states, num_observations, max_states, dtype=dtype, device=device)
        aw[:, :num_states] = value
        tw[:, :num_states, :, :num_states] = value
        return cls(aw, tw, torch.full((population,), num_states, dtype=torch.long), tau)

    # --------------------------------------------------------------- views
    @property
    def population(self) -> int:
        return self.action_weights.shape[0]

    @property
    def max_states(self) -> int:
        return self.action_weights.shape[1]

    @property
    def num_actions(self) -> int:
        return self.action_weights.shape[2]

    @property
    def num_observations(self) -> int:
        return self.transition_weights.shape[2]

    def __len__(self) -> int:
        return self.population

    def state_mask(self) -> Tensor:
        """``mask[p, m]`` true when ``m < sizes[p]``, shape ``(P, N_max)``."""
        return torch.arange(self.max_states, device=self.sizes.device)[None, :] < self.sizes[:, None]

    def action_probs(self) -> Tensor:
        """``mu_a[p, m, a]``, shape ``(P, N_max, A)``; rows ``m >= sizes[p]`` are zero."""
        probs = torch.softmax(self.action_weights / self.tau, dim=-1)
        return probs * self.state_mask()[:, :, None].to(probs.dtype)

    def transition_probs(self) -> Tensor:
        """``mu_c[p, m, o, m']``, shape ``(P, N_max, O, N_max)``; masked next states have probability 0."""
        mask = self.state_mask()
        logits = (self.transition_weights / self.tau).masked_fill(~mask[:, None, None, :], float("-inf"))
        probs = torch.softmax(logits, dim=-1)
        return probs * mask[:, :, None, None].to(probs.dtype)

    def member(self, index: int) -> FSC:
        """Member ``index`` as an :class:`FSC` of its own size (a copy)."""
        if not -self.population <= index < self.population:
            raise IndexError(f"population has {self.population} members, got index {index}")
        n = int(self.sizes[index])
        return FSC(self.action_weights[index, :n].detach().clone(),
                   self.transition_weights[index, :n, :, :n].detach().clone(), self.tau, int(self.initial_states[index]))

    def members(self) -> list[FSC]:
        return [self.member(i) for i in range(self.population)]

    def clone(self) -> "FSCPopulation":
        return FSCPopulation(self.action_weights.detach().clone(), self.transition_weights.detach().clone(),
                             self.sizes.clone(), self.tau, self.initial_states.clone())

    def get_extra_state(self) -> dict:
        return {"tau": self.tau}

    def set_extra_state(self, state: dict) -> None:
        self.tau = _check_tau(state["tau"])

    def assign_(self, other: "FSCPopulation") -> "FSCPopulation":
        """Copy ``other``'s weights, sizes and initial states into this module in place (same
        ``P`` and ``N_max``; values cast to this module's dtype and device). Returns ``self``."""
        if (other.population, other.max_states) != (self.population, self.max_states) or \
                (other.num_actions, other.num_observations) != (self.num_actions, self.num_observations):
            raise ValueError(f"cannot assign a population of shape {tuple(other.transition_weights.shape)} "
                             f"to one of shape {tuple(self.transition_weights.shape)}")
        with torch.no_grad():
            self.action_weights.copy_(other.action_weights)
            self.transition_weights.copy_(other.transition_weights)
            self.sizes.copy_(other.sizes)
            self.initial_states.copy_(other.initial_states)
        self.tau = other.tau
        return self

    @classmethod
    def from_state_dict(cls, state: dict) -> "FSCPopulation":
        """A new population from ``state_dict()`` (or the plain dict with a ``tau`` key that
        releases before the module form wrote)."""
        tau = state["tau"] if "tau" in state else state["_extra_state"]["tau"]
        return cls(state["action_weights"], state["transition_weights"], state["sizes"], tau,
                   state["initial_states"])

    def extra_repr(self) -> str:
        return f"population={self.population}, max_states={self.max_states}, sizes={self.sizes.tolist()}, tau={self.tau}"
