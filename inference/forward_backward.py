"""Action-conditioned forward-backward (thesis 6.3.1, eq. 6.13-6.23; counts eq. 6.32-6.34).

The recursion runs on all episodes of a batch at once (the time loop is the only Python loop)
and is *scaled*: alpha is renormalised at every step and the normalisers ``c_t`` give the
log-likelihood ``sum_t ln c_t``, so sequences of 10^5 steps do not underflow (the remedy the
thesis mentions after eq. 6.22). Everything is a torch tensor on the device of the inputs.

Conventions (time-major inside, batch-major in the arguments):

- ``initial[s]`` I(s), shape ``(S,)`` (or ``(B, S)``).
- ``transition[a, s, s']`` P(s' | s, a), shape ``(A, S, S)``; it may be sub-normalised
  (the exp(E[ln T]) of variational Bayes, eq. 6.50), which only changes the normalisers.
- ``likelihood[b, t, s]`` everything emitted at step t given the state s_t there (the
  observation o_t and, when rewards are modelled as observations, r_t), shape ``(B, T, S)``.
  Building it from an observation model is the caller's business (:mod:`ignota.models.bayes_pomdp`),
  so that tied (thesis' Z[s, o]) and action-dependent observation models share this core.
- ``actions[b, t]`` a_t, shape ``(B, T - 1)``, the action between s_t and s_{t+1}.
- ``lengths[b]`` the number of observations T_b of episode b (right-padded); steps past the end
  are ignored. An episode of length 1 has no transition.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from ignota.models.bayes_pomdp import EpisodeBatch, ExpectedCounts, POMDPParameters

__all__ = ["ForwardBackwardResult", "forward_backward", "log_likelihood", "choose_method", "METHODS", "expected_counts",
           "transition_counts", "check_episode_tensors"]


@dataclass(frozen=True)
class ForwardBackwardResult:
    """What one forward-backward pass returns.

    Attributes
    ----------
    log_likelihood : Tensor, shape ``(B,)``
        ln P(o_{1:T_b} | a_{1:T_b-1}) per episode (for sub-normalised parameters: ln of the
        normaliser Z of eq. 6.44).
    posterior : Tensor, shape ``(B, T, S)``
        gamma_t(s) = P(s_t = s | o, a) (eq. 6.23); zero at padded steps.
    transition_counts : Tensor, shape ``(A, S, S)``
        sum over episodes and t of E[s_t = s, s_{t+1} = s' , a_t = a] (eq. 6.33).
    initial_counts : Tensor, shape ``(S,)``
        sum over episodes of gamma_1 (eq. 6.29).
    """

    log_likelihood: Tensor
    posterior: Tensor
    transition_counts: Tensor
    initial_counts: Tensor

    @property
    def total_log_likelihood(self) -> Tensor:
        return self.log_likelihood.sum()


def check_episode_tensors(likelihood: Tensor, actions: Tensor, lengths: Tensor | None,
                          num_actions: int, check_actions: bool = True) -> Tensor:
    """Validate shapes and ranges; return ``lengths`` as a long tensor of shape ``(B,)``.
    ``check_actions=False`` skips the scan of the actions' range (for callers whose data an
    :class:`~ignota.models.bayes_pomdp.EpisodeBatch` has already checked)."""
    if likelihood.dim() != 3:
        raise ValueError(f"likelihood must have shape (B, T, S), got {tuple(likelihood.shape)}")
    B, T, _ = likelihood.shape
    if T == 0:
        raise ValueError("episodes must have at least one observation (T >= 1), got T = 0")
    if actions.shape != (B, T - 1):
        raise ValueError(f"actions must have shape (B={B}, T-1={T - 1}), got {tuple(actions.shape)}")
    if lengths is None:
        lengths = torch.full((B,), T, dtype=torch.long, device=likelihood.device)
    else:
        lengths = torch.as_tensor(lengths, dtype=torch.long, device=likelihood.device)
        if lengths.shape != (B,):
            raise ValueError(f"lengths must have shape (B={B},), got {tuple(lengths.shape)}")
        if B and (lengths.min() < 1 or lengths.max() > T):
            raise ValueError(f"lengths must lie in 1..{T} (the padded length), got {lengths.min().item()}..{lengths.max().item()}")
    if check_actions and actions.numel():
        valid = torch.arange(T - 1, device=actions.device) < (lengths - 1).unsqueeze(1)
        a = actions[valid]
        if a.numel() and (a.min() < 0 or a.max() >= num_actions):
            raise ValueError(f"actions must lie in 0..{num_actions - 1}, got {a.min().item()}..{a.max().item()}")
    return lengths


def transition_counts(before: Tensor, after: Tensor, actions: Tensor, num_actions: int) -> Tensor:
    """sum_n before[n, s] after[n, s'] grouped by action: shape ``(num_actions, S, S)``.

    ``before``, ``after``: shape ``(N, S)``; ``actions``: shape ``(N,)``, where entries outside
    ``0..num_actions-1`` (padding) are dropped. One matmul per action. This is the count code
    shared by the hidden case (``before = alpha_t``, ``after = likelihood * beta / c``, then
    times T) and the fully observable case (one-hot states, thesis 3.3.1)."""
    S = before.shape[-1]
    if num_actions == 1 and bool((actions == 0).all()):
        return (before.transpose(0, 1) @ after).unsqueeze(0)
    out = before.new_zeros(num_actions, S, after.shape[-1])
    for a in range(num_actions):
        idx = torch.nonzero(actions == a).squeeze(1)
        if idx.numel():
            out[a] = before.index_select(0, idx).transpose(0, 1) @ after.index_select(0, idx)
    return out


#: The implementations of :func:`forward_backward` (``method=``).
METHODS = ("auto", "numba", "scan", "loop")

#: The compiled kernel's cost grows as B * S^2 per time step, the loop's batched products pay
#: a fixed per-step cost first and use BLAS: below this many B * S^2 per step the compiled
#: kernel wins on the CPU (measured one thread: at B = 100 it is 2.3x faster at S = 11 and 1.4x
#: at S = 50; the loop's matrix products take over near S = 100; benchmarks/README.md).
NUMBA_MAX_WORK_PER_STEP = 500_000

#: The scan holds about four ``(B, T, S, S)`` tensors; above this many elements the loop is used.
SCAN_MAX_ELEMENTS = 2 ** 27


def _numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:  # pragma: no cover - numba is a dependency
        return False
    return True


def choose_method(batch: int, steps: int, states: int, device: torch.device | str = "cpu",
                  requires_grad: bool = False) -> str:
    """Which implementation ``method="auto"`` runs for ``batch`` episodes of ``steps`` steps and
    ``states`` states: "scan" where gradients are needed (the only differentiable one) or on a
    GPU when its tensors fit; on the CPU "numba" (the compiled kernel) while B * S^2 per step
    is below :data:`NUMBA_MAX_WORK_PER_STEP`, else "loop" (batched matrix products per step)."""
    device = torch.device(device)
    if requires_grad:
        return "scan"
    if device.type != "cpu":
        return "scan" if 4 * batch * steps * states * states <= SCAN_MAX_ELEMENTS else "loop"
    if _numba_available() and batch * states * states <= NUMBA_MAX_WORK_PER_STEP:
        return "numba"
    return "loop"


def forward_backward(
    initial: Tensor,
    transition: Tensor,
    likelihood: Tensor,
    actions: Tensor,
    lengths: Tensor | None = None,
    method: str = "auto",
) -> ForwardBackwardResult:
    """Scaled forward-backward conditioned on actions (thesis eq. 6.13-6.23, 6.32-6.33).

    ``method`` (:data:`METHODS`): "loop", the reference recursion of :func:`_forward_backward`
    (a Python loop over time, batched over episodes, run under ``torch.inference_mode``);
    "numba", the compiled kernel of :mod:`.fb_numba` (CPU); "scan", the log-space parallel scan
    of :mod:`.fb_scan` (posteriors as gradients; any device); "auto", :func:`choose_method`.
    All return ordinary tensors in the likelihood's dtype and device; for a differentiable
    log-likelihood use :func:`log_likelihood`."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "auto":
        method = choose_method(likelihood.shape[0], likelihood.shape[1] if likelihood.dim() == 3 else 1,
                               transition.shape[-1], likelihood.device)
    if method == "numba":
        return _forward_backward_numba(initial, transition, likelihood, actions, lengths)
    if method == "scan":
        return _forward_backward_scan(initial, transition, likelihood, actions, lengths)
    with torch.inference_mode():
        res = _forward_backward(initial, transition, likelihood, actions, lengths)
    return _plain(res)


def _checked(initial, transition, likelihood, actions, lengths, trusted=False):
    """The argument checks shared by the implementations; returns (actions, lengths)."""
    if transition.dim() != 3 or transition.shape[1] != transition.shape[2]:
        raise ValueError(f"transition must have shape (A, S, S), got {tuple(transition.shape)}")
    A, S, _ = transition.shape
    actions = torch.as_tensor(actions, dtype=torch.long, device=likelihood.device)
    lengths = check_episode_tensors(likelihood, actions, lengths, A, check_actions=not trusted)
    B, T, S_l = likelihood.shape
    if S_l != S:
        raise ValueError(f"likelihood has {S_l} states, transition {S}")
    if initial.shape not in ((S,), (B, S)):
        raise ValueError(f"initial must have shape (S={S},) or (B={B}, S={S}), got {tuple(initial.shape)}")
    return actions, lengths


def _zero_probability(b: int, t: int) -> ValueError:
    return ValueError(
        f"episode {b} has probability zero (or non-finite) at step {t} under these parameters: "
        "its observation there is impossible; smooth the parameters or check the data"
    )


def _forward_backward_numba(initial, transition, likelihood, actions, lengths, trusted=False, emission_rows=None,
                            num_emission_rows=0, likelihood_rows=None, keep_posterior=True):
    """The compiled path; with ``emission_rows`` (B, T) it returns ``(result, emission_counts)``,
    the E-step's observation counts accumulated in the same pass (:func:`forward_backward_kernel`).
    With ``likelihood_rows`` (B, T), ``likelihood`` is an (R, S) table indexed by them; with
    ``keep_posterior=False`` the result's posterior is None (for the E-step only)."""
    import numpy as np

    from .fb_numba import forward_backward_kernel

    if likelihood_rows is None:
        actions, lengths = _checked(initial, transition, likelihood, actions, lengths, trusted)
        B, T, S = likelihood.shape
    else:  # the E-step's own call: shapes are the model's and the batch's
        (B, T), S = likelihood_rows.shape, likelihood.shape[1]
    dtype, device = likelihood.dtype, likelihood.device
    np64 = lambda x: np.ascontiguousarray(x.detach().to("cpu", torch.float64).numpy())  # noqa: E731
    acts = actions.clamp(0, transition.shape[0] - 1) if actions.numel() else actions
    rows = None if emission_rows is None else np.ascontiguousarray(emission_rows.cpu().numpy())
    ll, gamma, xi, init_counts, status, *emissions = forward_backward_kernel(
        np64(initial.expand(B, S)), np64(transition), np64(likelihood),
        np.ascontiguousarray(acts.cpu().numpy()), np.ascontiguousarray(lengths.cpu().numpy()),
        emission_rows=rows, num_emission_rows=num_emission_rows,
        likelihood_rows=None if likelihood_rows is None else np.ascontiguousarray(likelihood_rows.cpu().numpy()),
        keep_posterior=keep_posterior)
    if status[0] >= 0:
        raise _zero_probability(int(status[0]), int(status[1]))
    out = lambda x: None if x is None else torch.from_numpy(x).to(device=device, dtype=dtype)  # noqa: E731
    res = ForwardBackwardResult(out(ll), out(gamma), out(xi), out(init_counts))
    return res if emission_rows is None else (res, out(emissions[0]))


def _forward_backward_scan(initial, transition, likelihood, actions, lengths) -> ForwardBackwardResult:
    from .fb_scan import scan_forward_backward

    actions, lengths = _checked(initial, transition, likelihood, actions, lengths)
    A, S = transition.shape[0], transition.shape[-1]
    B, T, _ = likelihood.shape
    ll, gamma, xi = scan_forward_backward(initial.log(), transition.log(), likelihood.log(), actions, lengths)
    if not bool(torch.isfinite(ll).all()):
        # the scan has no per-step normalisers: the reference recursion on that episode names the step
        b = int(torch.nonzero(~torch.isfinite(ll))[0, 0])
        n = int(lengths[b])
        one = initial if initial.dim() == 1 else initial[b:b + 1]
        try:
            forward_backward(one, transition, likelihood[b:b + 1, :n], actions[b:b + 1, :n - 1], method="loop")
        except ValueError as error:
            raise ValueError(str(error).replace("episode 0 ", f"episode {b} ", 1)) from None
        raise _zero_probability(b, 0)
    if T > 1:
        valid = torch.arange(T - 1, device=actions.device) < (lengths - 1).unsqueeze(1)
        a = torch.where(valid, actions, torch.zeros_like(actions)).reshape(-1)
        counts = xi.new_zeros(A, S, S).index_add_(0, a, xi.reshape(-1, S, S))
    else:
        counts = xi.new_zeros(A, S, S)
    return ForwardBackwardResult(ll, gamma, counts, gamma[:, 0].sum(0))


def log_likelihood(initial: Tensor, transition: Tensor, likelihood: Tensor, actions: Tensor,
                   lengths: Tensor | None = None) -> Tensor:
    """ln P(o | a) per episode, shape ``(B,)``, differentiable (the log-space scan of
    :mod:`.fb_scan` on the logs of these probability tensors; shapes as :func:`forward_backward`)."""
    from .fb_scan import scan_log_likelihood

    actions, lengths = _checked(initial, transition, likelihood, actions, lengths)
    return scan_log_likelihood(initial.log(), transition.log(), likelihood.log(), actions, lengths)


def _plain(res: ForwardBackwardResult) -> ForwardBackwardResult:
    """Ordinary (non-inference) copies of a result's tensors."""
    return ForwardBackwardResult(*(x.clone() for x in (res.log_likelihood, res.posterior, res.transition_counts,
                                                        res.initial_counts)))


def _forward_backward(
    initial: Tensor,
    transition: Tensor,
    likelihood: Tensor,
    actions: Tensor,
    lengths: Tensor | None = None,
) -> ForwardBackwardResult:
    """Scaled forward-backward conditioned on actions (thesis eq. 6.13-6.23, 6.32-6.33).

    alpha_1 = I * L_1 (eq. 6.17); alpha_{t+1} = (alpha_t T[a_t]) * L_{t+1} (eq. 6.16);
    beta_T = 1 (eq. 6.22); beta_t = T[a_t] (L_{t+1} * beta_{t+1}) (eq. 6.21), each step divided
    by c_{t+1} = sum alpha_{t+1} before normalisation.

    Parameters
    ----------
    initial : Tensor, shape ``(S,)`` or ``(B, S)``
    transition : Tensor, shape ``(A, S, S)``
    likelihood : Tensor, shape ``(B, T, S)``, non-negative
    actions : LongTensor, shape ``(B, T - 1)``
    lengths : LongTensor, shape ``(B,)``, optional (default: all ``T``)

    Returns
    -------
    ForwardBackwardResult

    Raises
    ------
    ValueError
        on inconsistent shapes, actions out of range, or an episode of probability zero
        (naming the episode and step).
    """
    if transition.dim() != 3 or transition.shape[1] != transition.shape[2]:
        raise ValueError(f"transition must have shape (A, S, S), got {tuple(transition.shape)}")
    A, S, _ = transition.shape
    actions = torch.as_tensor(actions, dtype=torch.long, device=likelihood.device)
    lengths = check_episode_tensors(likelihood, actions, lengths, A)
    B, T, S_l = likelihood.shape
    if S_l != S:
        raise ValueError(f"likelihood has {S_l} states, transition {S}")
    if initial.shape not in ((S,), (B, S)):
        raise ValueError(f"initial must have shape (S={S},) or (B={B}, S={S}), got {tuple(initial.shape)}")
    dtype, device = likelihood.dtype, likelihood.device
    transition = transition.to(dtype)
    initial = initial.to(dtype)

    padded = bool((lengths < T).any())
    L = likelihood.transpose(0, 1)  # (T, B, S) view
    acts = actions.transpose(0, 1)  # (T-1, B)
    n_act = A
    if padded:
        # Steps past the end: an extra "action" A with the identity transition and likelihood 1,
        # so the recursion needs no branch and c_t = 1 there.
        steps = torch.arange(T, device=device).unsqueeze(1)
        valid = steps < lengths.unsqueeze(0)  # (T, B)
        L = torch.where(valid.unsqueeze(-1), L, torch.ones((), dtype=dtype, device=device))
        acts = torch.where(valid[1:], acts, torch.full_like(acts, A))
        transition = torch.cat([transition, torch.eye(S, dtype=dtype, device=device).unsqueeze(0)], 0)
        n_act = A + 1
    L = L.contiguous()  # free when the caller built the likelihood time-major (see POMDPParameters.likelihood)

    single = n_act == 1
    if single:
        fwd_mat = transition[0]
        bwd_mat = transition[0].transpose(0, 1)
    else:
        # alpha (B, S) @ fwd_mat (S, n_act * S) -> (B, n_act, S); select row b * n_act + a_t.
        fwd_mat = transition.permute(1, 0, 2).reshape(S, n_act * S)
        bwd_mat = transition.permute(2, 0, 1).reshape(S, n_act * S)
        rows = (torch.arange(B, device=device).unsqueeze(0) * n_act + acts).contiguous()  # (T-1, B)

    # Forward (eq. 6.16-6.17), normalised in place: alpha[t] = alpha_hat_t, scale[t] = c_t.
    alpha = torch.empty(T, B, S, dtype=dtype, device=device)
    scale = torch.empty(T, B, 1, dtype=dtype, device=device)
    # Per-step views made once (unbind) rather than indexed in the loop: indexing costs as much
    # as the tiny kernels themselves at small S.
    al, Ls, sc = alpha.unbind(0), L.unbind(0), scale.unbind(0)
    torch.mul(initial, Ls[0], out=al[0])
    torch.sum(al[0], -1, keepdim=True, out=sc[0])
    al[0].div_(sc[0])
    if single:
        for t in range(1, T):
            cur = al[t]
            torch.mm(al[t - 1], fwd_mat, out=cur)
            cur.mul_(Ls[t])
            torch.sum(cur, -1, keepdim=True, out=sc[t])
            cur.div_(sc[t])
    else:
        rws = rows.unbind(0)
        for t in range(1, T):
            cur = al[t]
            torch.index_select((al[t - 1] @ fwd_mat).view(B * n_act, S), 0, rws[t - 1], out=cur)
            cur.mul_(Ls[t])
            torch.sum(cur, -1, keepdim=True, out=sc[t])
            cur.div_(sc[t])
    scale = scale.squeeze(-1)

    bad = ~(scale > 0) | ~torch.isfinite(scale)
    if bool(bad.any()):
        t, b = torch.nonzero(bad)[0].tolist()
        raise ValueError(
            f"episode {b} has probability zero (or non-finite) at step {t} under these parameters: "
            "its observation there is impossible; smooth the parameters or check the data"
        )

    # Backward (eq. 6.21-6.22) on the scaled quantities: weighted[t] = L[t] beta[t] / c[t] is what
    # both the recursion (beta[t-1] = T[a] weighted[t]) and the transition counts need.
    # Fused, one step at a time (no full-size temporaries): weighted[t] = L[t] / c[t] * beta[t],
    # and beta[t]'s buffer becomes gamma[t] = alpha[t] * beta[t] once weighted[t] has used it
    # (alpha itself stays intact for the transition counts).
    inv_scale = scale.unsqueeze(-1).reciprocal()  # (T, B, 1)
    weighted = torch.empty(T, B, S, dtype=dtype, device=device)
    gamma = torch.empty(T, B, S, dtype=dtype, device=device)  # holds beta[t] until it is turned into gamma[t]
    gamma[T - 1] = 1.0
    be, we, isc = gamma.unbind(0), weighted.unbind(0), inv_scale.unbind(0)
    torch.mul(Ls[T - 1], isc[T - 1], out=we[T - 1])
    be[T - 1].mul_(al[T - 1])
    for t in range(T - 2, -1, -1):
        if single:
            torch.mm(we[t + 1], bwd_mat, out=be[t])
        else:
            torch.index_select((we[t + 1] @ bwd_mat).view(B * n_act, S), 0, rws[t], out=be[t])
        if t > 0:
            torch.mul(Ls[t], isc[t], out=we[t])
            we[t].mul_(be[t])
        be[t].mul_(al[t])

    log_lik = scale.log()
    if padded:
        log_lik = torch.where(valid, log_lik, torch.zeros((), dtype=dtype, device=device))
        gamma.mul_(valid.unsqueeze(-1))
    log_lik = log_lik.sum(0)

    if T > 1:
        counts = transition_counts(
            alpha[:-1].reshape(-1, S), weighted[1:].reshape(-1, S), acts.reshape(-1), A
        ) * transition[:A]
    else:
        counts = torch.zeros(A, S, S, dtype=dtype, device=device)
    return ForwardBackwardResult(
        log_likelihood=log_lik,
        posterior=gamma.transpose(0, 1),
        transition_counts=counts,
        initial_counts=gamma[0].sum(0),
    )


def expected_counts(params: POMDPParameters, batch: EpisodeBatch, reward_symbols: Tensor | None = None,
                    occupancy_rewards: bool = False, keep_posterior: bool = False,
                    method: str = "auto") -> ExpectedCounts:
    """The E-step over a POMDP: forward-backward on ``params`` (a
    :class:`~ignota.models.bayes_pomdp.POMDPParameters`, possibly sub-normalised) and ``batch``
    (an :class:`~ignota.models.bayes_pomdp.EpisodeBatch`), returning
    :class:`~ignota.models.bayes_pomdp.ExpectedCounts` with every table's counts
    (eq. 6.29-6.34, 6.41-6.43), the summed log-likelihood (or VB log-normaliser), and with
    ``occupancy_rewards`` the reward distributed over states by occupancy (thesis 6.3.3,
    "Incorporating Rewards": R[a, s] = sum_t gamma_t(s) [a_t = a] r_t / sum_t gamma_t(s) [a_t = a]).
    ``method`` picks the forward-backward (:func:`forward_backward`).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "auto":
        method = choose_method(batch.num_episodes, batch.max_length, params.num_states, batch.device)
    context = torch.inference_mode() if method == "loop" else torch.no_grad()
    with context:
        counts = _expected_counts(params, batch, reward_symbols, occupancy_rewards, keep_posterior, method)
    # ordinary tensors out (inference tensors refuse later in-place updates and autograd)
    return type(counts)(**{f.name: None if getattr(counts, f.name) is None else getattr(counts, f.name).clone()
                           for f in dataclasses.fields(counts)})


def _expected_counts(params, batch, reward_symbols, occupancy_rewards, keep_posterior, method="loop"):
    from ignota.models.bayes_pomdp import ExpectedCounts

    A, S, O = params.num_actions, params.num_states, params.num_observations
    if params.reward is not None and reward_symbols is None:
        reward_symbols = batch.reward_symbols()
    obs = batch.observations
    fused = None  # observation counts (rows as obs_rows) from the compiled pass
    if params.tied:
        obs_rows, n_rows = obs, O
    else:
        e = torch.cat([torch.zeros_like(obs[:, :1]), batch.actions + 1], 1)
        obs_rows, n_rows = e * O + obs, (A + 1) * O
    if method == "numba" and params.reward is None:
        # the likelihood is a row of the observation table at each step: the kernel reads the
        # table through obs_rows (no (B, T, S) likelihood), and keeps no posterior unless asked
        if obs.numel() and int(obs.max()) >= O:
            raise ValueError(f"observation symbol {int(obs.max())} in the data, but the model has {O}")
        if batch.num_actions > A:
            raise ValueError(f"the data has {batch.num_actions} actions, the model {A}")
        if params.tied:
            table = params.observation.transpose(0, 1)  # (O, S)
        else:
            table = torch.cat([params.initial_observation.unsqueeze(0), params.observation], 0)  # (A + 1, S, O)
            table = table.transpose(1, 2).reshape((A + 1) * O, S)
        res, fused = _forward_backward_numba(params.initial, params.transition, table, batch.actions, batch.lengths,
                                             trusted=True, emission_rows=obs_rows, num_emission_rows=n_rows,
                                             likelihood_rows=obs_rows, keep_posterior=keep_posterior or occupancy_rewards)
    else:
        lik = params.likelihood(batch, reward_symbols)
        if method == "loop":
            res = _forward_backward(params.initial, params.transition, lik, batch.actions, batch.lengths)
        elif method == "numba":
            # the batch's actions were checked by EpisodeBatch and against the model by likelihood()
            res, fused = _forward_backward_numba(params.initial, params.transition, lik, batch.actions, batch.lengths,
                                                 trusted=True, emission_rows=obs_rows, num_emission_rows=n_rows)
        else:
            res = forward_backward(params.initial, params.transition, lik, batch.actions, batch.lengths, method)
    gamma = res.posterior  # (B, T, S), zero past the end; None when the compiled pass kept none
    dtype = res.log_likelihood.dtype
    # sum over all steps: read gamma in the order it lies (the loop's is time-major), not a copy
    if fused is None:
        time_major = not gamma.is_contiguous() and gamma.transpose(0, 1).is_contiguous()
        order = (lambda x: x.transpose(0, 1)) if time_major else (lambda x: x)  # noqa: E731
        fused = gamma.new_zeros(n_rows, S).index_add_(0, order(obs_rows).reshape(-1), order(gamma).reshape(-1, S))
    if params.tied:
        obs_counts = fused.transpose(0, 1)
        init_obs_counts = None
    else:
        full = fused
        full = full.view(A + 1, O, S).transpose(1, 2)
        init_obs_counts, obs_counts = full[0].contiguous(), full[1:].contiguous()
    reward_counts = reward_sum = reward_weight = None
    T = batch.max_length
    if T > 1 and (params.reward is not None or occupancy_rewards):
        # gamma_t for the steps that have an action (the last step of an episode has none)
        g = (gamma[:, :-1] * batch.action_mask.unsqueeze(-1)).reshape(-1, S)
        a = batch.actions.reshape(-1)
        if params.reward is not None:
            K = params.reward.shape[-1]
            reward_counts = gamma.new_zeros(A * K, S).index_add_(0, a * K + reward_symbols.reshape(-1), g)
            reward_counts = reward_counts.view(A, K, S).transpose(1, 2).contiguous()
        if occupancy_rewards:
            if batch.rewards is None:
                raise ValueError("occupancy rewards need a batch with rewards")
            r = batch.rewards.reshape(-1, 1).to(dtype)
            reward_weight = gamma.new_zeros(A, S).index_add_(0, a, g)
            reward_sum = gamma.new_zeros(A, S).index_add_(0, a, g * r)
    elif params.reward is not None:
        reward_counts = torch.zeros_like(params.reward)
    if occupancy_rewards and reward_sum is None:
        reward_weight = gamma.new_zeros(A, S)
        reward_sum = gamma.new_zeros(A, S)
    return ExpectedCounts(
        initial=res.initial_counts,
        transition=res.transition_counts,
        observation=obs_counts,
        initial_observation=init_obs_counts,
        reward=reward_counts,
        log_likelihood=res.log_likelihood.sum(),
        reward_sum=reward_sum,
        reward_weight=reward_weight,
        posterior=gamma if keep_posterior else None,
    )
