"""Smoothed posteriors from the log-space parallel scan (thesis eq. 6.13-6.23): the marginals
are the gradients of the log-likelihood of :mod:`ignota.models.action_hmm`,
gamma_t(s) = d ln P / d ln L_t(s) and xi_t(s, s') = d ln P / d ln T[a_{t-1}, s, s'] (per step),
so :func:`scan_forward_backward` returns what the recursion returns. Shapes as there.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ignota.models.action_hmm import _batch_shape, _log_likelihood, log_matmul, scan_log_likelihood, step_matrices

__all__ = ["log_matmul", "scan_log_likelihood", "scan_forward_backward", "step_matrices"]


def scan_forward_backward(log_initial: Tensor, log_transition: Tensor, log_likelihood: Tensor, actions: Tensor,
                          lengths: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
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
