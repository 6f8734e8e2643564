"""The parts of EM shared by Baum-Welch and VBEM (thesis 6.3.2-6.3.3): the E-step over a POMDP,
the reward treatments, known rows and the bound monitor.

Rewards (thesis 6.3.3, "Incorporating Rewards"): ``rewards="observation"`` models each reward as
a symbol emitted by (s_t, a_t) with its own table (learned like the observations);
``rewards="occupancy"`` leaves the likelihood alone and distributes each r_t over the states in
proportion to the state occupancy gamma_t; ``rewards=None`` ignores them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ignota.models.bayes_pomdp import EpisodeBatch, ExpectedCounts, FixedParts, POMDPParameters

from .forward_backward import expected_counts

__all__ = [
    "BoundDecreasedError",
    "ConvergenceMonitor",
    "REWARD_TREATMENTS",
    "e_step",
    "learned_reward",
    "prepare_rewards",
    "with_known",
]

REWARD_TREATMENTS = (None, "observation", "occupancy")


class BoundDecreasedError(RuntimeError):
    """EM's log-likelihood (or VBEM's F) decreased by more than round-off: a bug, not a user error."""


@dataclass
class ConvergenceMonitor:
    """Records the bound each iteration; raises :class:`BoundDecreasedError` when a value falls
    below the previous one by more than ``slack = round_off * max(1, |previous|)``; converged
    when the increase is below ``tolerance`` (absolute, as hmmlearn's monitor)."""

    tolerance: float = 1e-6
    round_off: float = 1e-9
    history: list[float] = field(default_factory=list)
    what: str = "log-likelihood"

    def report(self, value: float) -> None:
        if not math.isfinite(value):
            raise BoundDecreasedError(f"{self.what} is {value} at iteration {len(self.history) + 1}")
        if self.history:
            prev = self.history[-1]
            slack = self.round_off * max(1.0, abs(prev))
            if value < prev - slack:
                raise BoundDecreasedError(
                    f"{self.what} decreased at iteration {len(self.history) + 1}: {prev!r} -> {value!r} "
                    f"(by {prev - value:.3g}, round-off allowance {slack:.3g})"
                )
        self.history.append(float(value))

    @property
    def converged(self) -> bool:
        return len(self.history) >= 2 and self.history[-1] - self.history[-2] < self.tolerance


def prepare_rewards(batch: EpisodeBatch, rewards: str | None) -> tuple[Tensor, Tensor] | tuple[None, None]:
    """Check the reward treatment; return (reward_values (K,), reward_symbols (B, T - 1)) for
    "observation", else (None, None)."""
    if rewards not in REWARD_TREATMENTS:
        raise ValueError(f"rewards must be one of {REWARD_TREATMENTS}, got {rewards!r}")
    if rewards is not None and batch.rewards is None:
        raise ValueError(f"rewards={rewards!r} needs episodes with rewards")
    if rewards == "observation":
        values = batch.reward_values()
        return values, batch.reward_symbols(values)
    return None, None


def with_known(params: POMDPParameters, known: POMDPParameters | None, fixed: FixedParts | None) -> POMDPParameters:
    """``params`` with the fixed rows replaced by ``known``'s."""
    if fixed is None or not fixed.any():
        return params
    if known is None:
        raise ValueError("fixed parts need the known values: pass known=POMDPParameters(...)")

    def put(k, v):
        m = fixed.mask(k, v).unsqueeze(-1)
        return torch.where(m, getattr(known, k).to(v), v)

    return params.map(put)


def e_step(params: POMDPParameters, batch: EpisodeBatch, reward_symbols: Tensor | None = None,
           occupancy_rewards: bool = False) -> ExpectedCounts:
    """Expected counts under ``params`` (eq. 6.32-6.34) and the log-likelihood."""
    return expected_counts(params, batch, reward_symbols, occupancy_rewards)


def learned_reward(
    counts: ExpectedCounts, params: POMDPParameters, rewards: str | None, values: Tensor | None
) -> Tensor | None:
    if rewards == "observation":
        return params.expected_reward(values)
    if rewards == "occupancy":
        return counts.occupancy_reward()
    return None
