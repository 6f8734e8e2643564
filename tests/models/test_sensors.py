"""Sensors (thesis 7.3.1): the O(1) predictive chained over a data set equals the closed-form
marginal likelihood, and both agree with numerical integration / a Monte Carlo estimate."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ignota.models.sensors import ObstacleSensor, OdometrySensor, ProductSensor


def _chain(sensor, data, indices, capacity=3, place=1):
    stats = sensor.empty_stats(data, capacity)
    total = 0.0
    for t in indices:
        lp = sensor.log_predictive(stats, data, t)
        assert lp.shape == (capacity,)
        total += lp[place]
        sensor.add(stats, data, place, t)
    return total, stats


def _data(generator, n=9):
    obst = (torch.rand(n, 4, generator=generator) < 0.3).double()
    odo = torch.randn(n, 2, generator=generator) * 2 + torch.tensor([15.0, 5.0])
    return obst, odo


@pytest.mark.parametrize("which", ["obstacle", "odometry", "product"])
def test_predictive_chain_rule_equals_closed_form_marginal(which, generator):
    obst, odo = _data(generator)
    sensors = {
        "obstacle": (ObstacleSensor(a=[1.0, 2.0, 0.5, 1.0], b=1.5), obst),
        "odometry": (OdometrySensor((15.0, 5.0), (10.0, 4.0), (3.0, 1.0)), odo),
        "product": (ProductSensor(ObstacleSensor(), OdometrySensor((15.0, 5.0), 10.0, 3.0)), (obst, odo)),
    }
    sensor, obs = sensors[which]
    data = sensor.prepare(obs)
    order = [4, 0, 7, 2, 8, 1]
    chained, stats = _chain(sensor, data, order)
    assert chained == pytest.approx(sensor.log_marginal(data, order), rel=1e-12, abs=1e-10)
    # order does not matter (exchangeability), and remove undoes add
    assert sensor.log_marginal(data, order[::-1]) == pytest.approx(chained, rel=1e-12)
    before = sensor.log_predictive(stats, data, 3)
    sensor.add(stats, data, 2, 5)
    sensor.remove(stats, data, 2, 5)
    np.testing.assert_allclose(sensor.log_predictive(stats, data, 3), before, rtol=1e-13)
    assert sensor.log_marginal(data, []) == 0.0


def test_obstacle_marginal_against_enumeration_of_beta_integral():
    # one detector, Beta(2, 3) prior, readings 1, 0, 1: integral of theta^2 (1-theta) Beta(2,3)
    sensor = ObstacleSensor(a=2.0, b=3.0, dims=1)
    data = sensor.prepare([[1.0], [0.0], [1.0]])
    theta = np.linspace(0, 1, 200001)
    dens = theta ** (2 - 1) * (1 - theta) ** (3 - 1) / math.exp(math.lgamma(2) + math.lgamma(3) - math.lgamma(5))
    integral = np.trapezoid(dens * theta ** 2 * (1 - theta), theta)
    assert sensor.log_marginal(data, [0, 1, 2]) == pytest.approx(math.log(integral), rel=1e-8)


def test_odometry_marginal_against_multivariate_normal():
    sensor = OdometrySensor((1.0, -2.0), (4.0, 2.0), (0.5, 1.5))
    x = np.array([[0.3, -1.0], [1.7, -2.5], [2.2, -3.1], [0.9, -1.2]])
    data = sensor.prepare(x)
    total = 0.0
    for d in range(2):
        cov = sensor.variance[d] * np.eye(4) + sensor.prior_variance[d] * np.ones((4, 4))
        mvn = torch.distributions.MultivariateNormal(torch.full((4,), sensor.prior_mean[d]), torch.as_tensor(cov))
        total += float(mvn.log_prob(torch.as_tensor(x[:, d])))
    assert sensor.log_marginal(data, range(4)) == pytest.approx(total, rel=1e-12)


def test_generative_form_matches_prior_predictive(generator):
    # Monte Carlo: mean over theta ~ H of F(x | theta) == exp(log_predictive at an empty place)
    sensor = ProductSensor(ObstacleSensor(a=2.0, b=1.0), OdometrySensor((0.0, 0.0), 1.0, 0.5))
    x = (torch.tensor([[1.0, 0.0, 1.0, 1.0]]), torch.tensor([[0.4, -0.3]]))
    data = sensor.prepare(x)
    exact = math.exp(sensor.log_predictive(sensor.empty_stats(data, 1), data, 0)[0])
    n = 20000
    vals = torch.empty(n)
    for i in range(n):
        theta = sensor.sample_parameters(generator)
        vals[i] = math.exp(sensor.log_likelihood(theta, (x[0][0], x[1][0])))
    se = float(vals.std()) / math.sqrt(n)
    # 5 standard errors: failure rate below 1e-6
    assert abs(float(vals.mean()) - exact) < 5 * se


def test_bad_input_is_a_value_error():
    with pytest.raises(ValueError, match="expected 0 or 1"):
        ObstacleSensor().prepare([[0, 1, 2, 0]])
    with pytest.raises(ValueError, match="shape"):
        OdometrySensor().prepare([[0.0, 1.0, 2.0]])
    with pytest.raises(ValueError, match="different lengths"):
        ProductSensor(ObstacleSensor(), OdometrySensor()).prepare(([[0, 1, 1, 0]], [[0.0, 0.0], [1.0, 1.0]]))
