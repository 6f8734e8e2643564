"""Depth-d lookahead over Bayes-adaptive POMDP beliefs (thesis 6.4.1; Ross et al. 2007, sec. 4).

The search tree alternates actions and observations; every node holds a hyperstate belief
(:class:`ignota.inference.bapomdp.HyperBelief`) updated by the BAPOMDP belief update, with the
same Most Probable pruning as the agent's own belief. Values are backed up as

    V_0(b) = 0,   V_d(b) = max_a [ R(b, a) + gamma sum_o P(o | b, a) V_{d-1}(b^{a,o}) ],

with ``R(b, a) = sum_k w_k E[R(a, s_k, s', o) | phi_k]`` (the known reward, expected under the
hyperstate's posterior-mean model when it depends on the outcome). Terminal hyperstates earn
nothing further. The tree is expanded one level at a time: all beliefs of a level are updated
in one batched call, and observations of probability zero are not expanded.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ignota.inference.bapomdp import BayesAdaptivePOMDP, HyperBelief

__all__ = ["BAPOMDPLookahead"]


class BAPOMDPLookahead:
    """Choose actions by depth-``depth`` lookahead over hyperstate beliefs.

    Parameters
    ----------
    model : BayesAdaptivePOMDP
    depth : int >= 1, the number of actions looked ahead (3 for Tiger in the thesis)
    discount : float, optional (default ``model.pomdp.discount``)

    Notes
    -----
    Calling the object on a one-node belief returns the greedy action (ties: lowest index).
    """

    def __init__(self, model: BayesAdaptivePOMDP, depth: int = 3, discount: float | None = None):
        if not isinstance(model, BayesAdaptivePOMDP):
            raise TypeError(f"model must be a BayesAdaptivePOMDP, got {type(model).__name__}")
        if not isinstance(depth, int) or depth < 1:
            raise ValueError(f"depth must be a positive int, got {depth!r}")
        self.model = model
        self.depth = depth
        self.discount = model.pomdp.discount if discount is None else float(discount)
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"discount must lie in [0, 1], got {self.discount}")

    def q_values(self, belief: HyperBelief) -> Tensor:
        """``Q_d(b, a)`` for each node and action, shape ``(N, A)``."""
        m = self.model
        A, O = m.pomdp.num_actions, m.pomdp.num_observations
        dev = m.pomdp.device
        levels: list[tuple[Tensor, Tensor, Tensor]] = []  # per level: rewards (N, A), probs (N, A, O), child index (N, A, O)
        nodes = belief
        for level in range(self.depth):
            n = nodes.num_nodes
            rep = _repeat(nodes, A)
            actions = torch.arange(A, device=dev).repeat(n)
            rewards = m.expected_reward(rep, actions).reshape(n, A)
            if level == self.depth - 1:
                levels.append((rewards, None, None))
                break
            rep = _repeat(nodes, A * O)
            acts = torch.arange(A, device=dev).repeat_interleave(O).repeat(n)
            obs = torch.arange(O, device=dev).repeat(n * A)
            children, probs = m.step(rep, acts, obs)
            probs = probs.reshape(n, A, O)
            live = probs.reshape(-1) > 0
            child_index = torch.full((n * A * O,), -1, dtype=torch.long, device=dev)
            child_index[live] = torch.arange(int(live.sum()), device=dev)
            levels.append((rewards, probs, child_index.reshape(n, A, O)))
            if not live.any():
                break
            nodes = HyperBelief(children.weights[live], children.states[live], children.counts[live])
        value_next = None
        q = None
        for rewards, probs, child_index in reversed(levels):
            q = rewards.clone()
            if probs is not None and value_next is not None:
                v = torch.where(child_index >= 0, value_next[child_index.clamp(min=0)], torch.zeros_like(probs))
                q = q + self.discount * (probs * v).sum(-1)
            value_next = q.max(-1).values
        return q

    def value(self, belief: HyperBelief) -> Tensor:
        """``V_d(b)`` of each node, shape ``(N,)``."""
        return self.q_values(belief).max(-1).values

    def __call__(self, belief: HyperBelief) -> int:
        if belief.num_nodes != 1:
            raise ValueError(f"choose an action for one belief at a time, got {belief.num_nodes} nodes")
        return int(torch.argmax(self.q_values(belief)[0]))


def _repeat(belief: HyperBelief, times: int) -> HyperBelief:
    """Each node repeated ``times`` times in a row (node-major)."""
    return HyperBelief(
        belief.weights.repeat_interleave(times, 0),
        belief.states.repeat_interleave(times, 0),
        belief.counts.repeat_interleave(times, 0),
    )
