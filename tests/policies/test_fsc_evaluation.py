"""Exact FSC value by the linear system, against brute-force enumeration of histories."""

import itertools

import pytest
import torch

from ignota.models import TabularPOMDP
from ignota.models.worlds import tiger
from ignota.policies.fsc import FSC
from ignota.policies.fsc_evaluation import fsc_value


def outcome_world() -> TabularPOMDP:
    """A 3-state stochastic chain whose reward depends on (a, s, s', o) and whose state 2 is terminal."""
    T = torch.tensor([[[0.6, 0.3, 0.1], [0.2, 0.5, 0.3], [0, 0, 1.0]],
                      [[0.1, 0.6, 0.3], [0.5, 0.4, 0.1], [0, 0, 1.0]]])
    O = torch.tensor([[[0.7, 0.3], [0.2, 0.8], [0.5, 0.5]],
                      [[0.9, 0.1], [0.4, 0.6], [0.5, 0.5]]])
    R = torch.randn(2, 3, 3, 2, generator=torch.Generator().manual_seed(3))
    return TabularPOMDP(T, O, R, torch.tensor([0.5, 0.5, 0.0]), 0.9, terminal=torch.tensor([False, False, True]))


def brute_force(pomdp: TabularPOMDP, fsc: FSC, horizon: int) -> float:
    """Sum over every history of (s_0, a_t, s_{t+1}, o_{t+1}, m_{t+1}) of probability x return."""
    mu_a, mu_c = (x.detach() for x in fsc())
    T, O, R = pomdp.transition, pomdp.observation, pomdp.full_reward
    S, A, Onum, N = pomdp.num_states, pomdp.num_actions, pomdp.num_observations, fsc.num_states
    total = 0.0
    step_choices = list(itertools.product(range(A), range(S), range(Onum), range(N)))
    for s0 in range(S):
        if pomdp.initial_belief[s0] == 0 or pomdp.terminal[s0]:
            continue
        for history in itertools.product(step_choices, repeat=horizon):
            p, g, s, m, disc = float(pomdp.initial_belief[s0]), 0.0, s0, fsc.initial_state, 1.0
            for t, (a, s2, o, m2) in enumerate(history):
                if pomdp.terminal[s]:  # ended earlier: only the all-zero continuation counts once
                    if (a, s2, o, m2) != (0, 0, 0, 0):
                        p = 0.0
                    continue
                p *= float(mu_a[m, a] * T[a, s, s2] * O[a, s2, o])
                g += disc * float(R[a, s, s2, o])
                disc *= pomdp.discount
                if not pomdp.terminal[s2]:
                    p *= float(mu_c[m, o, m2])
                elif m2 != 0:
                    p = 0.0
                s, m = s2, m2
                if p == 0.0:
                    break
            total += p * g
    return total


@pytest.mark.parametrize("world", ["outcome", "tiger"])
def test_finite_horizon_value_matches_enumeration(world, generator):
    pomdp = outcome_world() if world == "outcome" else tiger(episodic=True, discount=0.95)
    fsc = FSC.random(2, pomdp.num_actions, pomdp.num_observations, generator)
    for horizon in ((1, 2, 3) if world == "outcome" else (1, 2)):
        exact = fsc_value(pomdp, fsc, horizon=horizon).item()
        assert exact == pytest.approx(brute_force(pomdp, fsc, horizon), abs=1e-10)


def test_linear_solve_is_the_limit_of_the_backups(generator):
    pomdp = outcome_world()
    fsc = FSC.random(3, 2, 2, generator)
    assert fsc_value(pomdp, fsc).item() == pytest.approx(fsc_value(pomdp, fsc, horizon=2000).item(), abs=1e-9)


def test_improper_undiscounted_controller_is_reported():
    # a one-state tiger controller that only listens never ends the episode
    pomdp = tiger(episodic=True, discount=1.0)
    aw = torch.tensor([[0.0, -1e4, -1e4]])
    fsc = FSC(aw, torch.zeros(1, 2, 1))
    with pytest.raises(ValueError, match="terminal state"):
        fsc_value(pomdp, fsc)
    assert fsc_value(pomdp, fsc, horizon=10).item() == pytest.approx(-10.0)


def test_value_is_differentiable(generator):
    pomdp = outcome_world()
    fsc = FSC.random(2, 2, 2, generator)
    v = fsc_value(pomdp, fsc)
    v.backward()
    g = fsc.action_weights.grad.clone()
    eps = 1e-6
    with torch.no_grad():
        fsc.action_weights[1, 0] += eps
    up = fsc_value(pomdp, fsc).item()
    with torch.no_grad():
        fsc.action_weights[1, 0] -= 2 * eps
    down = fsc_value(pomdp, fsc).item()
    assert g[1, 0].item() == pytest.approx((up - down) / (2 * eps), rel=1e-5, abs=1e-8)


@pytest.mark.gpu
def test_exact_value_and_torch_rollouts_on_cuda(generator):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    from ignota.policies.rollout import rollout_torch

    pomdp = outcome_world()
    fsc = FSC.random(3, 2, 2, generator)
    cpu = fsc_value(pomdp, fsc, horizon=40).item()
    gpu_fsc = FSC(fsc.action_weights.detach().cuda(), fsc.transition_weights.detach().cuda())
    assert fsc_value(pomdp.to("cuda"), gpu_fsc, horizon=40).item() == pytest.approx(cpu, abs=1e-10)
    returns, _ = rollout_torch(pomdp, fsc, 20000, generator, max_steps=40, device="cuda")
    assert abs(returns.mean().item() - cpu) < 4.5 * returns.std().item() / 20000**0.5


@pytest.mark.parametrize("weight, tolerance", [(10.0, 1e-10), (20.0, 1e-6), (30.0, 1e-2)])
def test_slow_but_certain_termination_has_its_value(weight, tolerance):
    # Undiscounted Tiger, one state listening with probability 1 - 2 exp(-weight) / (1 + ...):
    # the episode ends with probability one (after about 5e12 steps at weight 30), so the value
    # exists: sum_s b0(s) r(s) / p_open, r the expected reward of a step. (The former condition
    # number test called this "does not reach a terminal state".) Float64 loses digits as p_open
    # approaches 1e-16: relative error measured 4e-13, 4e-8 and 1e-3.
    pomdp = tiger(episodic=True, discount=1.0)
    fsc = FSC(torch.tensor([[weight, 0.0, 0.0]]), torch.zeros(1, 2, 1))
    with torch.no_grad():
        mu = fsc.action_probs()[0]
        closed = float((pomdp.initial_belief * (mu[:, None] * pomdp.expected_reward).sum(0)).sum() / (mu[1] + mu[2]))
        value = float(fsc_value(pomdp, fsc))
    assert abs(value - closed) <= tolerance * abs(closed)
