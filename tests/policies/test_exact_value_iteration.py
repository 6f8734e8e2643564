"""Exact POMDP value iteration: the finite-horizon Tiger values of ../shared/reference/values.md,
Monahan's enumeration == incremental pruning, brute-force recursion, and V(b0) on tiger.95."""

from __future__ import annotations

import pytest
import torch

from ignota.models import TabularPOMDP
from ignota.models.worlds import tiger
from ignota.policies.exact_value_iteration import exact_value_iteration

pytestmark = pytest.mark.usefixtures("one_thread")

# ../shared/reference/values.md: Tiger, discount 0.95, accuracy 0.85, b = (0.5, 0.5)
TIGER_FINITE = {1: -1.0, 2: -1.95, 3: 2.3098, 4: 1.795544, 5: 2.763096, 10: 6.693368}
TIGER_95 = 19.371368  # pomdp-solve, incremental pruning, 9 vectors


def random_pomdp(seed: int, s: int = 3, a: int = 2, o: int = 2, discount: float = 0.9, terminal=None) -> TabularPOMDP:
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(a, s, s, generator=g) ** 3
    z = torch.rand(a, s, o, generator=g) ** 2
    r = torch.randn(a, s, generator=g)
    return TabularPOMDP.from_arrays(t / t.sum(-1, keepdim=True), z / z.sum(-1, keepdim=True), r,
                                    discount=discount, terminal=terminal)


def brute_force_value(pomdp: TabularPOMDP, belief: torch.Tensor, depth: int) -> float:
    """V_depth(b) by plain recursion over actions and observations (no terminal states)."""
    if depth == 0:
        return 0.0
    best = -float("inf")
    for a in range(pomdp.num_actions):
        q = float(belief @ pomdp.expected_reward[a])
        predicted = belief @ pomdp.transition[a]
        for o in range(pomdp.num_observations):
            joint = predicted * pomdp.observation[a, :, o]
            p = float(joint.sum())
            if p > 0:
                q += pomdp.discount * p * brute_force_value(pomdp, joint / p, depth - 1)
        best = max(best, q)
    return best


@pytest.mark.parametrize("method", ["incremental", "enumeration"])
def test_tiger_finite_horizon_reference(method):
    p = tiger()
    for d, expected in TIGER_FINITE.items():
        if method == "enumeration" and d > 5:
            continue
        r = exact_value_iteration(p, horizon=d, method=method)
        assert r.converged and r.epochs == d
        assert r.value(p.initial_belief) == pytest.approx(expected, abs=5e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_monahan_equals_incremental_pruning_and_brute_force(seed):
    p = random_pomdp(seed)
    g = torch.Generator().manual_seed(100 + seed)
    e = -torch.log(torch.rand(8, 3, generator=g))
    beliefs = e / e.sum(1, keepdim=True)
    for d in (1, 2, 3):
        ip = exact_value_iteration(p, horizon=d, method="incremental")
        mo = exact_value_iteration(p, horizon=d, method="enumeration")
        assert len(ip.alpha) == len(mo.alpha)
        assert torch.allclose(ip.alpha.values(beliefs), mo.alpha.values(beliefs), atol=1e-9)
        brute = torch.tensor([brute_force_value(p, b, d) for b in beliefs])
        assert torch.allclose(ip.alpha.values(beliefs), brute, atol=1e-9)


def test_terminal_states_have_zero_future():
    p = random_pomdp(4, s=3, terminal=[False, False, True])
    r = exact_value_iteration(p, horizon=3)
    assert torch.all(r.alpha.vectors[:, 2] == 0)
    # entering the terminal state keeps the reward of that step only: compare with a copy in
    # which the terminal state is absorbing with zero reward
    t = p.transition.clone()
    t[:, 2] = 0.0
    t[:, 2, 2] = 1.0
    r_ = p.expected_reward.clone()
    r_[:, 2] = 0.0
    q = TabularPOMDP.from_arrays(t, p.observation, r_, discount=p.discount)
    b = torch.tensor([0.3, 0.7, 0.0])
    assert r.value(b) == pytest.approx(brute_force_value(q, b, 3), abs=1e-9)


def test_epsilon_stopping_and_errors():
    p = random_pomdp(5, discount=0.5)
    r = exact_value_iteration(p, epsilon=1e-8)
    assert r.converged and r.residual < 1e-8
    # V_t is then within epsilon * gamma / (1 - gamma) of V*: one more exact epoch moves it little
    more = exact_value_iteration(p, horizon=1, initial=r.alpha)
    b = torch.tensor([0.2, 0.5, 0.3])
    assert abs(more.value(b) - r.value(b)) < 1e-8
    with pytest.raises(ValueError, match="method"):
        exact_value_iteration(p, horizon=1, method="witness")
    with pytest.raises(ValueError, match="horizon"):
        exact_value_iteration(p, horizon=-1)


@pytest.mark.parametrize("seed", [0, 1])
def test_two_state_problems_match_brute_force(seed):
    """Two states take the LP-free envelope prune; values against plain recursion."""
    p = random_pomdp(10 + seed, s=2, a=3, o=3)
    beliefs = torch.stack([torch.linspace(0, 1, 11), 1 - torch.linspace(0, 1, 11)], 1)
    for d in (1, 2, 3):
        r = exact_value_iteration(p, horizon=d)
        brute = torch.tensor([brute_force_value(p, b, d) for b in beliefs])
        assert torch.allclose(r.alpha.values(beliefs), brute, atol=1e-9)


def test_tiger95_converges_to_pomdp_solve_value(pomdp_dir):
    from ignota.models import read_pomdp

    p = read_pomdp(pomdp_dir / "tiger.95.POMDP")
    r = exact_value_iteration(p, epsilon=1e-6)
    assert r.converged
    assert r.value(p.initial_belief) == pytest.approx(TIGER_95, abs=1e-4)
    assert len(r.alpha) == 9


# --------------------------------------------------------------------------- true brackets
def _contains(result, belief, value, slack=1e-9):
    lo, up = result.bounds(belief)
    assert lo - slack <= value <= up + slack, (lo, value, up, result.stopped_by)
    return lo, up


def test_bounds_bracket_tiger95_converged_and_interrupted():
    """A loose epsilon stops early, but the bracket from the actual residual still holds V*
    (the old CLI reported lower == upper == V_t, a false bracket)."""
    p = tiger()
    b0 = p.initial_belief
    loose = exact_value_iteration(p, epsilon=1e-2)
    assert loose.converged and loose.stopped_by == "converged"
    lo, up = _contains(loose, b0, TIGER_95)
    assert loose.value(b0) < TIGER_95 - 1e-3  # V_t alone is below V*: the slack matters
    assert up - lo < 1.0
    for epochs in (1, 3, 30):  # stopped at the epoch cap, far from converged
        _contains(exact_value_iteration(p, max_epochs=epochs), b0, TIGER_95)
    # a large pruning tolerance loses value each epoch; the bracket accounts for it
    coarse = exact_value_iteration(p, epsilon=1e-3, tolerance=0.05)
    _contains(coarse, b0, TIGER_95)
    # stopped inside its first epoch: no bracket from it (the CLI falls back to blind / MDP)
    cut = exact_value_iteration(p, time_limit=1e-9)
    assert cut.interrupted and cut.epochs == 0 and cut.bounds(b0) == (-float("inf"), float("inf"))


def test_bounds_bracket_exact_value_on_random_pomdps_at_many_beliefs():
    g = torch.Generator().manual_seed(3)
    e = -torch.log(torch.rand(50, 3, generator=g))
    pts = e / e.sum(1, keepdim=True)
    for seed in range(3):
        p = random_pomdp(seed, discount=0.8)
        exact = exact_value_iteration(p, epsilon=1e-10)
        for epochs in (2, 6):
            partial = exact_value_iteration(p, max_epochs=epochs)
            for b in pts:
                _contains(partial, b, exact.value(b), slack=1e-7)



def test_a_blind_start_keeps_every_epoch_below_v_star_and_lifts_the_lower_end():
    """From the blind policies' vectors (a lower bound on V*) every V_t is below V* at every
    belief, so the lower end is V_t(b) itself, above the zero start's V_t - slack; the upper
    end still holds V*. Random POMDPs (rewards of both signs) and tiger.95."""
    from ignota.policies.belief_mdp import BeliefMDP
    from ignota.policies.hsvi import blind_lower_bound

    g = torch.Generator().manual_seed(5)
    e = -torch.log(torch.rand(40, 3, generator=g))
    pts = e / e.sum(1, keepdim=True)
    for seed in range(3):
        p = random_pomdp(seed, discount=0.8)
        blind = blind_lower_bound(BeliefMDP.from_pomdp(p))
        exact = exact_value_iteration(p, epsilon=1e-10)
        for epochs in (1, 3):
            lifted = exact_value_iteration(p, max_epochs=epochs, initial=blind, initial_is_lower=True)
            plain = exact_value_iteration(p, max_epochs=epochs)
            assert lifted.initial_is_lower and not plain.initial_is_lower
            for b in pts:
                v_star = exact.value(b)
                lo, up = _contains(lifted, b, v_star, slack=1e-7)
                assert lo == lifted.value(b) >= float(blind.values(b)) - 1e-12
                assert lo >= plain.bounds(b)[0] - 1e-12
    p = tiger()
    b0 = p.initial_belief
    blind = blind_lower_bound(BeliefMDP.from_pomdp(p))
    for epochs in (1, 5, 20):
        lo, up = _contains(exact_value_iteration(p, max_epochs=epochs, initial=blind, initial_is_lower=True),
                           b0, TIGER_95)
        assert lo > exact_value_iteration(p, max_epochs=epochs).bounds(b0)[0]
    # no initial given (V_0 = 0 need not be below V*): the flag does not apply
    assert not exact_value_iteration(p, max_epochs=2, initial_is_lower=True).initial_is_lower

def test_horizon_bounds_hold_the_finite_values():
    p = tiger()
    for d, value in TIGER_FINITE.items():
        result = exact_value_iteration(p, horizon=d)
        lo, up = result.bounds(p.initial_belief)
        assert lo - 1e-6 <= value <= up + 1e-6 and up - lo < 1e-7
    stopped = exact_value_iteration(p, horizon=10, time_limit=1e-9)
    assert stopped.bounds(p.initial_belief) == (-float("inf"), float("inf"))


def test_time_limit_interrupts_an_epoch(pomdp_dir):
    """hallway's second epoch alone takes minutes: the limit is checked inside it."""
    import time

    from ignota.models.pomdp_file import read_pomdp

    p = read_pomdp(pomdp_dir / "hallway.pomdp")
    start = time.perf_counter()
    result = exact_value_iteration(p, time_limit=1.0)
    assert time.perf_counter() - start < 1.0 * 1.1 + 2.0
    assert result.interrupted and result.stopped_by == "time limit" and not result.converged


def test_pruning_tolerance_loss_is_inside_the_bracket():
    """A coarse pruning tolerance loses value at every epoch; the bracket's pruning term ``e``
    covers it (finite horizon: the loss is all there is)."""
    g = torch.Generator().manual_seed(3)
    e = -torch.log(torch.rand(100, 3, generator=g))
    pts = torch.cat([torch.eye(3), e / e.sum(1, keepdim=True)])
    lost = 0.0
    for seed in range(4):
        p = random_pomdp(seed, discount=0.8)
        exact = exact_value_iteration(p, horizon=6, tolerance=0.0)
        coarse = exact_value_iteration(p, horizon=6, tolerance=0.05)
        for b in pts:
            _contains(coarse, b, exact.value(b), slack=1e-9)
            lost = max(lost, exact.value(b) - coarse.value(b))
    assert lost > 1e-3  # pruning did lose something, so the term was needed
