"""Exact value of a finite state controller in a known POMDP (thesis 4.4, 5.3.1).

The controller and the world together form a Markov chain on pairs ``(s, m)`` of world state
and internal state. With ``mu_a[m, a]`` and ``mu_c[m, o, m']`` (see :mod:`ignota.policies.fsc`),

``P[(s, m), (s', m')] = sum_a mu_a[m, a] T[a, s, s'] (1 - terminal[s']) sum_o O[a, s', o] mu_c[m, o, m']``

``r[(s, m)] = sum_a mu_a[m, a] R[a, s]``  (``R[a, s]`` the expected reward of the step, including
the step that enters a terminal state), and the value is ``V = (I - gamma P)^{-1} r``, or, with a
step limit ``H`` (the thesis' episodes stop after 1000 steps), ``V_H = sum_{k<H} (gamma P)^k r``.
The value of the controller is ``sum_s b0(s) V[s, m_0]``, zero from a terminal start state.

Everything is torch, so autograd through the solve gives the exact policy gradient (used to test
GAPS, :mod:`ignota.policies.gaps`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ignota.models import TabularPOMDP

from .fsc import FSC, FSCPopulation

__all__ = ["chain_matrices", "never_ending", "fsc_state_values", "fsc_value", "population_values"]


def chain_matrices(pomdp: TabularPOMDP, mu_a: Tensor, mu_c: Tensor) -> tuple[Tensor, Tensor]:
    """The joint chain's sub-stochastic matrix and reward vector.

    Parameters
    ----------
    mu_a : Tensor, shape ``(N, A)``
    mu_c : Tensor, shape ``(N, O, N)``

    Returns
    -------
    (P, r) of shapes ``(S * N, S * N)`` and ``(S * N,)``, index ``s * N + m``; transitions into
    terminal states are dropped (the episode ends there), rows of terminal states are zero.
    """
    n, a = mu_a.shape
    if a != pomdp.num_actions or mu_c.shape != (n, pomdp.num_observations, n):
        raise ValueError(f"controller shapes mu_a {tuple(mu_a.shape)}, mu_c {tuple(mu_c.shape)} do not fit "
                         f"A={pomdp.num_actions}, O={pomdp.num_observations}")
    dtype, device = mu_a.dtype, mu_a.device
    T = pomdp.transition.to(dtype=dtype, device=device)
    O = pomdp.observation.to(dtype=dtype, device=device)
    alive = (~pomdp.terminal).to(dtype=dtype, device=device)
    R = pomdp.expected_reward.to(dtype=dtype, device=device) * alive[None, :]
    kernel = T[:, :, :, None] * (O * alive[None, :, None])[:, None, :, :]  # (A, S, S', O)
    x = torch.einsum("ma,asto->msto", mu_a, kernel)
    p = torch.einsum("msto,mon->smtn", x, mu_c) * alive[:, None, None, None]
    s = pomdp.num_states
    r = torch.einsum("ma,as->sm", mu_a, R)
    return p.reshape(s * n, s * n), r.reshape(s * n)


def never_ending(pomdp: TabularPOMDP, mu_a: Tensor, p: Tensor) -> Tensor:
    """``bad[x]``, shape ``(S * N,)``: true where, from pair ``x``, the chain reaches with positive
    probability a closed set of pairs it never leaves (no terminal state, no discount), so that
    an undiscounted episode does not end with probability one and the infinite-horizon value is
    undefined. Decided on the graph of ``P > 0`` (exact: a probability of 1e-13 is an edge), not
    on a condition number, so slow but certain termination is not mistaken for none."""
    n = p.shape[0]
    if pomdp.discount < 1.0:
        return torch.zeros(n, dtype=torch.bool, device=p.device)
    edges = (p.detach() > 0).cpu()
    # a pair can end in one step when an action of positive probability can enter a terminal state
    T = pomdp.transition.detach().to("cpu", torch.float64)
    into_terminal = (T * pomdp.terminal.to("cpu", torch.float64)[None, None, :]).sum(-1) > 0  # (A, S)
    can_end = ((mu_a.detach().cpu()[:, :, None] > 0) & into_terminal[None]).any(1).T.reshape(n)  # (S * N,)
    can_end |= pomdp.terminal.cpu().repeat_interleave(mu_a.shape[0])  # terminal pairs: value 0, already ended
    # pairs that can reach a leaking row (backward closure)
    reach = can_end.clone()
    while True:
        grown = reach | (edges & reach[None, :]).any(1)
        if bool((grown == reach).all()):
            break
        reach = grown
    # pairs that can reach a pair that cannot end
    bad = ~reach
    while True:
        grown = bad | (edges & bad[None, :]).any(1)
        if bool((grown == bad).all()):
            break
        bad = grown
    return bad.to(p.device)


def fsc_state_values(pomdp: TabularPOMDP, mu_a: Tensor, mu_c: Tensor, horizon: int | None = None) -> Tensor:
    """``V[s, m]``, shape ``(S, N)``: expected (discounted) return from world state ``s`` with
    internal state ``m`` before the first action, by the linear solve (``horizon=None``) or by
    ``horizon`` Bellman backups (episodes cut after ``horizon`` actions).

    With ``horizon=None`` and no discount, pairs from which the episode does not end with
    probability one (:func:`never_ending`) get ``nan``; the others are solved exactly, however
    slowly they end (one step of iterative refinement keeps ill-conditioned systems accurate)."""
    p, r = chain_matrices(pomdp, mu_a, mu_c)
    gamma = pomdp.discount
    if horizon is None:
        bad = never_ending(pomdp, mu_a, p)
        good = torch.nonzero(~bad).squeeze(-1)
        v = torch.full_like(r, float("nan"))
        if good.numel():
            sub = p[good][:, good]
            system = torch.eye(good.numel(), dtype=p.dtype, device=p.device) - gamma * sub
            rhs = r[good]
            x = torch.linalg.solve(system, rhs)
            x = x + torch.linalg.solve(system, rhs - system @ x)  # one refinement step
            v = v.index_put((good,), x)
    else:
        if horizon < 0:
            raise ValueError(f"horizon must be non-negative, got {horizon}")
        v = torch.zeros_like(r)
        gp = gamma * p
        for _ in range(int(horizon)):
            v = r + gp @ v
    return v.reshape(pomdp.num_states, mu_a.shape[0])


def fsc_value(pomdp: TabularPOMDP, fsc: FSC, horizon: int | None = None) -> Tensor:
    """The exact value ``sum_s b0(s) V[s, m_0]`` of ``fsc`` (a 0-dim tensor, differentiable in the
    controller's weights). ``horizon=None`` solves the linear system (infinite horizon);
    an integer ``H`` gives the value of episodes cut after ``H`` actions, which is what a Monte
    Carlo estimate with step limit ``H`` estimates."""
    mu_a, mu_c = fsc()
    v = fsc_state_values(pomdp, mu_a, mu_c, horizon)
    b0 = pomdp.initial_belief.to(dtype=v.dtype, device=v.device)
    start = v[:, fsc.initial_state]
    live = b0 > 0
    if horizon is None and bool(torch.isnan(start[live]).any()):
        s = int(torch.nonzero(live & torch.isnan(start))[0, 0])
        raise ValueError(f"the controller does not reach a terminal state with probability one (from world state "
                         f"{s} with internal state {fsc.initial_state} it can enter a set of states it never leaves, "
                         f"and the task is undiscounted); pass horizon=<step limit> for the truncated value")
    return (b0[live] * start[live]).sum()


def population_values(pomdp: TabularPOMDP, population: FSCPopulation, horizon: int | None = None) -> Tensor:
    """Exact values of every member, shape ``(P,)`` (``nan`` where the solve is singular)."""
    out = []
    with torch.no_grad():
        for member in population.members():
            try:
                out.append(float(fsc_value(pomdp, member, horizon)))
            except ValueError:
                out.append(float("nan"))
    return torch.tensor(out, dtype=population.action_weights.dtype)
