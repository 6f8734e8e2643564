"""Viterbi decoding conditioned on actions: the most probable hidden path of each episode
(the max-product counterpart of the forward recursion, thesis eq. 6.16-6.17).

delta_1 = ln I + ln L_1; delta_t(s') = max_s (delta_{t-1}(s) + ln T[a_{t-1}, s, s']) + ln L_t(s');
the path is read back from the argmaxes. Shapes as :mod:`.forward_backward`: ``initial`` ``(S,)``
or ``(B, S)``, ``transition`` ``(A, S, S)``, ``likelihood`` ``(B, T, S)``, ``actions`` ``(B, T - 1)``,
``lengths`` ``(B,)``. Ties go to the lowest state index.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from ignota.models.bayes_pomdp import EpisodeBatch, POMDPParameters

from .forward_backward import _checked, _numba_available

__all__ = ["viterbi", "decode"]


def viterbi(initial: Tensor, transition: Tensor, likelihood: Tensor, actions: Tensor,
            lengths: Tensor | None = None, method: str = "auto") -> tuple[Tensor, Tensor]:
    """(paths LongTensor ``(B, T)``, 0 past each end; ln P(best path, o | a) ``(B,)``).

    ``method``: "numba" (compiled, CPU), "loop" (torch, batched over episodes, any device) or
    "auto" (numba on the CPU when available)."""
    if method not in ("auto", "numba", "loop"):
        raise ValueError(f"method must be 'auto', 'numba' or 'loop', got {method!r}")
    actions, lengths = _checked(initial, transition, likelihood, actions, lengths)
    B, T, S = likelihood.shape
    with torch.no_grad():
        li = initial.log().expand(B, S)
        lt = transition.log()
        lL = likelihood.log()
        if method == "auto":
            method = "numba" if likelihood.device.type == "cpu" and _numba_available() else "loop"
        acts = actions.clamp(0, transition.shape[0] - 1) if actions.numel() else actions
        if method == "numba":
            import numpy as np

            from .fb_numba import viterbi_kernel

            np64 = lambda x: np.ascontiguousarray(x.to("cpu", torch.float64).numpy())  # noqa: E731
            paths, best = viterbi_kernel(np64(li), np64(lt), np64(lL), np.ascontiguousarray(acts.cpu().numpy()),
                                         np.ascontiguousarray(lengths.cpu().numpy()))
            return (torch.from_numpy(paths).to(likelihood.device),
                    torch.from_numpy(best).to(device=likelihood.device, dtype=likelihood.dtype))
        return _viterbi_loop(li, lt, lL, acts, lengths)


def _viterbi_loop(li, lt, lL, acts, lengths):
    B, T, S = lL.shape
    delta = li + lL[:, 0]
    back = torch.zeros(B, T, S, dtype=torch.long, device=lL.device)
    eye = torch.arange(S, device=lL.device).expand(B, S)
    for t in range(1, T):
        scores = delta.unsqueeze(-1) + lt[acts[:, t - 1]]  # (B, S, S)
        best, arg = scores.max(-2)
        inside = (t < lengths).unsqueeze(-1)
        delta = torch.where(inside, best + lL[:, t], delta)
        back[:, t] = torch.where(inside, arg, eye)
    score, state = delta.max(-1)
    paths = torch.zeros(B, T, dtype=torch.long, device=lL.device)
    paths[:, T - 1] = state
    for t in range(T - 1, 0, -1):
        state = back[:, t].gather(1, state.unsqueeze(1)).squeeze(1)
        paths[:, t - 1] = state
    paths = torch.where(torch.arange(T, device=lL.device) < lengths.unsqueeze(1), paths, torch.zeros_like(paths))
    return paths, score


def decode(params: POMDPParameters, batch: EpisodeBatch, reward_symbols: Tensor | None = None, method: str = "auto") -> tuple[Tensor, Tensor]:
    """Viterbi paths of an :class:`~ignota.models.bayes_pomdp.EpisodeBatch` under point parameters
    (:class:`~ignota.models.bayes_pomdp.POMDPParameters`), rewards included when the model has a
    reward table (then ``reward_symbols``, default the batch's)."""
    if params.reward is not None and reward_symbols is None:
        reward_symbols = batch.reward_symbols()
    lik = params.likelihood(batch, reward_symbols)
    return viterbi(params.initial, params.transition, lik, batch.actions, batch.lengths, method)
