"""The Bayes-adaptive POMDP (thesis 6.2.1; Ross, Chaib-draa and Pineau 2007).

A hyperstate is a pair ``(s, phi)``: a state of the POMDP and the Dirichlet counts ``phi`` of
its unknown parameters (rows of ``T[a, s, :]`` and of ``O[a, s', :]``). The BAPOMDP is a POMDP
over hyperstates whose transition and observation functions are the posterior means

    P(s', phi' | s, phi, a) P(o | a, s', phi') = T_phi(a, s, s') O_phi(a, s', o)

with ``phi' = phi + delta(a, s, s') + delta(a, s', o)`` (the counts of the rows that are
unknown; known rows are read from the model and never counted). The belief over hyperstates is
updated exactly (the mixture of Dirichlets of thesis 6.2) and, with ``max_hyperstates = K``, by
the "Most Probable" approximation of Ross et al.: after each step keep the ``K`` most probable
hyperstates and renormalise (the thesis uses ``K = 16``).

Hyperstates with the same state and counts are merged (they are the same point of the
hyperstate space). Counts are stored as integer increments over the prior, so merging is
exact. The bound on the counts of eq. 6.4-6.5 is not applied: with at most ``K`` hyperstates
and episodes of finite length the counts stay finite, and the thesis' experiments do not use it
(see docs/deviations.md).

The hyperstate tensors carry a leading batch axis of *nodes* (beliefs), so that the lookahead
planner (:mod:`ignota.policies.bapomdp_lookahead`) can update every belief of a tree level in one
call. Index order follows :mod:`ignota.models.pomdp`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from ignota.models.pomdp import TabularPOMDP

__all__ = ["HyperBelief", "BayesAdaptivePOMDP", "BAPOMDPAgent", "dirichlet_multinomial_log_prob"]


@dataclass(frozen=True)
class HyperBelief:
    """A batch of ``N`` beliefs over at most ``K`` hyperstates each (zero-padded).

    Attributes
    ----------
    weights : Tensor, shape ``(N, K)``; each row sums to one (or is all zero when the belief
        is impossible); padding slots have weight zero.
    states : LongTensor, shape ``(N, K)``
    counts : LongTensor, shape ``(N, K, U)``: increments over the prior of the ``U`` unknown
        cells, in the order of :attr:`BayesAdaptivePOMDP.cells`.
    """

    weights: Tensor
    states: Tensor
    counts: Tensor

    @property
    def num_nodes(self) -> int:
        return self.weights.shape[0]

    def node(self, i: int) -> "HyperBelief":
        """The ``i``-th belief alone, without its padding (shape ``(1, K_i)``)."""
        keep = self.weights[i] > 0
        return HyperBelief(self.weights[i, keep][None], self.states[i, keep][None], self.counts[i, keep][None])

    def support(self, i: int = 0) -> dict[tuple, float]:
        """``{(state, counts...): weight}`` of node ``i`` (for tests and inspection)."""
        b = self.node(i)
        return {
            (int(s), *map(int, c)): float(w)
            for w, s, c in zip(b.weights[0], b.states[0], b.counts[0])
        }


def dirichlet_multinomial_log_prob(alpha: Tensor, counts: Tensor) -> Tensor:
    """log P(a given sequence with ``counts``) under a Dirichlet(alpha)-categorical, last axis.

    ``lgamma(sum alpha) - lgamma(sum alpha + n) + sum_i [lgamma(alpha_i + n_i) - lgamma(alpha_i)]``
    (the probability of one ordered sequence, not of the multiset)."""
    counts = counts.to(alpha.dtype)
    return (
        torch.lgamma(alpha.sum(-1)) - torch.lgamma((alpha + counts).sum(-1))
        + (torch.lgamma(alpha + counts) - torch.lgamma(alpha)).sum(-1)
    )


class BayesAdaptivePOMDP:
    """Hyperstate beliefs for a POMDP with Dirichlet-distributed unknown rows (thesis 6.2.1).

    Parameters
    ----------
    pomdp : TabularPOMDP
        The known parts of the model: reward, initial belief, initial observation, terminal
        states, discount, and the rows of ``transition`` / ``observation`` that are known.
    transition_prior : Tensor, shape ``(A, S, S)``, optional
        Dirichlet counts of ``T[a, s, :]``. A row that is all zero is known (read from
        ``pomdp.transition``). Default: every transition row known.
    observation_prior : Tensor, shape ``(A, S, O)``, optional
        Dirichlet counts of ``O[a, s', :]``; all-zero rows are known. Default: all known.
    max_hyperstates : int or None
        ``K`` of the Most Probable approximation (16 in the thesis); ``None`` keeps the exact
        belief (its support grows with every step).
    condition_on_reward : bool
        When a reward is passed to :meth:`update`, weight successors by
        ``1[R(a, s, s', o) == r]`` (the known reward function used as evidence; thesis
        "Incorporating Rewards", first treatment).
    """

    def __init__(
        self,
        pomdp: TabularPOMDP,
        transition_prior: Tensor | None = None,
        observation_prior: Tensor | None = None,
        max_hyperstates: int | None = 16,
        condition_on_reward: bool = True,
    ):
        if not isinstance(pomdp, TabularPOMDP):
            raise TypeError(f"pomdp must be a TabularPOMDP, got {type(pomdp).__name__}")
        if max_hyperstates is not None and (not isinstance(max_hyperstates, int) or max_hyperstates < 1):
            raise ValueError(f"max_hyperstates must be a positive int or None, got {max_hyperstates!r}")
        self.pomdp = pomdp
        self.max_hyperstates = max_hyperstates
        self.condition_on_reward = bool(condition_on_reward)
        A, S, O = pomdp.num_actions, pomdp.num_states, pomdp.num_observations
        dev, dt = pomdp.device, pomdp.dtype
        tp = self._check_prior(transition_prior, (A, S, S), "transition_prior").to(device=dev, dtype=dt)
        op = self._check_prior(observation_prior, (A, S, O), "observation_prior").to(device=dev, dtype=dt)
        t_unknown = tp.sum(-1) > 0  # (A, S)
        o_unknown = op.sum(-1) > 0
        # Cells: unknown transition rows first (row-major over (a, s)), then observation rows.
        t_rows = torch.nonzero(t_unknown)  # (Rt, 2)
        o_rows = torch.nonzero(o_unknown)  # (Ro, 2)
        rt, ro = t_rows.shape[0], o_rows.shape[0]
        self.num_rows = rt + ro
        self.num_cells = rt * S + ro * O
        self.t_row = torch.full((A, S), -1, dtype=torch.long, device=dev)
        self.o_row = torch.full((A, S), -1, dtype=torch.long, device=dev)
        self.t_cell = torch.full((A, S, S), -1, dtype=torch.long, device=dev)
        self.o_cell = torch.full((A, S, O), -1, dtype=torch.long, device=dev)
        alpha = torch.zeros(self.num_cells, dtype=dt, device=dev)
        cell_row = torch.zeros(self.num_cells, dtype=torch.long, device=dev)
        cells: list[tuple[str, int, int, int]] = []
        for r, (a, s) in enumerate(t_rows.tolist()):
            self.t_row[a, s] = r
            idx = torch.arange(r * S, (r + 1) * S, device=dev)
            self.t_cell[a, s] = idx
            alpha[idx] = tp[a, s]
            cell_row[idx] = r
            cells += [("T", a, s, j) for j in range(S)]
        base = rt * S
        for r, (a, s) in enumerate(o_rows.tolist()):
            self.o_row[a, s] = rt + r
            idx = torch.arange(base + r * O, base + (r + 1) * O, device=dev)
            self.o_cell[a, s] = idx
            alpha[idx] = op[a, s]
            cell_row[idx] = rt + r
            cells += [("O", a, s, j) for j in range(O)]
        self.alpha = alpha
        self.cell_row = cell_row
        #: ``(kind, a, s, j)`` of every unknown cell, in count order.
        self.cells: tuple[tuple[str, int, int, int], ...] = tuple(cells)
        self.membership = torch.zeros(self.num_cells, max(self.num_rows, 1), dtype=dt, device=dev)
        self.membership[torch.arange(self.num_cells, device=dev), cell_row] = 1.0
        self.transition_prior, self.observation_prior = tp, op
        self._full_reward = pomdp.full_reward

    @staticmethod
    def _check_prior(prior, shape, name) -> Tensor:
        if prior is None:
            return torch.zeros(shape, dtype=torch.float64)
        prior = torch.as_tensor(prior)
        if not prior.is_floating_point():
            prior = prior.to(torch.float64)
        if tuple(prior.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(prior.shape)}")
        if not torch.isfinite(prior).all() or (prior < 0).any():
            bad = torch.nonzero(~torch.isfinite(prior) | (prior < 0))[0].tolist()
            raise ValueError(f"{name}[{', '.join(map(str, bad))}] = {prior[tuple(bad)].item()} is not a finite non-negative count")
        return prior

    # ------------------------------------------------------------------ beliefs
    def _empty_counts(self, n: int, k: int) -> Tensor:
        return torch.zeros(n, k, self.num_cells, dtype=torch.long, device=self.pomdp.device)

    def initial_belief(self, observation: int | None = None) -> HyperBelief:
        """The prior hyperstate belief: ``b0(s) P(o_1 | s)`` (normalised) with zero increments."""
        b = self.pomdp.initial_belief
        if observation is not None:
            b = b * self.pomdp.initial_observation[:, self._index(observation, self.pomdp.num_observations, "observation")]
        return self._from_state_weights(b[None], self._empty_counts(1, 1), torch.ones(1, 1, dtype=b.dtype, device=b.device))

    def restart(self, belief: HyperBelief, observation: int | None = None, terminated: bool = False) -> HyperBelief:
        """The belief at the start of the next episode: the counts' posterior carried over, the
        state redrawn from ``b0`` given the first observation.

        With ``terminated`` the last episode ended in a terminal state, and only hyperstates in
        terminal states keep their weight (when there is any terminal mass)."""
        w = belief.weights
        if terminated:
            term = self.pomdp.terminal[belief.states] & (w > 0)
            if term.any():
                w = torch.where(term, w, torch.zeros_like(w))
        b = self.pomdp.initial_belief
        if observation is not None:
            b = b * self.pomdp.initial_observation[:, self._index(observation, self.pomdp.num_observations, "observation")]
        return self._from_state_weights(b[None].expand(belief.num_nodes, -1), belief.counts, w)

    def _from_state_weights(self, state_weights: Tensor, counts: Tensor, weights: Tensor) -> HyperBelief:
        """Cross each hyperstate's counts with a fresh state distribution ``(N, S)``, merge, prune."""
        n, k = weights.shape
        s = self.pomdp.num_states
        joint = weights[:, :, None] * state_weights[:, None, :]  # (N, K, S)
        states = torch.arange(s, device=joint.device).expand(n, k, s)
        cnt = counts[:, :, None, :].expand(n, k, s, self.num_cells)
        total = joint.sum((1, 2))
        if (total <= 0).any():
            raise ValueError("the first observation has probability 0 under the initial belief")
        return self._merge_prune(joint.reshape(n, k * s) / total[:, None], states.reshape(n, k * s),
                                 cnt.reshape(n, k * s, self.num_cells))

    @staticmethod
    def _index(value, size: int, what: str) -> int:
        value = int(value)
        if not 0 <= value < size:
            raise ValueError(f"{what} {value} out of range 0..{size - 1}")
        return value

    # ------------------------------------------------------------------ expected parameters
    def _phi(self, counts: Tensor) -> tuple[Tensor, Tensor]:
        phi = self.alpha + counts.to(self.alpha.dtype)
        return phi, phi @ self.membership  # (..., U), (..., R)

    def _predict(self, belief: HyperBelief, action: Tensor, observation: Tensor | None):
        """Expected ``T_phi(a, s_k, s')`` and, when ``observation`` is given, ``O_phi(a, s', o)``.

        ``action``, ``observation``: LongTensors of shape ``(N,)``. Returns tensors ``(N, K, S)``
        plus the cell indices (``-1`` for known rows) of the transition and observation counts."""
        T, O = self.pomdp.transition, self.pomdp.observation
        n, k = belief.weights.shape
        s_count = self.pomdp.num_states
        a = action[:, None].expand(n, k)
        s = belief.states
        phi, rowsum = self._phi(belief.counts)  # (N, K, U), (N, K, R)
        t_cell = self.t_cell[a, s]  # (N, K, S)
        t_row = self.t_row[a, s]  # (N, K)
        t_hat = T[a, s]
        if self.num_cells:
            unknown = t_row >= 0
            num = torch.gather(phi, 2, t_cell.clamp(min=0))
            den = torch.gather(rowsum, 2, t_row.clamp(min=0)[..., None])
            t_hat = torch.where(unknown[..., None], num / den, t_hat)
        if observation is None:
            return t_hat, None, t_cell, None
        o_cell = self.o_cell[action, :, observation][:, None, :].expand(n, k, s_count)  # (N, K, S)
        o_row = self.o_row[action][:, None, :].expand(n, k, s_count)
        o_hat = O[action, :, observation][:, None, :].expand(n, k, s_count)
        if self.num_cells:
            unknown = o_row >= 0
            num = torch.gather(phi, 2, o_cell.clamp(min=0))
            den = torch.gather(rowsum, 2, o_row.clamp(min=0))
            o_hat = torch.where(unknown, num / den, o_hat)
        return t_hat, o_hat, t_cell, o_cell

    def observation_probabilities(self, belief: HyperBelief, action: Tensor) -> Tensor:
        """``P(o | b, a)`` for every observation, shape ``(N, O)`` (terminal hyperstates excluded)."""
        action = self._actions(action, belief.num_nodes)
        t_hat, _, _, _ = self._predict(belief, action, None)
        o_hat = self.observation_probabilities_per_state(belief, action)
        return torch.einsum("nk,nks,nkso->no", self._alive(belief), t_hat, o_hat)

    def expected_reward(self, belief: HyperBelief, action: Tensor) -> Tensor:
        """``sum_k w_k E[R(a, s_k, s', o) | phi_k]``, shape ``(N,)`` (terminal hyperstates earn 0)."""
        action = self._actions(action, belief.num_nodes)
        w = self._alive(belief)
        a = action[:, None].expand_as(belief.states)
        if not self.pomdp.reward_depends_on_outcome:
            r = self.pomdp.expected_reward[a, belief.states]  # (N, K)
            return (w * r).sum(-1)
        t_hat, _, _, _ = self._predict(belief, action, None)
        full = self._full_reward[a, belief.states]  # (N, K, S, O)
        probs = self.observation_probabilities_per_state(belief, action)  # (N, K, S, O)
        return torch.einsum("nk,nks,nkso,nkso->n", w, t_hat, probs, full)

    def observation_probabilities_per_state(self, belief: HyperBelief, action: Tensor) -> Tensor:
        """``O_phi(a, s', o)`` per hyperstate, shape ``(N, K, S, O)``."""
        action = self._actions(action, belief.num_nodes)
        n, k = belief.weights.shape
        O = self.pomdp.observation
        o_hat = O[action][:, None].expand(n, k, -1, -1)
        if not self.num_cells:
            return o_hat
        phi, rowsum = self._phi(belief.counts)
        o_row = self.o_row[action]
        o_cell = self.o_cell[action][:, None].expand(n, k, -1, -1)
        num = torch.gather(phi[:, :, None, :].expand(-1, -1, o_cell.shape[2], -1), 3, o_cell.clamp(min=0))
        den = torch.gather(rowsum, 2, o_row.clamp(min=0)[:, None, :].expand(n, k, -1))
        return torch.where((o_row >= 0)[:, None, :, None], num / den[..., None], o_hat)

    def _actions(self, action, n: int) -> Tensor:
        action = torch.as_tensor(action, dtype=torch.long, device=self.pomdp.device).expand(n)
        if (action < 0).any() or (action >= self.pomdp.num_actions).any():
            raise ValueError(f"action out of range 0..{self.pomdp.num_actions - 1}: {action.tolist()}")
        return action

    def _alive(self, belief: HyperBelief) -> Tensor:
        """Weights with terminal hyperstates zeroed (they act no more)."""
        return torch.where(self.pomdp.terminal[belief.states], torch.zeros_like(belief.weights), belief.weights)

    # ------------------------------------------------------------------ update
    def step(self, belief: HyperBelief, action: int | Tensor, observation: int | Tensor,
             reward: float | Tensor | None = None, normalise: bool = True,
             prune: bool = True) -> tuple[HyperBelief, Tensor]:
        """The BAPOMDP belief update of every node for ``action`` and ``observation``.

        ``b'(s', phi') ∝ sum_s b(s, phi) T_phi(a, s, s') O_phi(a, s', o) [R(a, s, s', o) = r]``
        (Ross et al. 2007, eq. 3), merged over equal hyperstates and pruned to the
        ``max_hyperstates`` most probable (when ``prune``). Hyperstates in terminal states are
        dropped first: an agent that still acts is not in one.

        Parameters
        ----------
        belief : HyperBelief with ``N`` nodes
        action, observation : int or LongTensor of shape ``(N,)``
        reward : float or Tensor of shape ``(N,)``, optional (used when ``condition_on_reward``)

        Returns
        -------
        (belief, probability): the updated nodes and ``P(o [, r] | b, a)`` of shape ``(N,)``;
        a node whose observation is impossible gets probability 0 and an all-zero row.
        """
        n, k = belief.weights.shape
        dev = self.pomdp.device
        action = self._actions(action, n)
        observation = torch.as_tensor(observation, dtype=torch.long, device=dev).expand(n)
        if (observation < 0).any() or (observation >= self.pomdp.num_observations).any():
            raise ValueError(f"observation out of range 0..{self.pomdp.num_observations - 1}: {observation.tolist()}")
        s_count, u = self.pomdp.num_states, self.num_cells
        t_hat, o_hat, t_cell, o_cell = self._predict(belief, action, observation)
        w = self._alive(belief)
        joint = w[:, :, None] * t_hat * o_hat  # (N, K, S)
        if reward is not None and self.condition_on_reward:
            r = torch.as_tensor(reward, dtype=joint.dtype, device=dev).expand(n)
            a = action[:, None, None]
            rew = self._full_reward[a, belief.states[..., None], torch.arange(s_count, device=dev),
                                    observation[:, None, None]]  # (N, K, S)
            match = (rew - r[:, None, None]).abs() <= 1e-9 * (1 + r.abs()[:, None, None])
            joint = joint * match
        prob = joint.sum((1, 2))
        # New counts: add one at the transition cell and at the observation cell (when unknown).
        inc = torch.zeros(n, k, s_count, u + 1, dtype=torch.long, device=dev)
        ones = torch.ones(n, k, s_count, 1, dtype=torch.long, device=dev)
        inc.scatter_add_(3, torch.where(t_cell >= 0, t_cell, u)[..., None], ones)
        inc.scatter_add_(3, torch.where(o_cell >= 0, o_cell, u)[..., None], ones)
        counts = belief.counts[:, :, None, :] + inc[..., :u]
        states = torch.arange(s_count, device=dev).expand(n, k, s_count)
        weights = joint.reshape(n, k * s_count)
        if normalise:
            weights = weights / torch.where(prob > 0, prob, torch.ones_like(prob))[:, None]
        out = self._merge_prune(weights, states.reshape(n, k * s_count), counts.reshape(n, k * s_count, u),
                                prune=prune, renormalise=normalise)
        return out, prob

    def update(self, belief: HyperBelief, action: int, observation: int, reward: float | None = None) -> HyperBelief:
        """:meth:`step` for one belief; ``ValueError`` when the observation is impossible."""
        new, prob = self.step(belief, action, observation, reward)
        if (prob <= 0).any():
            raise ValueError(
                f"observation {observation} (reward {reward}) has probability 0 after action {action} "
                f"under every hyperstate of the belief"
            )
        return new

    def _merge_prune(self, weights: Tensor, states: Tensor, counts: Tensor, prune: bool = True,
                     renormalise: bool = True) -> HyperBelief:
        """Merge equal hyperstates of each node, keep the ``K`` most probable, pad to a tensor.

        ``weights`` ``(N, M)``, ``states`` ``(N, M)``, ``counts`` ``(N, M, U)``. Ties are broken
        by the lexicographic order of ``(state, counts)``, so the result is deterministic."""
        n, m = weights.shape
        dev = weights.device
        node = torch.arange(n, device=dev)[:, None].expand(n, m)
        keep = weights > 0
        if not keep.any():
            return HyperBelief(torch.zeros(n, 1, dtype=weights.dtype, device=dev),
                               torch.zeros(n, 1, dtype=torch.long, device=dev), self._empty_counts(n, 1))
        keys = torch.cat([node[keep][:, None], states[keep][:, None], counts[keep]], dim=1)
        uniq, inverse = torch.unique(keys, dim=0, return_inverse=True)
        merged = torch.zeros(uniq.shape[0], dtype=weights.dtype, device=dev).index_add_(0, inverse, weights[keep])
        unode = uniq[:, 0]
        order = torch.sort(merged, descending=True, stable=True).indices
        order = order[torch.sort(unode[order], stable=True).indices]
        unode_sorted = unode[order]
        per_node = torch.bincount(unode_sorted, minlength=n)
        first = torch.cumsum(per_node, 0) - per_node
        rank = torch.arange(order.shape[0], device=dev) - first[unode_sorted]
        if prune and self.max_hyperstates is not None:
            sel = rank < self.max_hyperstates
            order, unode_sorted, rank = order[sel], unode_sorted[sel], rank[sel]
        width = int(rank.max().item()) + 1
        w_out = torch.zeros(n, width, dtype=weights.dtype, device=dev)
        s_out = torch.zeros(n, width, dtype=torch.long, device=dev)
        c_out = self._empty_counts(n, width)
        w_out[unode_sorted, rank] = merged[order]
        s_out[unode_sorted, rank] = uniq[order, 1]
        c_out[unode_sorted, rank] = uniq[order, 2:]
        if renormalise:
            tot = w_out.sum(1, keepdim=True)
            w_out = w_out / torch.where(tot > 0, tot, torch.ones_like(tot))
        return HyperBelief(w_out, s_out, c_out)

    # ------------------------------------------------------------------ summaries
    def state_marginal(self, belief: HyperBelief) -> Tensor:
        """``P(s | b)``, shape ``(N, S)``."""
        out = torch.zeros(belief.num_nodes, self.pomdp.num_states, dtype=belief.weights.dtype, device=belief.weights.device)
        return out.scatter_add_(1, belief.states, belief.weights)

    def expected_parameters(self, belief: HyperBelief, node: int = 0) -> tuple[Tensor, Tensor]:
        """Posterior-mean ``(T, O)`` of shapes ``(A, S, S)`` and ``(A, S, O)`` under node ``node``:
        the mixture of the hyperstates' Dirichlet means, known rows as given."""
        T = self.pomdp.transition.clone()
        O = self.pomdp.observation.clone()
        if not self.num_cells:
            return T, O
        w = belief.weights[node]
        phi, rowsum = self._phi(belief.counts[node])  # (K, U), (K, R)
        mean = phi / rowsum[:, self.cell_row]  # (K, U)
        cell_mean = (w[:, None] * mean).sum(0) / w.sum()
        for idx, (kind, a, s, j) in enumerate(self.cells):
            (T if kind == "T" else O)[a, s, j] = cell_mean[idx]
        return T, O

    def expected_model(self, belief: HyperBelief, node: int = 0) -> TabularPOMDP:
        """The posterior-mean model as a :class:`TabularPOMDP` (e.g. to plan in or to score)."""
        T, O = self.expected_parameters(belief, node)
        return self.pomdp.replace(transition=T, observation=O, name=self.pomdp.name + "-bapomdp-mean")


class BAPOMDPAgent:
    """An :class:`ignota.models.pomdp.Agent` that keeps a hyperstate belief across episodes and
    acts by ``choose(belief) -> action`` (e.g. :class:`ignota.policies.BAPOMDPLookahead`).

    Call :meth:`end_episode` after each episode so that the next :meth:`reset` carries the
    counts over (``terminated`` conditions on the episode having ended in a terminal state)."""

    def __init__(self, model: BayesAdaptivePOMDP, choose: Callable[[HyperBelief], int | Tensor]):
        self.model = model
        self.choose = choose
        self.belief: HyperBelief | None = None
        self._terminated = False

    def reset(self, observation: int, generator: torch.Generator) -> None:
        if self.belief is None:
            self.belief = self.model.initial_belief(observation)
        else:
            self.belief = self.model.restart(self.belief, observation, terminated=self._terminated)
        self._terminated = False

    def end_episode(self, terminated: bool) -> None:
        self._terminated = bool(terminated)

    def act(self, generator: torch.Generator) -> int:
        return int(self.choose(self.belief))

    def observe(self, action: int, observation: int, reward: float) -> None:
        self.belief = self.model.update(self.belief, action, observation, reward)
