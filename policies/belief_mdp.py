"""The belief-state MDP of a tabular POMDP in the form the planners use (thesis 2.6.1-2.6.2).

Every planner in :mod:`ignota.policies` backs values up through the same two tensors:

- ``reward[a, s]``: the expected immediate reward R[a, s] (thesis rho(s, a), eq. 2.20);
- ``dynamics[a, o, s, s']`` = T[a, s, s'] O[a, s', o]: so that the *unnormalised* successor of a
  belief ``b`` is ``tau = b @ dynamics[a, o]``, ``P(o | b, a) = tau.sum()`` and
  ``SE(b, a, o) = tau / tau.sum()`` (eq. 2.17; the thesis' eq. 2.24 writes ``P(o | b, a)`` as
  ``sum_s Z(s, o) b(s)``, which omits the transition: see docs/deviations.md).

Terminal states (``pomdp.terminal``) end the episode on entry: the reward of the step that
enters one is kept, but everything after it is zero. Here that is done by zeroing the rows of
``reward`` and ``dynamics`` *from* a terminal state and the columns *into* one, so that
successor beliefs never carry terminal mass and ``tau.sum()`` is the probability of observing
``o`` *and* continuing. Value functions are then only ever evaluated on live states, and an
alpha vector backed up here is zero on terminal states.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ignota.models import TabularPOMDP

__all__ = ["BeliefMDP", "live_belief"]


@dataclass(frozen=True, eq=False)
class BeliefMDP:
    """Backup tensors of a POMDP (see the module docstring).

    Attributes
    ----------
    reward : Tensor, shape ``(A, S)``, zero on terminal states
    dynamics : Tensor, shape ``(A, O, S, S)``, ``T[a, s, s'] O[a, s', o]`` with terminal rows and
        columns zeroed
    discount : float
    live : Tensor of bool, shape ``(S,)``, the non-terminal states
    live_transition : Tensor, shape ``(A, S, S)``, ``T`` with terminal rows and columns zeroed
    successor_matrix : Tensor, shape ``(S, A O S)``, ``dynamics`` as one matrix (successors of
        a batch of beliefs in one matmul)
    backup_matrix : Tensor, shape ``(A, S, O S)``, ``dynamics`` arranged for the alpha backup
    """

    reward: Tensor
    dynamics: Tensor
    discount: float
    live: Tensor
    live_transition: Tensor
    successor_matrix: Tensor
    backup_matrix: Tensor

    @classmethod
    def from_pomdp(cls, pomdp: TabularPOMDP) -> "BeliefMDP":
        from ignota.models.limits import check_planner_memory

        check_planner_memory(pomdp)  # one line naming the sizes, before the (A, O, S, S) tensors
        live = ~pomdp.terminal
        mask = live.to(pomdp.dtype)
        reward = pomdp.expected_reward * mask
        live_t = pomdp.transition * mask[:, None] * mask[None, :]
        dynamics = torch.einsum("ast,ato->aost", live_t, pomdp.observation)
        n_a, n_o, n_s = dynamics.shape[0], dynamics.shape[1], dynamics.shape[2]
        successor = dynamics.permute(2, 0, 1, 3).reshape(n_s, n_a * n_o * n_s).contiguous()
        backup = dynamics.permute(0, 2, 1, 3).reshape(n_a, n_s, n_o * n_s).contiguous()
        return cls(reward.contiguous(), dynamics.contiguous(), float(pomdp.discount), live,
                   live_t.contiguous(), successor, backup)

    @property
    def num_actions(self) -> int:
        return self.dynamics.shape[0]

    @property
    def num_observations(self) -> int:
        return self.dynamics.shape[1]

    @property
    def num_states(self) -> int:
        return self.dynamics.shape[2]

    @property
    def dtype(self) -> torch.dtype:
        return self.dynamics.dtype

    @property
    def device(self) -> torch.device:
        return self.dynamics.device

    def successors(self, beliefs: Tensor) -> Tensor:
        """Unnormalised successors ``tau[..., a, o, s'] = sum_s b(s) T[a, s, s'] O[a, s', o]``.

        Parameters
        ----------
        beliefs : Tensor, shape ``batch_shape + (S,)``

        Returns
        -------
        Tensor, shape ``batch_shape + (A, O, S)``; ``tau.sum(-1)`` is ``P(o, continue | b, a)``.
        """
        shape = beliefs.shape[:-1]
        out = beliefs.reshape(-1, self.num_states) @ self.successor_matrix
        return out.reshape(*shape, self.num_actions, self.num_observations, self.num_states)

    def immediate_reward(self, beliefs: Tensor) -> Tensor:
        """``rho(b, a) = sum_s b(s) R[a, s]`` (eq. 2.20), shape ``batch_shape + (A,)``."""
        return beliefs @ self.reward.T

    def backup_chosen(self, chosen: Tensor) -> Tensor:
        """``sum_{o, s'} T[a, s, s'] O[a, s', o] chosen[a, o, s']`` for ``chosen`` ``(A, O, S)``
        (one alpha vector per action and observation), shape ``(A, S)``."""
        return torch.bmm(self.backup_matrix, chosen.reshape(self.num_actions, -1, 1)).squeeze(-1)

    def backup_vectors(self, vectors: Tensor) -> Tensor:
        """``g[a, o, k, s] = sum_{s'} T[a, s, s'] O[a, s', o] alpha_k(s')`` for alpha vectors
        ``vectors`` of shape ``(K, S)``; returns shape ``(A, O, K, S)`` (the future part of
        eq. 2.35, before the discount and the reward)."""
        return torch.einsum("aost,kt->aoks", self.dynamics, vectors)


def live_belief(pomdp: TabularPOMDP, belief: Tensor) -> Tensor:
    """``belief`` with terminal mass removed and renormalised (a running episode is never in a
    terminal state); shape ``(..., S)``. Raises ``ValueError`` when all mass is terminal."""
    belief = torch.as_tensor(belief, dtype=pomdp.dtype, device=pomdp.device)
    if not bool(pomdp.terminal.any()):
        return belief
    b = belief * (~pomdp.terminal).to(belief.dtype)
    total = b.sum(-1, keepdim=True)
    if bool((total <= 0).any()):
        raise ValueError("belief puts all its mass on terminal states: the episode is over")
    return b / total
