"""Depth-d lookahead search from a belief (thesis 2.6.4, Function ``lookaheadSearch``).

``Q_d(b, a) = rho(b, a) + gamma sum_o P(o | b, a) V_{d-1}(SE(b, a, o))``,
``V_d(b) = max_a Q_d(b, a)``, ``V_0 = leaf`` (zero in the thesis; a lower bound such as
:class:`~ignota.policies.alpha_vectors.AlphaVectors` or an upper bound such as the MDP or QMDP
value can be plugged in, as HSVI does). The thesis' pseudo-code sums the children's values
without the weight ``P(o | b, a)`` (and collects the children in a set, so that two
observations leading to the same belief count once); both are corrected here (see
docs/deviations.md).

The tree is built level by level as one batch in torch: all ``(node, action, observation)``
successors of a level in one ``einsum``, branches of probability zero dropped, and (by default)
identical beliefs of a level merged, so that the work is the number of *distinct* reachable
beliefs rather than ``(A O)^d``. Values are then propagated up with ``scatter_add``.
Terminal states end the episode: successors carry no terminal mass, and a branch that
terminates contributes only its immediate reward.
"""

from __future__ import annotations

from typing import Callable, Union

import torch
from torch import Tensor

from ignota.models import TabularPOMDP

from .alpha_vectors import AlphaVectors
from .belief_mdp import BeliefMDP, live_belief

__all__ = ["lookahead", "LookaheadPolicy", "Leaf"]

Leaf = Union[None, float, Tensor, AlphaVectors, Callable[[Tensor], Tensor]]
"""A leaf value: None (zero, as in the thesis), a constant, a vector ``v`` ``(S,)`` (``b . v``,
e.g. MDP values: an upper bound), a ``(A, S)`` matrix ``Q`` (``max_a b . Q[a]``, e.g. QMDP),
:class:`AlphaVectors`, or a callable mapping normalised beliefs ``(N, S)`` to values ``(N,)``."""


def _last_q(model: BeliefMDP, beliefs: Tensor, leaf: Leaf) -> Tensor:
    """``Q_1(b, a) = rho(b, a) + gamma sum_o P(o | b, a) leaf(SE(b, a, o))`` for ``beliefs``
    ``(N, S)``, shape ``(N, A)``. Linear, QMDP and alpha-vector leaves are positively homogeneous,
    so they are evaluated on the unnormalised successors directly (no normalising, no merging:
    this level is the largest of the tree)."""
    q = model.immediate_reward(beliefs)
    if leaf is None:
        return q
    if isinstance(leaf, (int, float)):
        if float(leaf) == 0.0:
            return q
        cont = model.continue_probability(beliefs)  # (N, A), dense or sparse model
        return q + model.discount * float(leaf) * cont
    tau = model.successors(beliefs)  # (N, A, O, S)
    if isinstance(leaf, AlphaVectors):
        future = leaf.values(tau)
    elif isinstance(leaf, Tensor):
        v = leaf.to(dtype=beliefs.dtype, device=beliefs.device)
        if v.dim() == 1:
            future = tau @ v
        elif v.dim() == 2:
            future = (tau @ v.T).max(-1).values
        else:
            raise ValueError(f"a tensor leaf must have shape (S,) or (A, S), got {tuple(v.shape)}")
    elif callable(leaf):
        prob = tau.sum(-1)
        flat = torch.nonzero(prob.reshape(-1) > 1e-15).squeeze(1)
        b = tau.reshape(-1, tau.shape[-1])[flat]
        pf = prob.reshape(-1)[flat]
        out = torch.as_tensor(leaf(b / pf.unsqueeze(1)), dtype=beliefs.dtype, device=beliefs.device)
        if out.shape != pf.shape:
            raise ValueError(f"leaf callable returned shape {tuple(out.shape)}, expected ({pf.shape[0]},)")
        future = torch.zeros(prob.numel(), dtype=beliefs.dtype, device=beliefs.device)
        future[flat] = pf * out
        future = future.reshape(prob.shape)
    else:
        raise TypeError(f"leaf must be None, a number, a tensor, AlphaVectors or a callable, got {type(leaf).__name__}")
    return q + model.discount * future.sum(-1)


def _merge_identical(beliefs: Tensor) -> tuple[Tensor, Tensor]:
    """Distinct rows of ``beliefs`` ``(N, S)`` (equal after rounding to 1e-10) and the index of
    each row's representative. Rows are hashed to one int64 (wrapping multiply-add with fixed
    odd multipliers) so that ``torch.unique`` sorts scalars; a second hash (the multipliers
    reversed) detects collisions, and then the exact row-wise ``unique`` is used."""
    key = torch.round(beliefs * 1e10).to(torch.int64)
    mult = _HASH.get((key.shape[1], key.device))
    if mult is None:
        g = torch.Generator().manual_seed(12345)
        mult = (torch.randint(1, 2**62, (key.shape[1],), generator=g) * 2 + 1).to(key.device)
        _HASH[(key.shape[1], key.device)] = mult
    h = (key * mult).sum(1)
    uniq, inverse = torch.unique(h, return_inverse=True)
    first = torch.full((uniq.shape[0],), beliefs.shape[0], dtype=torch.long, device=beliefs.device)
    first.scatter_reduce_(0, inverse, torch.arange(beliefs.shape[0], device=beliefs.device), reduce="amin")
    h2 = (key * mult.flip(0)).sum(1)
    if not torch.equal(h2[first][inverse], h2):  # a collision: fall back to exact rows
        _, inverse = torch.unique(key, dim=0, return_inverse=True)
        first = torch.full((int(inverse.max()) + 1,), beliefs.shape[0], dtype=torch.long, device=beliefs.device)
        first.scatter_reduce_(0, inverse, torch.arange(beliefs.shape[0], device=beliefs.device), reduce="amin")
    return beliefs[first], inverse


_HASH: dict = {}


def lookahead(
    model: BeliefMDP,
    belief: Tensor,
    depth: int,
    leaf: Leaf = None,
    merge: bool = True,
    max_nodes: int = 5_000_000,
) -> Tensor:
    """Q-values ``Q_depth(b, a)`` at one belief by exhaustive depth-``depth`` expansion.

    Parameters
    ----------
    model : BeliefMDP
    belief : Tensor, shape ``(S,)``, with no mass on terminal states (see
        :func:`~ignota.policies.belief_mdp.live_belief`)
    depth : int >= 1, the number of actions looked ahead
    leaf : the value at the leaves (see :data:`Leaf`)
    merge : merge identical beliefs within a level (exact: equal beliefs have equal values)
    max_nodes : raise ``ValueError`` if a level would hold more beliefs than this

    Returns
    -------
    Tensor, shape ``(A,)``
    """
    if int(depth) != depth or depth < 1:
        raise ValueError(f"depth must be a positive integer, got {depth}")
    n_a, n_o, n_s = model.num_actions, model.num_observations, model.num_states
    b = torch.as_tensor(belief, dtype=model.dtype, device=model.device).reshape(1, n_s)
    levels: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []  # (beliefs, flat index, prob, child)
    current = b
    for _ in range(depth - 1):
        tau = model.successors(current)  # (N, A, O, S)
        prob = tau.sum(-1).reshape(-1)  # (N*A*O,)
        flat = torch.nonzero(prob > 1e-15).squeeze(1)
        children = tau.reshape(-1, n_s)[flat] / prob[flat].unsqueeze(1)
        if merge and children.shape[0] > 1:
            children, inverse = _merge_identical(children)
        else:
            inverse = torch.arange(children.shape[0], device=children.device)
        if children.shape[0] > max_nodes:
            raise ValueError(f"lookahead of depth {depth} reaches more than {max_nodes} distinct beliefs; "
                             "use a smaller depth or a larger max_nodes")
        levels.append((current, flat, prob[flat], inverse))
        current = children
    q = _last_q(model, current, leaf) if current.shape[0] else current.new_zeros(0, n_a)
    value = q.max(-1).values
    for parents, flat, prob, inverse in reversed(levels):
        n = parents.shape[0]
        future = torch.zeros(n * n_a * n_o, dtype=model.dtype, device=model.device)
        future[flat] = prob * value[inverse]
        q = model.immediate_reward(parents) + model.discount * future.reshape(n, n_a, n_o).sum(-1)
        value = q.max(-1).values
    return q[0]


class LookaheadPolicy:
    """Acts greedily on depth-``depth`` lookahead Q-values; ``policy.action`` plugs into
    ``ignota.models.BeliefAgent(pomdp, policy.action)``.

    Parameters
    ----------
    pomdp : TabularPOMDP
    depth : int >= 1
    leaf : see :data:`Leaf` (default zero, as in the thesis)
    merge : merge identical beliefs per level (exact, usually much faster)
    """

    def __init__(self, pomdp: TabularPOMDP, depth: int, leaf: Leaf = None, merge: bool = True):
        if int(depth) != depth or depth < 1:
            raise ValueError(f"depth must be a positive integer, got {depth}")
        self.pomdp = pomdp
        self.model = BeliefMDP.from_pomdp(pomdp)
        self.depth = int(depth)
        self.leaf = leaf
        self.merge = merge

    def q_values(self, belief: Tensor) -> Tensor:
        """``Q_depth(b, a)``, shape ``(A,)`` (terminal mass of ``belief`` is dropped first)."""
        return lookahead(self.model, live_belief(self.pomdp, belief), self.depth, self.leaf, self.merge)

    def value(self, belief: Tensor) -> float:
        return float(self.q_values(belief).max())

    def action(self, belief: Tensor) -> int:
        return int(self.q_values(belief).argmax())

    __call__ = action
