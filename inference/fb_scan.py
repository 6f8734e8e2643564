"""Log-space parallel scan for the action-conditioned HMM: a differentiable log-likelihood, and
posteriors as its gradients (thesis eq. 6.13-6.23 as an associative product over time).

ln P(o_{1:T} | a) = logsumexp_{s, s'} (v_1[s] + (M_2 M_3 ... M_T)[s, s']), with
v_1 = ln I + ln L_1 and M_t[s, s'] = ln T[a_{t-1}, s, s'] + ln L_t[s'] multiplied in the
(logsumexp, +) semiring. The product is reduced pairwise over time (as
``pyro.distributions.hmm._sequential_logmatmulexp``): log2(T) batched matrix products instead of
T sequential steps, which suits a GPU and autograd. The smoothed marginals are the gradients of
the log-likelihood: gamma_t(s) = d ln P / d ln L_t(s), xi_t(s, s') = d ln P / d ln T[a_{t-1}, s, s']
(per step), so :func:`scan_forward_backward` returns what the recursion returns.

Steps past an episode's end multiply by the identity (log-space: 0 on the diagonal, -inf off it).
Shapes (batch on the left, then time, then state), with ``batch`` any shape broadcast against
the episodes' ``(B,)``:

- ``log_initial`` ``batch + (S,)``; ``log_transition`` ``batch + (A, S, S)``;
  ``log_likelihood`` ``batch + (B, T, S)`` (or ``(B, T, S)``); ``actions`` ``(B, T - 1)``;
  ``lengths`` ``(B,)``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["log_matmul", "scan_log_likelihood", "scan_forward_backward", "step_matrices"]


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


def step_matrices(log_transition: Tensor, actions: Tensor, lengths: Tensor | None, batch_shape) -> Tensor:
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


def scan_forward_backward(log_initial: Tensor, log_transition: Tensor, log_likelihood: Tensor, actions: Tensor,
                          lengths: Tensor | None = None):
    """(log_lik ``batch``, gamma ``batch + (T, S)``, xi per step ``batch + (T - 1, S, S)``) by the
    gradient identities of the module docstring. gamma and xi are zero past each episode's end."""
    batch = _batch_shape(log_initial, log_transition, log_likelihood)
    with torch.enable_grad():
        li = log_initial.detach()
        lL = log_likelihood.detach().expand(batch + log_likelihood.shape[-2:]).clone().requires_grad_(True)
        T = lL.shape[-2]
        if T == 1:
            ll = _log_likelihood(li, None, lL, lengths)
            (g,) = torch.autograd.grad(ll.sum(), lL)
            return ll.detach(), g, lL.new_zeros(batch + (0,) + log_transition.shape[-2:])
        steps = step_matrices(log_transition.detach(), actions, lengths, batch).detach().requires_grad_(True)
        ll = _log_likelihood(li, steps, lL, lengths)
        g, xi = torch.autograd.grad(ll.sum(), (lL, steps))
    if lengths is not None:
        g = g * (torch.arange(T, device=g.device) < lengths.unsqueeze(-1)).unsqueeze(-1)
        xi = xi * (torch.arange(T - 1, device=g.device) < (lengths - 1).unsqueeze(-1)).unsqueeze(-1).unsqueeze(-1)
    return ll.detach(), g, xi
