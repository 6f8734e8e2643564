"""GAPS (thesis 4.4.1): the averaged estimate against the autograd gradient of the exact value.

The estimate is averaged over ``K`` independent batches; each coordinate must lie within 4.5
standard errors of the batch means (failure rate about 7e-6 per coordinate were the seed
free; 14 coordinates)."""

import numpy as np
import pytest
import torch

from ignota.models.worlds import tiger
from ignota.policies.fsc import FSC, FSCPopulation
from ignota.policies.fsc_evaluation import fsc_value
from ignota.policies.gaps import gaps, gaps_backward, gaps_gradient, gaps_step, gaps_surrogate
from ignota.policies.rollout import world_tables

from .test_fsc_evaluation import outcome_world


@pytest.mark.parametrize("world", ["outcome", "tiger"])
def test_estimate_agrees_with_exact_gradient(world, generator):
    pomdp = outcome_world() if world == "outcome" else tiger(episodic=True, discount=0.95)
    fsc = FSC.random(2, pomdp.num_actions, pomdp.num_observations, generator, tau=0.8)
    horizon = 25
    v = fsc_value(pomdp, fsc, horizon=horizon)
    v.backward()
    exact = torch.cat([fsc.action_weights.grad.flatten(), fsc.transition_weights.grad.flatten()])
    tables = world_tables(pomdp)
    batches = []
    for _ in range(16):
        est = gaps_gradient(tables, fsc, 10000, generator, max_steps=horizon)
        batches.append(torch.cat([est.action_gradient[0].flatten(), est.transition_gradient[0].flatten()]))
    b = torch.stack(batches)
    mean, se = b.mean(0), b.std(0) / np.sqrt(b.shape[0])
    assert (mean - exact).abs().le(4.5 * se + 1e-12).all(), f"estimate {mean}\nexact {exact}\nse {se}"
    # the thesis' printed eq. 4.14-4.15 (only the chosen entry's (1 - mu)/tau term) is biased:
    # its action-row sums would be positive multiples of the return, while the true ones are 0
    assert fsc.action_weights.grad.sum(-1).abs().max() < 1e-10


def test_padded_population_gradient_matches_members(generator):
    pomdp = outcome_world()
    fscs = [FSC.random(1, 2, 2, generator), FSC.random(3, 2, 2, generator)]
    pop = FSCPopulation.from_fscs(fscs, max_states=4)
    est = gaps_gradient(pomdp, pop, 20000, generator, max_steps=20)
    assert float(est.transition_gradient[0, 1:].abs().sum()) == 0.0
    assert float(est.transition_gradient[1, :, :, 3:].abs().sum()) == 0.0
    v = fsc_value(pomdp, fscs[1], horizon=20)
    v.backward()
    diff = (est.action_gradient[1, :3] - fscs[1].action_weights.grad).abs().max().item()
    assert diff < 0.5 * fscs[1].action_weights.grad.abs().max().item() + 0.05
    new = gaps_step(pop, est, 0.1)
    torch.testing.assert_close(new.action_weights, pop.action_weights + 0.1 * est.action_gradient * pop.state_mask()[:, :, None])


def test_gaps_ascends(generator):
    # tiger with discount 0.95: a uniform one-state controller is poor; GAPS steps improve it
    pomdp = tiger(episodic=True, discount=0.95)
    fsc = FSC.uniform(2, 3, 2, value=0.0)
    fsc = FSC(fsc.action_weights.detach(), torch.randn(2, 2, 2, generator=generator) * 0.1)
    before = fsc_value(pomdp, fsc).item()
    after_fsc, history = gaps(pomdp, fsc, iterations=40, episodes=500, step_size=0.2, generator=generator, max_steps=100)
    after = fsc_value(pomdp, after_fsc).item()
    assert after > before + 10.0, (before, after)
    assert len(history) == 40


def test_gaps_backward_makes_sgd_the_gaps_step():
    # same seed, same estimate: SGD(lr=alpha) over .grad = -Delta w lands where eq. 4.16-4.17 does
    pomdp = tiger(episodic=True, discount=0.95)
    fsc = FSC.random(2, 3, 2, torch.Generator().manual_seed(1))
    est = gaps_gradient(pomdp, fsc, 200, torch.Generator().manual_seed(7), max_steps=30)
    expected = gaps_step(fsc, est, 0.05)
    opt = torch.optim.SGD(fsc.parameters(), lr=0.05)
    again = gaps_backward(pomdp, fsc, 200, torch.Generator().manual_seed(7), max_steps=30)
    assert torch.equal(again.action_gradient, est.action_gradient)
    opt.step()
    torch.testing.assert_close(fsc.action_weights.detach(), expected.action_weights.detach(), rtol=0, atol=1e-15)
    torch.testing.assert_close(fsc.transition_weights.detach(), expected.transition_weights.detach(), rtol=0, atol=1e-15)
    # the surrogate loss gives the same gradient by autograd
    fsc.zero_grad()
    gaps_surrogate(fsc, est).backward()
    torch.testing.assert_close(fsc.action_weights.grad, -est.action_gradient[0])


def test_gaps_backward_in_the_parameters_dtype_and_accumulating(generator):
    pomdp = tiger(episodic=True, discount=0.95)
    fsc = FSC.random(2, 3, 2, generator, dtype=torch.float32)
    est = gaps_backward(pomdp, fsc, 50, generator, max_steps=20)
    assert fsc.action_weights.grad.dtype == torch.float32 == fsc.transition_weights.grad.dtype
    first = fsc.action_weights.grad.clone()
    gaps_backward(pomdp, fsc, 50, generator, max_steps=20)
    assert not torch.equal(fsc.action_weights.grad, first)  # added, as backward() does
    torch.optim.Adam(fsc.parameters(), lr=0.1).step()
    assert fsc.action_weights.dtype == torch.float32 and est.action_gradient.dtype == torch.float64


def test_population_module_gradients_zero_on_padding_and_state_dict(generator):
    pomdp = outcome_world()
    pop = FSCPopulation.from_fscs([FSC.random(1, 2, 2, generator), FSC.random(3, 2, 2, generator)], max_states=4)
    assert [name for name, _ in pop.named_parameters()] == ["action_weights", "transition_weights"]
    gaps_backward(pomdp, pop, 100, generator, max_steps=20)
    assert float(pop.transition_weights.grad[0, 1:].abs().sum() + pop.transition_weights.grad[1, :, :, 3:].abs().sum()) == 0
    assert float(pop.action_weights.grad[0, 1:].abs().sum()) == 0 and float(pop.action_weights.grad[1].abs().sum()) > 0
    state = pop.state_dict()
    fresh = FSCPopulation.uniform(2, 1, 4, 2, 2, tau=3.0)
    fresh.load_state_dict(state)
    assert fresh.tau == pop.tau and fresh.sizes.tolist() == [1, 3]
    assert torch.equal(fresh.transition_weights, pop.transition_weights)
    assert torch.equal(FSCPopulation.from_state_dict(state).action_weights, pop.action_weights)


def test_gaps_with_an_optimizer_steps_in_place(generator):
    pomdp = tiger(episodic=True, discount=0.95)
    fsc = FSC(torch.zeros(2, 3), torch.randn(2, 2, 2, generator=generator) * 0.1)
    before = fsc_value(pomdp, fsc).item()
    weights = fsc.action_weights
    out, history = gaps(pomdp, fsc, iterations=30, episodes=200, step_size=None, generator=generator, max_steps=100,
                        optimizer=torch.optim.Adam(fsc.parameters(), lr=0.1))
    assert out is fsc and fsc.action_weights is weights and len(history) == 30
    assert fsc_value(pomdp, fsc).item() > before + 10.0
