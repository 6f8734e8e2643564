"""The infinite topological map (ITM, thesis 7.2; summary 7.2.3) as a Pyro generative model, and
the collapsed network models the Gibbs sampler of :mod:`ignota.inference.gibbs_itm` targets.

Generative model (truncated at ``capacity = K`` places, labelled ``j = 1..K``)
-----------------------------------------------------------------------------
- weights ``q_j = g^j`` (eq. 7.10), ``C_ij ~ Beta(q_j, 1 - q_j)``, ``E_ij ~ Bernoulli(C_ij)``
  for all ``i, j <= K`` (self-loops allowed: the model does not exclude them);
- every place has sensor parameters ``theta_j ~ H``;
- the walk starts at place ``z_1 = j`` with probability ``q_j / sum_k q_k`` (the thesis does not
  say; we use the same geometric weights, so label 1 is the likeliest start), then moves uniformly
  among the current place's edges (eq. 7.6). A place without edges ends the walk (the data set
  is then shorter than asked: :func:`sample_itm` reports it, the Pyro model masks it);
- observation ``x_t ~ F(theta_{z_t})``.

Truncation: the infinite model puts edge weight ``g^j`` on label ``j``, so labels past
``K = ceil(log(1e-16) / log(g))`` (54 for ``g = 0.5``) have edge probability below 1e-16; the
samplers use ``min(T, that K)`` unless told otherwise. All exact computations are exact for the
truncated model.

The two collapsed network models (``edge_model``)
-------------------------------------------------
``"exact"``: ``C`` and ``E`` summed out of the model above. ``C`` enters only through ``E``, so
marginally ``E_ij ~ Bernoulli(q_j)`` independently, and a walk's probability is a product over
places ``i`` with successor set ``S_i`` (distinct) and ``m_i`` departures:
``f(S, m) = prod_{j in S} q_j * E[(|S| + N_{-S})^(-m)]``, ``N_{-S}`` Poisson-binomial with the
probabilities ``q_k, k not in S`` (docs/deviations.md, Chapter 7).

``"thesis"``: the thesis' collapsed model (eq. 7.13-7.25) read as a sequential urn: the walk
leaves place ``i`` for ``j`` with probability ``w_ij / W_i`` where ``w_ij = (q_j + t_ij) /
(1 + t_ij)`` (eq. 7.15), ``t_ij`` the transitions ``i -> j`` taken so far, and ``W_i = sum_j
w_ij`` (eq. 7.23 with the truncated sum ``sum_{j<=K} q_j`` in place of ``1/(1-g)``). Not
exchangeable, but a normalised joint over walks, for which the sampler is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch

if TYPE_CHECKING:
    from .sensors import Sensor

__all__ = [
    "EDGE_MODELS",
    "ITMPrior",
    "ITMSample",
    "default_capacity",
    "geometric_weights",
    "poisson_binomial",
    "pb_support",
    "itm_model",
    "sample_itm",
]

EDGE_MODELS = ("exact", "thesis")


def default_capacity(g: float, num_observations: int | None = None, cutoff: float = 1e-16) -> int:
    """The truncation: labels whose weight ``g^j`` is at least ``cutoff``, at most ``T``."""
    k = max(1, int(math.ceil(math.log(cutoff) / math.log(g))))
    return min(k, num_observations) if num_observations else k


def geometric_weights(g: float, capacity: int) -> np.ndarray:
    """``q_j = g^j`` for ``j = 1..capacity`` (eq. 7.10), shape ``(capacity,)``."""
    return g ** np.arange(1, capacity + 1, dtype=np.float64)


def pb_support(probs: np.ndarray, tail: float = 1e-20) -> int:
    """Length ``L`` of the Poisson-binomial support kept: all of it (``len(probs) + 1``) or, when
    shorter, the least ``L`` with Chernoff bound ``P(N >= L) <= e^-mu (e mu / L)^L < tail``."""
    mu = float(np.sum(probs))
    n = len(probs) + 1
    for length in range(max(1, int(math.ceil(mu)) + 1), n):
        if -mu + length * (1.0 + math.log(max(mu, 1e-300)) - math.log(length)) < math.log(tail):
            return length
    return n


def poisson_binomial(probs: np.ndarray, length: int | None = None) -> np.ndarray:
    """pmf of the number of successes of independent Bernoulli(probs), entries ``0..length-1``
    (the whole support by default), by the usual O(n * length) recursion."""
    probs = np.asarray(probs, dtype=np.float64)
    length = len(probs) + 1 if length is None else length
    p = np.zeros(length)
    p[0] = 1.0
    for q in probs:
        p[1:] = p[1:] * (1.0 - q) + p[:-1] * q
        p[0] *= 1.0 - q
    return p


@dataclass(frozen=True)
class ITMPrior:
    """The ITM network prior: ratio ``g`` in (0, 1), truncation ``capacity``, and which collapsed
    network model to use (``"exact"`` or ``"thesis"``, see the module docstring)."""

    g: float = 0.5
    capacity: int = 54
    edge_model: str = "exact"

    def __post_init__(self):
        if not (0.0 < float(self.g) < 1.0):
            raise ValueError(f"ITMPrior: g must lie in (0, 1), got {self.g}")
        if not isinstance(self.capacity, (int, np.integer)) or self.capacity < 1:
            raise ValueError(f"ITMPrior: capacity must be a positive int, got {self.capacity!r}")
        if self.edge_model not in EDGE_MODELS:
            raise ValueError(f"ITMPrior: edge_model must be one of {EDGE_MODELS}, got {self.edge_model!r}")

    @property
    def weights(self) -> np.ndarray:
        return geometric_weights(self.g, self.capacity)

    def log_start(self) -> np.ndarray:
        """``log P(z_1 = j)``, shape ``(capacity,)``."""
        q = self.weights
        return np.log(q) - math.log(q.sum())

    def place_log_factor(self, successors: Sequence[int]) -> float:
        """Log probability of one place's departures, ``successors`` in time order (0-based
        labels): ``log f(S, m)`` for the exact model, the urn product for the thesis model."""
        q = self.weights
        successors = [int(j) for j in successors]
        if not successors:
            return 0.0
        if self.edge_model == "exact":
            support = sorted(set(successors))
            rest = np.delete(q, support)
            pmf = poisson_binomial(rest)
            n = np.arange(len(pmf), dtype=np.float64)
            s, m = len(support), len(successors)
            with np.errstate(divide="ignore"):
                return float(np.log(q[support]).sum() + np.log(np.sum(pmf * (s + n) ** (-float(m)))))
        counts = np.zeros(self.capacity)
        total = 0.0
        for j in successors:
            w = (q + counts) / (1.0 + counts)
            total += math.log(w[j]) - math.log(w.sum())
            counts[j] += 1.0
        return total

    def log_walk(self, places: Sequence[int]) -> float:
        """``log P(z_1..z_T)`` of a walk of 0-based labels under the collapsed network model."""
        z = [int(p) for p in places]
        if any(p < 0 or p >= self.capacity for p in z):
            raise ValueError(f"ITMPrior.log_walk: labels must lie in 0..{self.capacity - 1}, got {z}")
        if not z:
            return 0.0
        departures: dict[int, list[int]] = {}
        for a, b in zip(z[:-1], z[1:]):
            departures.setdefault(a, []).append(b)
        return float(self.log_start()[z[0]] + sum(self.place_log_factor(v) for _, v in sorted(departures.items())))


@dataclass
class ITMSample:
    """A map and data set drawn from the ITM prior (:func:`sample_itm`).

    edges : (K, K) tensor of 0/1, ``E[i, j]``; connection : (K, K) tensor, ``C[i, j]``
    parameters : list of K per-place sensor parameters; places : (T,) long tensor, 0-based
    observations : what ``sensor.prepare`` accepts; complete : False when the walk stopped early
    """

    edges: torch.Tensor
    connection: torch.Tensor
    parameters: list
    places: torch.Tensor
    observations: object
    complete: bool


def _beta(a: torch.Tensor, b: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    x = torch._standard_gamma(a, generator=generator)
    y = torch._standard_gamma(b, generator=generator)
    s = x + y
    # both Gammas underflow for tiny a, b: the Beta's mass then sits at 0 and 1 in ratio a : b
    tie = s <= 0
    out = torch.where(tie, torch.zeros_like(s), x / torch.where(tie, torch.ones_like(s), s))
    if bool(tie.any()):
        u = torch.rand(a.shape, generator=generator, dtype=a.dtype)
        out = torch.where(tie, (u < a / (a + b)).to(a.dtype), out)
    return out


def sample_itm(prior: ITMPrior, sensor: Sensor, num_observations: int, generator: torch.Generator,
               start: int | None = None) -> ITMSample:
    """Draw ``C``, ``E``, theta, a walk of ``num_observations`` places and its observations from
    the (truncated) generative model, with randomness only from ``generator``."""
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"sample_itm: generator must be a torch.Generator, got {type(generator).__name__}")
    if num_observations < 1:
        raise ValueError(f"sample_itm: num_observations must be positive, got {num_observations}")
    K = prior.capacity
    q = torch.as_tensor(prior.weights)
    conn = _beta(q.expand(K, K).clone(), (1.0 - q).expand(K, K).clone(), generator)
    edges = (torch.rand(K, K, generator=generator) < conn).to(torch.get_default_dtype())
    params = [sensor.sample_parameters(generator) for _ in range(K)]
    if start is None:
        z = int(torch.multinomial(q / q.sum(), 1, generator=generator))
    else:
        z = int(start)
    places, xs, complete = [], [], True
    for t in range(num_observations):
        places.append(z)
        xs.append(sensor.sample_observation(params[z], generator))
        if t + 1 < num_observations:
            row = edges[z]
            if float(row.sum()) == 0.0:
                complete = False
                break
            z = int(torch.multinomial(row, 1, generator=generator))
    return ITMSample(edges, conn, params, torch.tensor(places), sensor.stack(xs), complete)


def itm_model(sensor: Sensor, num_observations: int, prior: ITMPrior, num_maps: int = 1,
              observations: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The ITM as a Pyro model, vectorised over ``num_maps`` independent maps (plate ``maps``).

    Sites: ``C`` and ``E`` of shape ``(num_maps, K, K)`` (``edge_model="exact"``; the thesis'
    urn model has no ``C``/``E`` and draws transitions from its counts instead), ``theta`` per
    place (through ``sensor.pyro_parameters``), ``z_t`` of shape ``(num_maps,)`` and ``x_t``.
    Returns ``(places, alive)``: ``(num_maps, T)`` long labels and a bool mask that is False
    from the first step a walk could not take (a place without edges). From there on the walk's
    ``z_t`` and ``x_t`` sites are masked (``pyro.poutine.mask``): they add nothing to the log
    density, so a trace of a dead walk scores only what the walk produced.
    """
    import pyro
    import pyro.distributions as dist

    K = prior.capacity
    q = torch.as_tensor(prior.weights)
    maps = pyro.plate("maps", num_maps, dim=-1)
    with maps:
        if prior.edge_model == "exact":
            conn = pyro.sample("C", dist.Beta(q.expand(K, K), (1.0 - q).expand(K, K)).to_event(2))
            edges = pyro.sample("E", dist.Bernoulli(conn).to_event(2))
        counts = torch.zeros(num_maps, K, K)
        with pyro.plate("places", K, dim=-2):
            theta = sensor.pyro_parameters("theta")
        z = pyro.sample("z_0", dist.Categorical(q / q.sum()).expand([num_maps]))
        rows = torch.arange(num_maps)
        alive = torch.ones(num_maps, dtype=torch.bool)
        places, alives = [z], [alive]
        for t in range(num_observations):
            obs_t = None if observations is None else _index_obs(observations, t)
            with pyro.poutine.mask(mask=alive):  # a dead walk observes nothing
                sensor.pyro_observation(f"x_{t}", _index_theta(theta, rows, z), obs_t)
            if t + 1 == num_observations:
                break
            if prior.edge_model == "exact":
                row = edges[rows, z]
            else:
                c = counts[rows, z]
                row = (q + c) / (1.0 + c)
            deg = row.sum(-1, keepdim=True)
            alive = alive & (deg[:, 0] > 0)
            probs = torch.where(deg > 0, row / deg.clamp_min(1e-300), torch.full_like(row, 1.0 / K))
            with pyro.poutine.mask(mask=alive):  # nor moves: the step could not be taken
                z_next = pyro.sample(f"z_{t + 1}", dist.Categorical(probs))
            counts[rows, z, z_next] += 1.0
            z = z_next
            places.append(z)
            alives.append(alive)
    return torch.stack(places, -1), torch.stack(alives, -1)


def _index_theta(theta, rows, z):
    if isinstance(theta, tuple):
        return tuple(_index_theta(th, rows, z) for th in theta)
    return theta[z, rows]  # plate dims: places -2, maps -1


def _index_obs(observations, t):
    if isinstance(observations, tuple):
        return tuple(o[t] for o in observations)
    return observations[t]
