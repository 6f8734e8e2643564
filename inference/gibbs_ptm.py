"""Collapsed Gibbs sampling for the PTM baseline (Ranganathan and Dellaert; thesis 7.4): a
Chinese restaurant process partition with the ITM's sensors, as a Pyro MCMC kernel around the
shared :func:`ignota.inference.map_gibbs.step`. Edges are synthesised afterwards
(:func:`ignota.models.ptm.synthesised_edges`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from ignota.inference.map_gibbs import MapGibbsKernel, make_data
from ignota.models.ptm import PTMPrior

if TYPE_CHECKING:
    from ignota.models.sensors import Sensor

__all__ = ["PTMGibbs"]


class PTMGibbs(MapGibbsKernel):
    """``PTMGibbs(sensor, observations, alpha=5.0, seed=0)``; capacity ``T`` labels."""

    def __init__(self, sensor: Sensor, observations: Any, alpha: float = 5.0, seed: int = 0, generator: torch.Generator | None = None,
                 init: str = "random", prepared: bool = False, split_merge: int = 0, blocked: int = 0,
                 block_length: int = 8, allocation: str = "random", compiled: bool = True,
                 gibbs: bool = True, pair_temperature: float | None = None):
        data0 = observations if prepared else sensor.prepare(observations)
        super().__init__(make_data(sensor, data0, PTMPrior(float(alpha)), prepared=True), seed=seed,
                         generator=generator, init=init, split_merge=split_merge, blocked=blocked,
                         block_length=block_length, allocation=allocation, compiled=compiled, gibbs=gibbs,
                         pair_temperature=pair_temperature)
