"""The probabilistic topological map (PTM; Ranganathan and Dellaert; thesis 7.4) with a
Dirichlet-process prior: a Chinese restaurant process partition of the observations, one
place per block, the same sensors as the ITM (:mod:`ignota.models.sensors`). Edges play no role
in the model; they are synthesised afterwards from consecutive observations
(:func:`synthesised_edges`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch

if TYPE_CHECKING:
    from .sensors import Sensor

__all__ = ["PTMPrior", "crp_log_prob", "canonical_partition", "synthesised_edges", "ptm_model", "sample_ptm"]


@dataclass(frozen=True)
class PTMPrior:
    """CRP concentration ``alpha > 0`` (thesis 7.5.1 uses 5)."""

    alpha: float = 5.0

    def __post_init__(self):
        if not float(self.alpha) > 0.0:
            raise ValueError(f"PTMPrior: alpha must be positive, got {self.alpha}")

    def log_partition(self, places: Sequence[int]) -> float:
        return crp_log_prob(places, self.alpha)


def canonical_partition(places: Sequence[int]) -> tuple[int, ...]:
    """Relabel places in order of first appearance: ``(3, 0, 3, 5) -> (0, 1, 0, 2)``."""
    seen: dict[int, int] = {}
    return tuple(seen.setdefault(int(p), len(seen)) for p in places)


def crp_log_prob(places: Sequence[int], alpha: float) -> float:
    """``log P(partition)`` under CRP(alpha): ``B log alpha + sum_b lgamma(n_b) + lgamma(alpha)
    - lgamma(alpha + T)`` for ``B`` blocks of sizes ``n_b``."""
    z = canonical_partition(places)
    sizes = np.bincount(np.asarray(z, dtype=np.int64)) if z else np.zeros(0, dtype=np.int64)
    return float(len(sizes) * math.log(alpha) + sum(math.lgamma(n) for n in sizes)
                 + math.lgamma(alpha) - math.lgamma(alpha + len(z)))


def synthesised_edges(places: Sequence[int], capacity: int | None = None) -> np.ndarray:
    """Counts of consecutive observations in different places, symmetric, shape (K, K): the
    PTM's after-the-fact edges (thesis 7.4)."""
    z = [int(p) for p in places]
    K = capacity or (max(z) + 1 if z else 0)
    out = np.zeros((K, K))
    for a, b in zip(z[:-1], z[1:]):
        if a != b:
            out[a, b] += 1.0
            out[b, a] += 1.0
    return out


def ptm_model(sensor: Sensor, num_observations: int, prior: PTMPrior, observations: Any = None) -> torch.Tensor:
    """The PTM as a Pyro model: ``z_t`` from the CRP's sequential form, a place's theta drawn
    when it opens, ``x_t ~ F(theta_{z_t})``. Returns the (T,) long tensor of places."""
    import pyro
    import pyro.distributions as dist

    sizes: list[float] = []
    thetas: list = []
    places = []
    for t in range(num_observations):
        weights = torch.tensor(sizes + [float(prior.alpha)])
        z = int(pyro.sample(f"z_{t}", dist.Categorical(weights / weights.sum())))
        if z == len(sizes):
            sizes.append(0.0)
            thetas.append(sensor.pyro_parameters(f"theta_{z}"))
        sizes[z] += 1.0
        obs_t = None if observations is None else (
            tuple(o[t] for o in observations) if isinstance(observations, tuple) else observations[t])
        sensor.pyro_observation(f"x_{t}", thetas[z], obs_t)
        places.append(z)
    return torch.tensor(places)


def sample_ptm(prior: PTMPrior, sensor: Sensor, num_observations: int,
               generator: torch.Generator) -> tuple[torch.Tensor, list[Any], Any]:
    """Draw a partition, per-place theta and observations, randomness only from ``generator``.
    Returns ``(places (T,) long, parameters list, observations)``."""
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"sample_ptm: generator must be a torch.Generator, got {type(generator).__name__}")
    sizes: list[float] = []
    params, places, xs = [], [], []
    for _ in range(num_observations):
        w = torch.tensor(sizes + [float(prior.alpha)])
        z = int(torch.multinomial(w, 1, generator=generator))
        if z == len(sizes):
            sizes.append(0.0)
            params.append(sensor.sample_parameters(generator))
        sizes[z] += 1.0
        places.append(z)
        xs.append(sensor.sample_observation(params[z], generator))
    return torch.tensor(places), params, sensor.stack(xs)
