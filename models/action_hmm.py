"""The action-conditioned HMM as a Pyro distribution over episodes, scored by a log-space
parallel scan (the construction of ``pyro.distributions.DiscreteHMM``, extended to transitions
indexed by the action at each step and to right-padded episodes; thesis eq. 6.13-6.23).

ln P(o_{1:T} | a) = logsumexp_{s, s'} (v_1[s] + (M_2 M_3 ... M_T)[s, s']), with
v_1 = ln I + ln L_1 and M_t[s, s'] = ln T[a_{t-1}, s, s'] + ln L_t[s'] multiplied in the
(logsumexp, +) semiring and reduced pairwise over time (as
``pyro.distributions.hmm._sequential_logmatmulexp``): log2(T) batched matrix products instead of
T sequential steps, differentiable, on any device. Steps past an episode's end multiply by the
identity (log-space: 0 on the diagonal, -inf off it).

Shapes (batch on the left, then time, then state); ``batch`` is any shape that broadcasts
against the episodes' ``(B,)`` (for example ``(P, 1)`` under vectorised particles):

- ``log_initial`` ``batch + (S,)``; ``log_transition`` ``batch + (A, S, S)``;
  ``log_likelihood`` ``batch + (B, T, S)`` (or ``(B, T, S)``); ``actions`` ``(B, T - 1)``;
  ``lengths`` ``(B,)``.

The posteriors (gradients of this log-likelihood) are in :mod:`ignota.inference.fb_scan`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from pyro.distributions import TorchDistribution

__all__ = ["log_matmul", "scan_log_likelihood", "step_matrices", "episode_likelihood", "compiled_log_likelihood",
           "compiled_applies"]


def log_matmul(a: Tensor, b: Tensor) -> Tensor:
    """log(exp(a) @ exp(b)) over the last two axes, stable for -inf entries and differentiable
    (zero gradient, never NaN, where a product is exactly zero)."""
    am = a.detach().amax(-1, keepdim=True)
    bm = b.detach().amax(-2, keepdim=True)
    am = torch.where(torch.isfinite(am), am, torch.zeros_like(am))
    bm = torch.where(torch.isfinite(bm), bm, torch.zeros_like(bm))
    p = torch.exp(a - am) @ torch.exp(b - bm)
    pos = p > 0
    out = torch.where(pos, torch.where(pos, p, torch.ones_like(p)).log(), torch.full_like(p, -float("inf")))
    return out + am + bm


def _product(x: Tensor) -> Tensor:
    """Product over axis -3 of a stack of log-matrices ``(..., N, S, S)`` -> ``(..., S, S)``."""
    while x.shape[-3] > 1:
        n = x.shape[-3]
        even = n - n % 2
        y = log_matmul(x[..., 0:even:2, :, :], x[..., 1:even:2, :, :])
        if n > even:
            y = torch.cat([y, x[..., even:, :, :]], -3)
        x = y
    return x.squeeze(-3)


def step_matrices(log_transition: Tensor, actions: Tensor, lengths: Tensor | None, batch_shape: torch.Size | tuple[int, ...]) -> Tensor:
    """ln T[a_t] per step, ``batch_shape + (T - 1, S, S)``, the log-identity past each episode's end."""
    A, S = log_transition.shape[-3], log_transition.shape[-1]
    steps = actions.shape[-1]
    lt = log_transition.expand(tuple(batch_shape) + (A, S, S))
    idx = actions.clamp(0, A - 1).reshape(actions.shape + (1, 1)).expand(tuple(batch_shape) + (steps, S, S))
    m = torch.gather(lt, -3, idx)
    if lengths is not None:
        valid = torch.arange(steps, device=actions.device) < (lengths - 1).unsqueeze(-1)  # (B, T - 1)
        log_eye = torch.full((S, S), -float("inf"), dtype=m.dtype, device=m.device).fill_diagonal_(0.0)
        m = torch.where(valid.unsqueeze(-1).unsqueeze(-1), m, log_eye)
    return m


def _log_likelihood(log_initial, steps, log_likelihood, lengths):
    T = log_likelihood.shape[-2]
    v = log_initial + log_likelihood[..., 0, :]
    if T == 1:
        return torch.logsumexp(v, -1)
    L = log_likelihood[..., 1:, :]
    if lengths is not None:
        valid = torch.arange(T - 1, device=L.device) < (lengths - 1).unsqueeze(-1)
        L = torch.where(valid.unsqueeze(-1), L, torch.zeros_like(L))
    total = _product(steps + L.unsqueeze(-2))  # batch + (S, S)
    return torch.logsumexp(v.unsqueeze(-1) + total, (-2, -1))


def _batch_shape(log_initial, log_transition, log_likelihood):
    return torch.broadcast_shapes(log_initial.shape[:-1], log_transition.shape[:-3], log_likelihood.shape[:-2])


def scan_log_likelihood(log_initial: Tensor, log_transition: Tensor, log_likelihood: Tensor, actions: Tensor,
                        lengths: Tensor | None = None) -> Tensor:
    """ln P(o | a) per episode, shape ``batch`` (module docstring), differentiable in all three
    log-parameter tensors. Sub-normalised parameters give ln of the normaliser (eq. 6.44)."""
    batch = _batch_shape(log_initial, log_transition, log_likelihood)
    if log_likelihood.shape[-2] == 1:
        return _log_likelihood(log_initial, None, log_likelihood, lengths).expand(batch)
    steps = step_matrices(log_transition, actions, lengths, batch)
    return _log_likelihood(log_initial, steps, log_likelihood, lengths).expand(batch)


def _lookup(table: Tensor, index: Tensor, batch) -> Tensor:
    """``table[..., index[b, t], s]`` for a table ``batch' + (N, S)`` and index ``(B, T)``:
    shape ``batch + (B, T, S)`` (gather with the batch broadcast)."""
    N, S = table.shape[-2:]
    table = table.expand(tuple(batch) + (N, S))
    idx = index.unsqueeze(-1).expand(tuple(batch) + (index.shape[-1], S))
    return torch.gather(table, -2, idx)


_CLASS: list = []


def _distribution_class():
    """The ``TorchDistribution`` subclass, made once on first use (Pyro is imported lazily)."""
    if _CLASS:
        return _CLASS[0]
    from pyro.distributions import TorchDistribution
    from torch.distributions import constraints

    class _EpisodeLikelihood(TorchDistribution):
        #: marks the likelihood site for readers of a model's trace (VBEM)
        is_episode_likelihood = True

        arg_constraints: dict = {}
        support = constraints.independent(constraints.nonnegative_integer, 1)

        def __init__(self, tables, actions, lengths, tied, reward_symbols, batch_shape=None, validate_args=None,
                     method="auto"):
            self.method = method
            self.tables, self.actions, self.lengths = tables, actions, lengths
            self.tied, self.reward_symbols = tied, reward_symbols
            events = {"initial": 1, "transition": 3, "observation": 2 if tied else 3, "initial_observation": 2,
                      "reward": 3}
            own = torch.broadcast_shapes(lengths.shape, *(v.shape[:-events[k]] for k, v in tables.items()))
            shape = own if batch_shape is None else torch.Size(batch_shape)
            T = actions.shape[-1] + 1
            super().__init__(shape, torch.Size((T,)), validate_args=validate_args)

        def expand(self, batch_shape, _instance=None):
            return _EpisodeLikelihood(self.tables, self.actions, self.lengths, self.tied, self.reward_symbols,
                                      torch.Size(batch_shape), method=self.method)

        def sample(self, sample_shape=torch.Size()):
            raise NotImplementedError("EpisodeLikelihood is for observed sites (pass obs=); "
                                      "sample episodes with ignota.models.sample_episodes")

        def log_prob(self, value):
            return _log_prob(self.tables, value, self.actions, self.lengths, self.tied,
                             self.reward_symbols, self.method).expand(self.batch_shape)

    _CLASS.append(_EpisodeLikelihood)
    return _EpisodeLikelihood


def episode_likelihood(initial: Tensor, transition: Tensor, observation: Tensor, actions: Tensor, lengths: Tensor,
                       *, tied: bool, initial_observation: Tensor | None = None, reward: Tensor | None = None,
                       reward_symbols: Tensor | None = None, method: str = "auto") -> TorchDistribution:
    """The episodes' observations as one Pyro distribution, the hidden chain summed out.

    Parameters (probabilities, any batch shape on the left that broadcasts with ``(B,)``)
    ----------
    initial : ``batch + (S,)``; transition : ``batch + (A, S, S)``
    observation : ``batch + (S, O)`` with ``tied`` (the thesis' Z, which also emits o_1), else
        ``batch + (A, S, O)`` with ``initial_observation`` ``batch + (S, O)``
    reward : ``batch + (A, S, K)``, optional, with ``reward_symbols`` ``(B, T - 1)``: rewards
        as further observations emitted by (s_t, a_t)
    actions : ``(B, T - 1)``; lengths : ``(B,)``
    method : "compiled" (the numba forward-backward with Fisher-identity gradients; CPU, one
        transition table per batch member), "scan" (the log-space parallel scan, autograd, any
        device) or "auto" (compiled where :func:`compiled_applies`, else scan)

    Returns a ``TorchDistribution`` with batch shape ``broadcast(batch, (B,))`` and event shape
    ``(T,)``, whose ``log_prob(observations)`` is ln P(o, r | a, theta) per episode by the scan
    (differentiable in the tables). It has no sampler: it is for observed sites.
    """
    tables = {"initial": initial, "transition": transition, "observation": observation}
    if not tied:
        if initial_observation is None:
            raise ValueError("per-action observations (tied=False) need initial_observation")
        tables["initial_observation"] = initial_observation
    if reward is not None:
        if reward_symbols is None:
            raise ValueError("a reward table needs the reward symbols")
        tables["reward"] = reward
    if method not in ("auto", "compiled", "scan"):
        raise ValueError(f"method must be 'auto', 'compiled' or 'scan', got {method!r}")
    return _distribution_class()(tables, actions, lengths, tied, reward_symbols, method=method)


def _log_prob(tables, obs, actions, lengths, tied, reward_symbols, method="auto"):
    """ln P(o, r | a, theta) per episode (see :func:`episode_likelihood`)."""
    log = {k: v.log() for k, v in tables.items()}
    lt = log["transition"]
    A, S = lt.shape[-3], lt.shape[-1]
    obs = obs.reshape(obs.shape[-2:]) if obs.dim() > 2 else obs  # the same observations in every batch member
    B, T = obs.shape
    shapes = [log["initial"].shape[:-1], lt.shape[:-3], lengths.shape]
    if tied:
        Z = log["observation"]  # (..., S, O)
        shapes.append(Z.shape[:-2])
        batch = torch.broadcast_shapes(*shapes)
        lL = _lookup(Z.transpose(-1, -2), obs, batch)
    else:
        Z, Z0 = log["observation"], log["initial_observation"]  # (..., A, S, O), (..., S, O)
        shapes += [Z.shape[:-3], Z0.shape[:-2]]
        batch = torch.broadcast_shapes(*shapes)
        O = Z.shape[-1]
        tab = torch.cat([Z0.expand(batch + Z0.shape[-2:]).unsqueeze(-3), Z.expand(batch + Z.shape[-3:])], -3)
        tab = tab.transpose(-1, -2).reshape(batch + ((A + 1) * O, S))
        e = torch.cat([torch.zeros_like(obs[:, :1]), actions + 1], 1)
        lL = _lookup(tab, e * O + obs, batch)
    if "reward" in log and T > 1:
        R = log["reward"]  # (..., A, S, K)
        K = R.shape[-1]
        batch = torch.broadcast_shapes(batch, R.shape[:-3])
        lR = _lookup(R.expand(batch + R.shape[-3:]).transpose(-1, -2).reshape(batch + (A * K, S)),
                     actions * K + reward_symbols, batch)
        valid = torch.arange(T - 1, device=obs.device) < (lengths - 1).unsqueeze(-1)
        lR = torch.where(valid.unsqueeze(-1), lR, torch.zeros_like(lR))
        lL = torch.cat([lL[..., :-1, :] + lR, lL[..., -1:, :]], -2)
    if method == "compiled" and not compiled_applies(lt, lL):
        raise ValueError("the compiled likelihood needs CPU tensors and one transition table per batch member "
                         "(not per episode); use method='scan'")
    if method == "compiled" or (method == "auto" and compiled_applies(lt, lL)):
        return compiled_log_likelihood(log["initial"].exp(), tables["transition"], lL.exp(), actions, lengths)
    return scan_log_likelihood(log["initial"], lt, lL, actions, lengths)


# --------------------------------------------------------------------------- compiled, differentiable
def compiled_applies(transition: Tensor, likelihood: Tensor) -> bool:
    """The compiled path needs the CPU, float64-compatible tensors and one transition table per
    batch member shared by all episodes (``transition`` ``batch' + (1, A, S, S)`` or unbatched)."""
    if transition.device.type != "cpu" or likelihood.device.type != "cpu":
        return False
    tb = transition.shape[:-3]
    if len(tb) and tb[-1] != 1:
        return False
    try:
        import numba  # noqa: F401
    except ImportError:  # pragma: no cover
        return False
    return True


def _np(x):
    import numpy as np

    return np.ascontiguousarray(x.detach().to(torch.float64).numpy())


class _CompiledLogLikelihood(torch.autograd.Function):
    """ln P(o | a) per episode by the compiled forward-backward; the backward pass uses the
    Fisher identity d ln P / d theta = (expected count of theta) / theta, with the counts the
    same pass computes (first derivatives only)."""

    @staticmethod
    def forward(ctx, initial, transition, likelihood, actions, lengths):
        from .hmm_kernels import forward_backward_kernel

        ll, gamma, xi, ic, status = forward_backward_kernel(_np(initial), _np(transition), _np(likelihood),
                                                           _np_long(actions), _np_long(lengths))
        if status[0] >= 0:
            raise ValueError(f"episode {int(status[0])} has probability zero at step {int(status[1])} "
                             "under these parameters")
        ctx.save_for_backward(initial, transition, likelihood, actions, lengths)
        ctx.gamma, ctx.xi = gamma, xi
        return torch.from_numpy(ll).to(likelihood.dtype)

    @staticmethod
    def backward(ctx, grad):
        import numpy as np

        from .hmm_kernels import forward_backward_kernel

        initial, transition, likelihood, actions, lengths = ctx.saved_tensors
        g = grad.detach().to(torch.float64)
        if bool((g == g[0]).all()):
            xi = torch.from_numpy(ctx.xi) * g[0]
        else:
            _, _, xi_np, _, _ = forward_backward_kernel(_np(initial), _np(transition), _np(likelihood),
                                                        _np_long(actions), _np_long(lengths),
                                                        np.ascontiguousarray(g.numpy()))
            xi = torch.from_numpy(xi_np)
        gamma = torch.from_numpy(ctx.gamma) * g.reshape(-1, 1, 1)

        def ratio(num, den):
            num = num.to(den.dtype)
            return torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(den))

        return ratio(gamma[:, 0], initial), ratio(xi, transition), ratio(gamma, likelihood), None, None


def _np_long(x):
    import numpy as np

    return np.ascontiguousarray(x.detach().to(torch.long).numpy())


def compiled_log_likelihood(initial: Tensor, transition: Tensor, likelihood: Tensor, actions: Tensor,
                            lengths: Tensor) -> Tensor:
    """ln P(o | a) per episode (probabilities in; shapes as :func:`scan_log_likelihood`, with the
    condition of :func:`compiled_applies`), differentiable once, by the compiled kernel: one call
    per batch member of the parameters (e.g. per vectorised particle)."""
    B, T, S = likelihood.shape[-3:]
    A = transition.shape[-3]
    batch = torch.broadcast_shapes(initial.shape[:-1], transition.shape[:-3], likelihood.shape[:-2], (B,))
    outer = batch[:-1]
    n = 1
    for d in outer:
        n *= d
    ini = initial.expand(batch + (S,)).reshape(n, B, S)
    tr = transition.expand(outer + (1, A, S, S)).reshape(n, A, S, S)
    lik = likelihood.expand(batch + (T, S)).reshape(n, B, T, S)
    acts = actions.clamp(0, A - 1) if actions.numel() else actions
    out = [_CompiledLogLikelihood.apply(ini[i], tr[i], lik[i], acts, lengths) for i in range(n)]
    return torch.stack(out).reshape(batch)
