"""MDP value iteration, QMDP, and exact simulation of state-feedback (oracle) policies.

Thesis 2.4: ``oneValueIteration`` applies the Bellman backup (eq. 2.7)

    Q_t(a, s) = R[a, s] + gamma * sum_s' T[a, s, s'] V_{t-1}(s'),   V_t(s) = max_a Q_t(a, s),

``valueIteration`` repeats it from ``V_0 = 0`` until ``max_s |V_t(s) - V_{t-1}(s)| < epsilon``,
and the greedy policy is eq. 2.8. The model is a :class:`~ignota.models.TabularPOMDP` read as
an MDP (its hidden state taken as observed): ``transition[a, s, s']`` and
``expected_reward[a, s]``. Terminal states (the goal-attainment tasks of chapter 5) are
absorbing with value 0, so undiscounted episodic tasks (discount 1) are solved too, as
stochastic shortest-path problems; when some state cannot reach a terminal state the values
diverge, and the ``max_iterations`` guard says which states are to blame.

QMDP (Littman, Cassandra and Kaelbling 1995) acts in a POMDP by ``argmax_a sum_s b(s) Q(a, s)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ignota.models import TabularPOMDP

__all__ = [
    "ValueIterationResult",
    "NotConvergedError",
    "value_iteration",
    "policy_iteration",
    "mdp_upper_margin",
    "one_value_iteration",
    "evaluate_policy",
    "expected_return",
    "qmdp_action",
    "QMDPPolicy",
    "StatePolicyAgent",
    "OracleRollouts",
    "simulate_state_policy",
]


class NotConvergedError(RuntimeError):
    """Value iteration did not reach its stopping criterion within ``max_iterations``."""


@dataclass(frozen=True)
class ValueIterationResult:
    """The output of :func:`value_iteration`.

    Attributes
    ----------
    values : Tensor, shape ``(S,)``
        ``V_t``, zero at terminal states.
    q_values : Tensor, shape ``(A, S)``
        ``Q_t[a, s]``, zero at terminal states.
    policy : LongTensor, shape ``(S,)``
        the greedy action ``argmax_a Q_t[a, s]`` (eq. 2.8; the lowest index among ties).
    iterations : int
        the number of backups performed (``t``).
    converged : bool
        whether ``max_s |V_t - V_{t-1}| < epsilon`` was reached.
    residual : float
        the last ``max_s |V_t - V_{t-1}|``.
    discount : float
        the discount used.
    """

    values: Tensor
    q_values: Tensor
    policy: Tensor
    iterations: int
    converged: bool
    residual: float
    discount: float

    def action(self, belief: Tensor) -> int:
        """The QMDP action at one belief ``(S,)`` (at a one-hot belief, ``policy[s]``), so that
        ``ignota.models.BeliefAgent(pomdp, result)`` acts on a POMDP."""
        return int(qmdp_action(self.q_values, belief))


def _mdp_tensors(pomdp: TabularPOMDP, discount: float | None) -> tuple[Tensor, Tensor, Tensor, float]:
    if not isinstance(pomdp, TabularPOMDP):
        raise TypeError(f"expected a TabularPOMDP, got {type(pomdp).__name__}")
    gamma = pomdp.discount if discount is None else float(discount)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"discount must lie in [0, 1], got {gamma}")
    return pomdp.transition, pomdp.expected_reward, pomdp.terminal, gamma


def one_value_iteration(
    transition: Tensor, reward: Tensor, values: Tensor, discount: float, terminal: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """One Bellman backup (thesis ``oneValueIteration``, eq. 2.7-2.8), vectorised over states
    and actions.

    Parameters
    ----------
    transition : Tensor, shape ``(A, S, S)``
    reward : Tensor, shape ``(A, S)``
    values : Tensor, shape ``(S,)``, the ``t - 1`` step values
    discount : float
    terminal : BoolTensor, shape ``(S,)``, optional; these states get ``Q = V = 0``

    Returns
    -------
    (q_values ``(A, S)``, values ``(S,)``, policy ``(S,)`` long)
    """
    if transition.layout != torch.strided:  # a sparse model (TabularPOMDP.to_sparse)
        expanded = values.expand(transition.shape[0], -1).unsqueeze(-1)
        q = reward + discount * torch.bmm(transition, expanded).squeeze(-1)
    else:
        q = reward + discount * torch.einsum("ast,t->as", transition, values)
    if terminal is not None:
        q = q.masked_fill(terminal.unsqueeze(0), 0.0)
    v, pi = q.max(dim=0)
    return q, v, pi


def _cannot_reach_terminal(transition: Tensor, terminal: Tensor) -> list[int]:
    """States from which no policy reaches a terminal state with positive probability."""
    edges = (transition > 0).any(dim=0)  # (S, S): some action moves s to s'
    reach = terminal.clone()
    while True:
        new = reach | (edges & reach.unsqueeze(0)).any(dim=1)
        if bool((new == reach).all()):
            break
        reach = new
    return torch.nonzero(~reach).flatten().tolist()


def value_iteration(
    pomdp: TabularPOMDP,
    epsilon: float = 1e-10,
    max_iterations: int = 100_000,
    discount: float | None = None,
    initial_values: Tensor | None = None,
    raise_on_failure: bool = True,
) -> ValueIterationResult:
    """Value iteration on the MDP underlying ``pomdp`` (thesis ``valueIteration``, 2.4.2).

    Parameters
    ----------
    pomdp : TabularPOMDP
        read through ``transition`` ``(A, S, S)``, ``expected_reward`` ``(A, S)`` and
        ``terminal`` ``(S,)`` (absorbing, value 0).
    epsilon : float
        stop when ``max_s |V_t(s) - V_{t-1}(s)| < epsilon`` (the thesis' test; for discount
        ``gamma < 1`` the values are then within ``epsilon * gamma / (1 - gamma)`` of optimal).
    max_iterations : int
        give up after this many backups.
    discount : float, optional
        overrides ``pomdp.discount``; 1.0 is allowed for episodic tasks with terminal goals.
    initial_values : Tensor, shape ``(S,)``, optional
        ``V_0`` (default zeros, as in the thesis).
    raise_on_failure : bool
        raise :class:`NotConvergedError` when ``max_iterations`` is reached (default);
        otherwise return the last iterate with ``converged=False``.

    Returns
    -------
    ValueIterationResult
    """
    if not epsilon > 0:
        raise ValueError(f"epsilon must be positive, got {epsilon}")
    if int(max_iterations) < 1:
        raise ValueError(f"max_iterations must be at least 1, got {max_iterations}")
    T, R, terminal, gamma = _mdp_tensors(pomdp, discount)
    if initial_values is None:
        v = torch.zeros(pomdp.num_states, dtype=pomdp.dtype, device=pomdp.device)
    else:
        v = torch.as_tensor(initial_values, dtype=pomdp.dtype, device=pomdp.device)
        if v.shape != (pomdp.num_states,):
            raise ValueError(f"initial_values must have shape (S={pomdp.num_states},), got {tuple(v.shape)}")
        v = v.masked_fill(terminal, 0.0)
    residual = float("inf")
    for t in range(1, int(max_iterations) + 1):
        q, v_new, pi = one_value_iteration(T, R, v, gamma, terminal)
        residual = float((v_new - v).abs().max())
        v = v_new
        if residual < epsilon:
            return ValueIterationResult(v, q, pi, t, True, residual, gamma)
        if not math.isfinite(residual):
            break
    if raise_on_failure:
        hint = ""
        if gamma >= 1.0:
            stuck = _cannot_reach_terminal(T, terminal)
            if stuck:
                names = [pomdp.state_names[s] for s in stuck[:10]]
                hint = (f"; with discount 1 every state must be able to reach a terminal state, but "
                        f"{len(stuck)} cannot (e.g. {', '.join(names)}): use a discount below 1")
            else:
                hint = ("; with discount 1 the values converge only if every policy that never reaches "
                        "a terminal state has total reward -infinity; use a discount below 1")
        raise NotConvergedError(
            f"value iteration on {pomdp.name!r} did not converge in {t} iterations: "
            f"max |V_t - V_t-1| = {residual:.6g}, epsilon = {epsilon:g}, discount = {gamma:g}{hint}"
        )
    return ValueIterationResult(v, q, pi, t, False, residual, gamma)


def policy_iteration(pomdp: TabularPOMDP, discount: float | None = None, max_iterations: int = 1000,
                     deadline: float | None = None) -> ValueIterationResult:
    """Howard's policy iteration on the MDP underlying ``pomdp`` (thesis 2.4): evaluate the
    greedy policy exactly by a linear solve (:func:`evaluate_policy`), improve it, repeat until
    it is stable. Unlike :func:`value_iteration` its cost does not grow as the discount nears 1
    (0.99999 takes as few iterations as 0.95), so it is the MDP bound of the planners.

    Needs a discount below 1 (with discount 1 a policy that never terminates is singular: use
    :func:`value_iteration`). ``deadline`` (a :func:`time.perf_counter` value) stops early with
    the current policy's values (``converged`` False). ``residual`` is the Bellman residual
    ``max_s |(HV)(s) - V(s)|`` of the values returned, so that ``V* <= V + residual / (1 - gamma)``
    whatever happened (:func:`mdp_upper_margin`).
    """
    import time

    T, R, terminal, gamma = _mdp_tensors(pomdp, discount)
    if not gamma < 1.0:
        raise ValueError("policy iteration needs a discount below 1; use value_iteration for discount 1")
    policy = R.argmax(0)  # greedy on the immediate reward
    v = evaluate_policy(pomdp, policy, gamma)
    converged = False
    t = 0
    for t in range(1, int(max_iterations) + 1):
        q, _, greedy = one_value_iteration(T, R, v, gamma, terminal)
        # switch only where the greedy action is better by more than rounding, so ties never cycle
        current = q.gather(0, policy.unsqueeze(0)).squeeze(0)
        better = q.max(0).values > current + 1e-12 * (1.0 + current.abs())
        if not bool(better.any()):
            converged = True
            break
        policy = torch.where(better, greedy, policy)
        v = evaluate_policy(pomdp, policy, gamma)
        if deadline is not None and time.perf_counter() > deadline:
            break
    q, hv, _ = one_value_iteration(T, R, v, gamma, terminal)
    residual = float((hv - v).abs().max())
    return ValueIterationResult(v, q, q.argmax(0), t, converged, residual, gamma)


def mdp_upper_margin(result: ValueIterationResult) -> float:
    """How much to add to ``result.values`` (and ``q_values``) for an upper bound on the
    optimal MDP values, converged or not: ``||V* - V|| <= ||HV - V|| / (1 - gamma)`` for the
    Bellman operator ``H`` and ``V`` the values returned; the Q-values ``Q = R + gamma T V`` are
    within ``gamma`` times that of ``Q*``. For a value-iteration result ``Q`` is ``H`` of the
    previous iterate, so the last residual (``V_t - V_{t-1}``) gives ``gamma r / (1 - gamma)``
    (the two agree up to one more backup)."""
    gamma = result.discount
    if not gamma < 1.0:
        return 0.0 if result.converged else float("inf")
    return result.residual / (1.0 - gamma)


def evaluate_policy(pomdp: TabularPOMDP, policy: Tensor, discount: float | None = None) -> Tensor:
    """The value ``V^pi`` of a stationary deterministic policy (thesis eq. 2.6), solved exactly
    as the linear system ``(I - gamma T_pi) V = R_pi`` over the non-terminal states.

    Parameters
    ----------
    policy : LongTensor, shape ``(S,)``, an action per state

    Returns
    -------
    Tensor, shape ``(S,)`` (zero at terminal states). Raises ``ValueError`` when the system is
    singular (with discount 1: the policy never reaches a terminal state from some state).
    """
    T, R, terminal, gamma = _mdp_tensors(pomdp, discount)
    policy = torch.as_tensor(policy, device=pomdp.device).long()
    if policy.shape != (pomdp.num_states,):
        raise ValueError(f"policy must have shape (S={pomdp.num_states},), got {tuple(policy.shape)}")
    if bool(((policy < 0) | (policy >= pomdp.num_actions)).any()):
        raise ValueError(f"policy actions must lie in 0..{pomdp.num_actions - 1}")
    if T.layout != torch.strided:
        return _evaluate_policy_sparse(T, R, terminal, gamma, policy)
    states = torch.arange(pomdp.num_states, device=pomdp.device)
    keep = ~terminal
    t_pi = T[policy, states][keep][:, keep]
    r_pi = R[policy, states][keep]
    eye = torch.eye(int(keep.sum()), dtype=pomdp.dtype, device=pomdp.device)
    matrix = eye - gamma * t_pi
    values = torch.zeros(pomdp.num_states, dtype=pomdp.dtype, device=pomdp.device)
    if int(keep.sum()) == 0:
        return values
    try:
        solved = torch.linalg.solve(matrix, r_pi)
    except RuntimeError as error:  # torch raises _LinAlgError (a RuntimeError) when singular
        raise ValueError(f"policy evaluation is singular (the policy never terminates from some state): {error}") from None
    if not bool(torch.isfinite(solved).all()):
        raise ValueError("policy evaluation is singular (the policy never terminates from some state)")
    values[keep] = solved
    return values


def _evaluate_policy_sparse(T: Tensor, R: Tensor, terminal: Tensor, gamma: float, policy: Tensor) -> Tensor:
    """:func:`evaluate_policy` for a sparse COO ``T``: a sparse LU solve over the live states."""
    import numpy as np
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    n_s = T.shape[1]
    index, values = T.indices().cpu().numpy(), T.values().cpu().numpy()
    pol, dead = policy.cpu().numpy(), terminal.cpu().numpy()
    live = np.flatnonzero(~dead)
    out = torch.zeros(n_s, dtype=R.dtype, device=R.device)
    if live.size == 0:
        return out
    pick = (index[0] == pol[index[1]]) & ~dead[index[1]] & ~dead[index[2]]
    where = np.full(n_s, -1)
    where[live] = np.arange(live.size)
    t_pi = sp.csc_matrix((values[pick], (where[index[1][pick]], where[index[2][pick]])), shape=(live.size,) * 2)
    r_pi = R.cpu().numpy()[pol[live], live]
    solved = spsolve((sp.identity(live.size, format="csc") - gamma * t_pi).tocsc(), r_pi)
    if not np.all(np.isfinite(solved)):
        raise ValueError("policy evaluation is singular (the policy never terminates from some state)")
    out[torch.from_numpy(live).to(R.device)] = torch.from_numpy(np.atleast_1d(solved)).to(R)
    return out


def expected_return(values: Tensor | ValueIterationResult, initial_belief: Tensor) -> float:
    """``sum_s b0(s) V(s)``: the expected return of the policy behind ``values`` from ``b0``.

    ``values`` is ``(S,)`` or a :class:`ValueIterationResult`; ``initial_belief`` is ``(S,)``.
    """
    if isinstance(values, ValueIterationResult):
        values = values.values
    b0 = torch.as_tensor(initial_belief, dtype=values.dtype, device=values.device)
    if b0.shape != values.shape:
        raise ValueError(f"initial_belief has shape {tuple(b0.shape)}, values {tuple(values.shape)}")
    return float(b0 @ values)


def qmdp_action(q_values: Tensor | ValueIterationResult, belief: Tensor) -> Tensor:
    """QMDP action ``argmax_a sum_s b(s) Q(a, s)``, batched.

    Parameters
    ----------
    q_values : Tensor ``(A, S)`` or ValueIterationResult
    belief : Tensor, shape ``batch_shape + (S,)``

    Returns
    -------
    LongTensor of shape ``batch_shape`` (a 0-dim tensor for one belief).
    """
    if isinstance(q_values, ValueIterationResult):
        q_values = q_values.q_values
    belief = torch.as_tensor(belief, dtype=q_values.dtype, device=q_values.device)
    if belief.shape[-1:] != q_values.shape[-1:]:
        raise ValueError(f"belief has {belief.shape[-1]} states, Q-values {q_values.shape[-1]}")
    return torch.einsum("...s,as->...a", belief, q_values).argmax(dim=-1)


class QMDPPolicy:
    """The QMDP heuristic as a belief policy: ``policy(belief) -> action`` (an int), usable with
    :class:`ignota.models.BeliefAgent`.

    Parameters
    ----------
    pomdp : TabularPOMDP
    result : ValueIterationResult, optional (computed by :func:`value_iteration` if omitted)
    """

    def __init__(self, pomdp: TabularPOMDP, result: ValueIterationResult | None = None, **vi_options: Any):
        self.pomdp = pomdp
        self.result = result if result is not None else value_iteration(pomdp, **vi_options)

    def action(self, belief: Tensor) -> int:
        """``argmax_a sum_s b(s) Q(a, s)`` at one belief ``(S,)``."""
        return int(qmdp_action(self.result.q_values, belief))

    __call__ = action

    def value(self, belief: Tensor) -> Tensor:
        """The QMDP upper bound ``max_a sum_s b(s) Q(a, s)``, shape ``batch_shape``."""
        belief = torch.as_tensor(belief, dtype=self.pomdp.dtype, device=self.pomdp.device)
        return torch.einsum("...s,as->...a", belief, self.result.q_values).max(dim=-1).values


class StatePolicyAgent:
    """An :class:`ignota.models.Agent` for a fully observable world (every observation names one
    state, e.g. ``mouse-maze-mdp``): acts by ``policy[state of the last observation]``, so an MDP
    policy runs through :func:`ignota.models.sample_episode` and the gymnasium views.

    Parameters
    ----------
    pomdp : TabularPOMDP whose observation determines the state
    policy : LongTensor ``(S,)`` or ValueIterationResult
    """

    def __init__(self, pomdp: TabularPOMDP, policy: Tensor | ValueIterationResult):
        if isinstance(policy, ValueIterationResult):
            policy = policy.policy
        z = torch.cat([pomdp.observation, pomdp.initial_observation.unsqueeze(0)])  # (A + 1, S, O)
        support = z > 0
        owners = support.any(dim=0)  # (S, O): state s can emit o
        if bool((owners.sum(0) > 1).any()):
            o = int(torch.nonzero(owners.sum(0) > 1)[0])
            raise ValueError(f"{pomdp.name!r} is not fully observable: observation {o} "
                             f"({pomdp.observation_names[o]!r}) can come from several states")
        self.state_of = owners.to(torch.long).argmax(dim=0).tolist()  # (O,)
        self.policy = torch.as_tensor(policy).long().tolist()
        self.state = None

    def reset(self, observation: int, generator: torch.Generator) -> None:
        self.state = self.state_of[observation]

    def act(self, generator: torch.Generator) -> int:
        return self.policy[self.state]

    def observe(self, action: int, observation: int, reward: float) -> None:
        self.state = self.state_of[observation]


@dataclass(frozen=True)
class OracleRollouts:
    """Episodes of a state-feedback policy run by :func:`simulate_state_policy`.

    Attributes (``N`` episodes)
    ----------
    returns : Tensor ``(N,)``, total undiscounted reward
    discounted_returns : Tensor ``(N,)``, ``sum_t gamma^t r_t``
    lengths : LongTensor ``(N,)``, number of actions taken
    terminated : BoolTensor ``(N,)``, reached a terminal state (else truncated at ``max_steps``)
    """

    returns: Tensor
    discounted_returns: Tensor
    lengths: Tensor
    terminated: Tensor

    def mean_return(self) -> float:
        return float(self.returns.mean())

    def standard_error(self) -> float:
        n = self.returns.numel()
        return float(self.returns.std(unbiased=True) / n**0.5) if n > 1 else float("nan")


def _sample_rows(cumulative: Tensor, uniforms: Tensor) -> Tensor:
    """Index drawn from each row of ``cumulative`` ``(N, K)`` by inverse CDF with ``uniforms`` ``(N,)``."""
    cumulative = cumulative.contiguous()
    index = torch.searchsorted(cumulative, uniforms.unsqueeze(-1) * cumulative[:, -1:], right=True).squeeze(-1)
    return index.clamp_(max=cumulative.shape[-1] - 1)


def simulate_state_policy(
    pomdp: TabularPOMDP,
    policy: Tensor | ValueIterationResult,
    num_episodes: int,
    generator: torch.Generator,
    max_steps: int = 1000,
    discount: float | None = None,
) -> OracleRollouts:
    """Run a policy that sees the hidden state (an "oracle", thesis 5.4) in ``pomdp``.

    All episodes run in parallel on ``pomdp.device`` (``generator`` must live there):
    ``s_1 ~ b0``; each step ``a = policy[s]``, ``s' ~ T[a, s]``, ``o ~ O[a, s']`` and the reward
    ``R(a, s, s', o)`` exactly as :func:`ignota.models.sample_episode` does; an episode stops on
    entering a terminal state or after ``max_steps`` actions.

    Parameters
    ----------
    policy : LongTensor ``(S,)`` or ValueIterationResult (its greedy policy)
    num_episodes : int

    Returns
    -------
    OracleRollouts
    """
    if isinstance(policy, ValueIterationResult):
        policy = policy.policy
    policy = torch.as_tensor(policy, device=pomdp.device).long()
    if policy.shape != (pomdp.num_states,):
        raise ValueError(f"policy must have shape (S={pomdp.num_states},), got {tuple(policy.shape)}")
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be at least 1, got {num_episodes}")
    if max_steps < 0:
        raise ValueError(f"max_steps must be non-negative, got {max_steps}")
    gamma = pomdp.discount if discount is None else float(discount)
    dev, dtype = pomdp.device, pomdp.dtype
    t_cum = pomdp.transition.cumsum(-1)        # (A, S, S)
    o_cum = pomdp.observation.cumsum(-1)       # (A, S, O)
    reward = pomdp.full_reward                 # (A, S, S, O)
    draw = lambda: torch.rand(num_episodes, generator=generator, device=dev, dtype=dtype)  # noqa: E731
    state = _sample_rows(pomdp.initial_belief.cumsum(-1).expand(num_episodes, -1), draw())
    active = ~pomdp.terminal[state]
    returns = torch.zeros(num_episodes, dtype=dtype, device=dev)
    discounted = torch.zeros_like(returns)
    lengths = torch.zeros(num_episodes, dtype=torch.long, device=dev)
    weight = 1.0
    for _ in range(int(max_steps)):
        if not bool(active.any()):
            break
        action = policy[state]
        nxt = _sample_rows(t_cum[action, state], draw())
        obs = _sample_rows(o_cum[action, nxt], draw())
        r = reward[action, state, nxt, obs]
        returns += torch.where(active, r, torch.zeros_like(r))
        discounted += torch.where(active, weight * r, torch.zeros_like(r))
        lengths += active.long()
        state = torch.where(active, nxt, state)
        active = active & ~pomdp.terminal[state]
        weight *= gamma
    terminated = pomdp.terminal[state]
    return OracleRollouts(returns, discounted, lengths, terminated)
