"""Sensor models for topological maps (thesis 7.3.1): a prior H over per-place parameters theta,
a likelihood F(x | theta), and the collapsed quantities the Gibbs samplers need.

The interface (:class:`Sensor`)
-------------------------------
A sensor is a small object. The samplers never look inside observations or statistics; they
only call these methods, so a user can write a sensor for a new kind of data:

``prepare(observations) -> data``
    Convert a data set of ``T`` observations into the sensor's own array form (for the built-in
    sensors a NumPy array with ``T`` rows). Everything below takes ``data`` and refers to an
    observation by its index ``t`` in ``0..T-1``.
``num_observations(data) -> int``
``empty_stats(data, capacity) -> stats``
    Sufficient statistics for ``capacity`` places, all empty. ``stats`` is any mutable object.
``add(stats, data, place, t)`` / ``remove(stats, data, place, t)``
    Assign observation ``t`` to / take it from ``place``; O(1) for conjugate sensors.
``log_predictive(stats, data, t) -> ndarray of shape (capacity,)``
    ``log p(x_t | observations currently at place k)`` for every place ``k`` at once (an empty
    place gives the prior predictive). Vectorised over places because a Gibbs step needs all.
``log_marginal(data, indices) -> float``
    ``log p(x_indices)`` of the observations ``indices`` all at one place, theta integrated out
    (closed form for conjugate sensors).

The samplers are exact for the joint ``prod_places exp(log_marginal(observations at place))``
provided ``log_predictive`` is the chain-rule increment of ``log_marginal`` (the tests of this
module check that for every built-in sensor). A non-conjugate sensor such as the thesis' laser
model (pairwise scan-matching errors, 7.3.1) may keep ``stats`` as a list of the observation
indices at each place and compute a predictive from them (``data`` then holds, say, the matrix
of pairwise match errors); if its predictive is not a chain-rule increment of any marginal, the
sampler targets no well-defined joint, which is the thesis' situation, and must be documented
by that sensor.

For simulation (the Pyro generative models in :mod:`ignota.models.itm`) a sensor also offers
``sample_parameters(generator) -> theta``, ``sample_observation(theta, generator) -> x`` and
``log_likelihood(theta, x) -> float``, and the Pyro sites ``pyro_parameters(name)`` /
``pyro_observation(name, theta, obs=None)``. ``stack(xs)`` turns a list of sampled observations
into what ``prepare`` accepts. A sensor without a generative form raises ``NotImplementedError``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch
from scipy.special import betaln

if TYPE_CHECKING:
    from numpy.typing import ArrayLike
    from pyro.distributions import TorchDistribution

__all__ = ["Sensor", "ObstacleSensor", "OdometrySensor", "ProductSensor"]

_LOG_2PI = math.log(2.0 * math.pi)


def _as_generator(generator) -> torch.Generator:
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
    return generator


class Sensor:
    """Base class of the sensor interface (see the module docstring). Subclasses implement
    every method; the base only supplies the Pyro sites from ``prior``/``likelihood``."""

    name = "sensor"

    # --- collapsed inference -------------------------------------------------------------
    def prepare(self, observations: Any) -> Any:
        raise NotImplementedError

    def num_observations(self, data: Any) -> int:
        return int(len(data))

    def empty_stats(self, data: Any, capacity: int) -> Any:
        raise NotImplementedError

    def add(self, stats: Any, data: Any, place: int, t: int) -> None:
        raise NotImplementedError

    def remove(self, stats: Any, data: Any, place: int, t: int) -> None:
        raise NotImplementedError

    def log_predictive(self, stats: Any, data: Any, t: int) -> np.ndarray:
        raise NotImplementedError

    def log_marginal(self, data: Any, indices: Sequence[int]) -> float:
        raise NotImplementedError

    def conjugate_form(self, data: Any) -> tuple[Any, ...] | None:
        """Optional fast path: ``(bern (T, Db), a (Db,), b (Db,), gauss (T, Dg), mu0 (Dg,),
        v0 (Dg,), v (Dg,))`` when the sensor is independent Beta-Bernoulli and known-variance
        Gaussian dimensions (the samplers then compile the whole sweep); ``None`` otherwise."""
        return None

    # --- generative form -----------------------------------------------------------------
    def prior(self) -> TorchDistribution:
        """H as a ``pyro.distributions`` object (event = one place's theta)."""
        raise NotImplementedError(f"{type(self).__name__} has no generative form")

    def likelihood(self, theta: Any) -> TorchDistribution:
        """F(. | theta) as a ``pyro.distributions`` object (event = one observation)."""
        raise NotImplementedError(f"{type(self).__name__} has no generative form")

    def sample_parameters(self, generator: torch.Generator) -> Any:
        raise NotImplementedError(f"{type(self).__name__} has no generative form")

    def sample_observation(self, theta: Any, generator: torch.Generator) -> Any:
        raise NotImplementedError(f"{type(self).__name__} has no generative form")

    def log_likelihood(self, theta: Any, x: Any) -> float:
        return float(self.likelihood(theta).log_prob(torch.as_tensor(x, dtype=torch.get_default_dtype())).sum())

    def stack(self, xs: list) -> Any:
        return torch.stack([torch.as_tensor(x) for x in xs]) if xs else torch.zeros(0)

    def pyro_parameters(self, name: str) -> Any:
        import pyro

        return pyro.sample(name, self.prior())

    def pyro_observation(self, name: str, theta: Any, obs: Any = None) -> Any:
        import pyro

        return pyro.sample(name, self.likelihood(theta), obs=obs)


class ObstacleSensor(Sensor):
    """Four-direction obstacle detector (thesis 7.3.1): ``x`` in {0,1}^D (D = 4: N, E, S, W),
    ``theta_d ~ Beta(a_d, b_d)``, ``F(x | theta) = prod_d theta_d^x_d (1 - theta_d)^(1 - x_d)``.

    Parameters
    ----------
    a, b : float or sequence of D floats, Beta prior pseudo-counts of 1 and 0 (thesis: 1, 1)
    dims : number of detectors D (default 4)
    """

    name = "obstacle"

    def __init__(self, a: float | Sequence[float] = 1.0, b: float | Sequence[float] = 1.0, dims: int = 4):
        if not isinstance(dims, int) or dims < 1:
            raise ValueError(f"ObstacleSensor: dims must be a positive int, got {dims!r}")
        self.dims = dims
        self.a = np.broadcast_to(np.asarray(a, dtype=np.float64), (dims,)).copy()
        self.b = np.broadcast_to(np.asarray(b, dtype=np.float64), (dims,)).copy()
        if not (np.all(self.a > 0) and np.all(self.b > 0)):
            raise ValueError(f"ObstacleSensor: Beta parameters must be positive, got a={self.a}, b={self.b}")

    def prepare(self, observations: ArrayLike) -> np.ndarray:
        x = np.asarray(torch.as_tensor(observations).cpu().numpy() if isinstance(observations, torch.Tensor) else observations,
                       dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.dims:
            raise ValueError(f"ObstacleSensor: observations must have shape (T, {self.dims}), got {x.shape}")
        if not np.all((x == 0) | (x == 1)):
            bad = np.argwhere((x != 0) & (x != 1))[0]
            raise ValueError(f"ObstacleSensor: observation {bad[0]} detector {bad[1]} is {x[tuple(bad)]}, expected 0 or 1")
        return x

    def empty_stats(self, data: np.ndarray, capacity: int) -> dict[str, np.ndarray]:
        return {"ones": np.zeros((capacity, self.dims)), "n": np.zeros(capacity)}

    def conjugate_form(self, data: np.ndarray) -> tuple[np.ndarray, ...]:
        e = np.zeros(0)
        return data, self.a, self.b, np.zeros((len(data), 0)), e, e, e

    def add(self, stats: dict[str, np.ndarray], data: np.ndarray, place: int, t: int) -> None:
        stats["ones"][place] += data[t]
        stats["n"][place] += 1.0

    def remove(self, stats: dict[str, np.ndarray], data: np.ndarray, place: int, t: int) -> None:
        stats["ones"][place] -= data[t]
        stats["n"][place] -= 1.0

    def log_predictive(self, stats: dict[str, np.ndarray], data: np.ndarray, t: int) -> np.ndarray:
        x = data[t]
        n = stats["n"][:, None]
        p1 = (self.a + stats["ones"]) / (self.a + self.b + n)  # (K, D)
        return np.log(np.where(x > 0.5, p1, 1.0 - p1)).sum(axis=1)

    def log_marginal(self, data: np.ndarray, indices: Sequence[int]) -> float:
        idx = np.asarray(list(indices), dtype=np.int64)
        ones = data[idx].sum(axis=0) if len(idx) else np.zeros(self.dims)
        zeros = len(idx) - ones
        return float((betaln(self.a + ones, self.b + zeros) - betaln(self.a, self.b)).sum())

    def prior(self) -> TorchDistribution:
        import pyro.distributions as dist

        return dist.Beta(torch.as_tensor(self.a), torch.as_tensor(self.b)).to_event(1)

    def likelihood(self, theta: ArrayLike) -> TorchDistribution:
        import pyro.distributions as dist

        return dist.Bernoulli(probs=torch.as_tensor(theta)).to_event(1)

    def sample_parameters(self, generator: torch.Generator) -> torch.Tensor:
        g = _as_generator(generator)
        # Beta via two Gammas, drawn with the explicit generator
        x = torch._standard_gamma(torch.as_tensor(self.a), generator=g)
        y = torch._standard_gamma(torch.as_tensor(self.b), generator=g)
        return x / (x + y)

    def log_likelihood(self, theta: ArrayLike, x: ArrayLike) -> float:
        theta = np.asarray(theta, dtype=np.float64)
        x = np.asarray(x, dtype=np.float64)
        return float(np.log(np.where(x > 0.5, theta, 1.0 - theta)).sum())

    def sample_observation(self, theta: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        g = _as_generator(generator)
        theta = torch.as_tensor(theta)
        return (torch.rand(theta.shape, generator=g, dtype=theta.dtype) < theta).to(theta.dtype)


class OdometrySensor(Sensor):
    """2-D odometry position (thesis 7.3.1): ``x ~ N(theta, diag(variance))`` with known
    variance, ``theta ~ N(prior_mean, diag(prior_variance))``. The thesis' "covariance (10, 10)"
    and "known covariance (3, 3)" are read as the diagonal entries (variances).

    Parameters
    ----------
    prior_mean : 2 floats, mu
    prior_variance : float or 2 floats, the diagonal of sigma_H
    variance : float or 2 floats, the diagonal of the known sigma
    """

    name = "odometry"
    dims = 2

    def __init__(self, prior_mean: Sequence[float] = (0.0, 0.0),
                 prior_variance: float | Sequence[float] = 10.0, variance: float | Sequence[float] = 3.0):
        self.prior_mean = np.broadcast_to(np.asarray(prior_mean, dtype=np.float64), (2,)).copy()
        self.prior_variance = np.broadcast_to(np.asarray(prior_variance, dtype=np.float64), (2,)).copy()
        self.variance = np.broadcast_to(np.asarray(variance, dtype=np.float64), (2,)).copy()
        if not (np.all(self.prior_variance > 0) and np.all(self.variance > 0)):
            raise ValueError(f"OdometrySensor: variances must be positive, got prior_variance={self.prior_variance}, "
                             f"variance={self.variance}")

    def prepare(self, observations: ArrayLike) -> np.ndarray:
        x = np.asarray(observations.cpu().numpy() if isinstance(observations, torch.Tensor) else observations,
                       dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 2:
            raise ValueError(f"OdometrySensor: observations must have shape (T, 2), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"OdometrySensor: observation {int(np.argwhere(~np.isfinite(x))[0, 0])} is not finite")
        return x

    def empty_stats(self, data: np.ndarray, capacity: int) -> dict[str, np.ndarray]:
        return {"sum": np.zeros((capacity, 2)), "n": np.zeros(capacity)}

    def conjugate_form(self, data: np.ndarray) -> tuple[np.ndarray, ...]:
        e = np.zeros(0)
        return np.zeros((len(data), 0)), e, e, data, self.prior_mean, self.prior_variance, self.variance

    def add(self, stats: dict[str, np.ndarray], data: np.ndarray, place: int, t: int) -> None:
        stats["sum"][place] += data[t]
        stats["n"][place] += 1.0

    def remove(self, stats: dict[str, np.ndarray], data: np.ndarray, place: int, t: int) -> None:
        stats["sum"][place] -= data[t]
        stats["n"][place] -= 1.0

    def posterior(self, stats: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance of theta at every place, shapes (K, 2) (thesis 7.3.1)."""
        precision = 1.0 / self.prior_variance + stats["n"][:, None] / self.variance
        mean = (self.prior_mean / self.prior_variance + stats["sum"] / self.variance) / precision
        return mean, 1.0 / precision

    def log_predictive(self, stats: dict[str, np.ndarray], data: np.ndarray, t: int) -> np.ndarray:
        mean, var = self.posterior(stats)
        v = var + self.variance
        d = data[t] - mean
        return -0.5 * (_LOG_2PI * 2 + np.log(v).sum(axis=1) + (d * d / v).sum(axis=1))

    def log_marginal(self, data: np.ndarray, indices: Sequence[int]) -> float:
        # per axis the n readings are N(mu 1, s I + s0 1 1^T): Sherman-Morrison and the
        # matrix determinant lemma give the closed form
        idx = np.asarray(list(indices), dtype=np.int64)
        n = len(idx)
        if n == 0:
            return 0.0
        x = data[idx] - self.prior_mean  # (n, 2)
        s, s0 = self.variance, self.prior_variance
        sx = x.sum(axis=0)
        quad = (x * x).sum(axis=0) / s - s0 * sx * sx / (s * (s + n * s0))
        logdet = (n - 1) * np.log(s) + np.log(s + n * s0)
        return float((-0.5 * (n * _LOG_2PI + logdet + quad)).sum())

    def prior(self) -> TorchDistribution:
        import pyro.distributions as dist

        return dist.Normal(torch.as_tensor(self.prior_mean), torch.as_tensor(self.prior_variance).sqrt()).to_event(1)

    def likelihood(self, theta: ArrayLike) -> TorchDistribution:
        import pyro.distributions as dist

        return dist.Normal(torch.as_tensor(theta), torch.as_tensor(self.variance).sqrt()).to_event(1)

    def log_likelihood(self, theta: ArrayLike, x: ArrayLike) -> float:
        d = np.asarray(x, dtype=np.float64) - np.asarray(theta, dtype=np.float64)
        return float(-0.5 * (2 * _LOG_2PI + np.log(self.variance).sum() + (d * d / self.variance).sum()))

    def sample_parameters(self, generator: torch.Generator) -> torch.Tensor:
        g = _as_generator(generator)
        z = torch.randn(2, generator=g)
        return torch.as_tensor(self.prior_mean) + z * torch.as_tensor(self.prior_variance).sqrt()

    def sample_observation(self, theta: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        g = _as_generator(generator)
        theta = torch.as_tensor(theta)
        return theta + torch.randn(2, generator=g, dtype=theta.dtype) * torch.as_tensor(self.variance).sqrt()


class ProductSensor(Sensor):
    """Independent sensors read together (thesis 7.5.1: obstacle detector and odometry).
    Observations, data, statistics and theta are tuples with one entry per component."""

    name = "product"

    def __init__(self, *components: Sensor):
        if not components or not all(isinstance(c, Sensor) for c in components):
            raise TypeError("ProductSensor: give one or more Sensor objects")
        self.components = tuple(components)

    def prepare(self, observations: Sequence[Any]) -> tuple:
        if not isinstance(observations, (tuple, list)) or len(observations) != len(self.components):
            raise ValueError(f"ProductSensor: observations must be a tuple of {len(self.components)} per-sensor arrays "
                             f"({', '.join(c.name for c in self.components)})")
        data = tuple(c.prepare(o) for c, o in zip(self.components, observations))
        lengths = {c.num_observations(d) for c, d in zip(self.components, data)}
        if len(lengths) != 1:
            raise ValueError(f"ProductSensor: the sensors' data sets have different lengths {sorted(lengths)}")
        return data

    def num_observations(self, data: tuple) -> int:
        return self.components[0].num_observations(data[0])

    def conjugate_form(self, data: tuple) -> tuple[np.ndarray, ...] | None:
        forms = [c.conjugate_form(d) for c, d in zip(self.components, data)]
        if any(f is None for f in forms):
            return None
        return tuple(np.concatenate([np.asarray(f[i], dtype=np.float64) for f in forms], axis=1 if i in (0, 3) else 0)
                     for i in range(7))

    def empty_stats(self, data: tuple, capacity: int) -> tuple:
        return tuple(c.empty_stats(d, capacity) for c, d in zip(self.components, data))

    def add(self, stats: tuple, data: tuple, place: int, t: int) -> None:
        for c, s, d in zip(self.components, stats, data):
            c.add(s, d, place, t)

    def remove(self, stats: tuple, data: tuple, place: int, t: int) -> None:
        for c, s, d in zip(self.components, stats, data):
            c.remove(s, d, place, t)

    def log_predictive(self, stats: tuple, data: tuple, t: int) -> np.ndarray:
        out = self.components[0].log_predictive(stats[0], data[0], t)
        for c, s, d in zip(self.components[1:], stats[1:], data[1:]):
            out = out + c.log_predictive(s, d, t)
        return out

    def log_marginal(self, data: tuple, indices: Sequence[int]) -> float:
        indices = list(indices)
        return float(sum(c.log_marginal(d, indices) for c, d in zip(self.components, data)))

    def sample_parameters(self, generator: torch.Generator) -> tuple:
        return tuple(c.sample_parameters(generator) for c in self.components)

    def sample_observation(self, theta: tuple, generator: torch.Generator) -> tuple:
        return tuple(c.sample_observation(th, generator) for c, th in zip(self.components, theta))

    def log_likelihood(self, theta: tuple, x: tuple) -> float:
        return float(sum(c.log_likelihood(th, xi) for c, th, xi in zip(self.components, theta, x)))

    def stack(self, xs: list) -> tuple:
        return tuple(c.stack([x[i] for x in xs]) for i, c in enumerate(self.components))

    def pyro_parameters(self, name: str) -> tuple:
        return tuple(c.pyro_parameters(f"{name}_{c.name}{i}") for i, c in enumerate(self.components))

    def pyro_observation(self, name: str, theta: tuple, obs: tuple | None = None) -> tuple:
        obs = obs if obs is not None else (None,) * len(self.components)
        return tuple(c.pyro_observation(f"{name}_{c.name}{i}", th, o)
                     for i, (c, th, o) in enumerate(zip(self.components, theta, obs)))
