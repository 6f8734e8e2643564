"""Collapsed Gibbs sampling for the infinite topological map (thesis 7.3.2) as a Pyro MCMC
kernel. The sweep itself is :func:`ignota.inference.map_gibbs.step`; this module builds the data
and the kernel for the ITM, with either collapsed network model (``edge_model="exact"``, the
generative model with C and E summed out, or ``"thesis"``, eq. 7.13-7.25 as an urn)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from ignota.inference.map_gibbs import MapGibbsKernel, make_data
from ignota.models.itm import ITMPrior, default_capacity

if TYPE_CHECKING:
    from ignota.models.sensors import Sensor

__all__ = ["ITMGibbs"]


class ITMGibbs(MapGibbsKernel):
    """``ITMGibbs(sensor, observations, g=0.5, capacity=None, edge_model="exact", seed=0)``.

    ``capacity`` is the model's truncation (labels ``0..K-1``); by default it starts at
    :func:`ignota.models.itm.default_capacity` ``(g, T)`` and grows with the labels in use
    (:func:`ignota.inference.map_gibbs.grown_data`: the chain then targets the model truncated
    at ``T`` labels); a given ``capacity`` stays fixed. Use under ``pyro.infer.MCMC`` or with
    :func:`ignota.inference.map_gibbs.run_mcmc`.
    """

    def __init__(self, sensor: Sensor, observations: Any, g: float = 0.5, capacity: int | None = None, edge_model: str = "exact",
                 seed: int = 0, generator: torch.Generator | None = None, init: str = "random", prepared: bool = False,
                 split_merge: int = 0, blocked: int = 0, block_length: int = 8, allocation: str = "random",
                 compiled: bool = True, thesis_update: str = "gibbs", gibbs: bool = True,
                 pair_temperature: float | None = None):
        data0 = observations if prepared else sensor.prepare(observations)
        T = sensor.num_observations(data0)
        K = default_capacity(g, T) if capacity is None else int(capacity)
        prior = ITMPrior(g=float(g), capacity=K, edge_model=edge_model)
        super().__init__(make_data(sensor, data0, prior, prepared=True), seed=seed, generator=generator, init=init,
                         split_merge=split_merge, blocked=blocked, block_length=block_length, grow=capacity is None,
                         allocation=allocation, compiled=compiled,
                         thesis_update=thesis_update, gibbs=gibbs, pair_temperature=pair_temperature)
