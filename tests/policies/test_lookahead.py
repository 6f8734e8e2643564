"""Depth-d lookahead: brute-force recursion (with terminal states), the exact finite-horizon Tiger
values, exact VI's alpha vectors as leaves, and running as a BeliefAgent."""

from __future__ import annotations

import pytest
import torch

from ignota.models import BeliefAgent, TabularPOMDP, sample_episodes
from ignota.models.worlds import make_world, tiger
from ignota.policies.alpha_vectors import AlphaVectors
from ignota.policies.belief_mdp import BeliefMDP
from ignota.policies.exact_value_iteration import exact_value_iteration
from ignota.policies.lookahead import LookaheadPolicy, lookahead

pytestmark = pytest.mark.usefixtures("one_thread")

TIGER_FINITE = {1: -1.0, 2: -1.95, 3: 2.3098, 4: 1.795544, 5: 2.763096, 10: 6.693368}


def random_pomdp(seed, s=4, a=2, o=3, discount=0.8, terminal=None):
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(a, s, s, generator=g) ** 3
    z = torch.rand(a, s, o, generator=g) ** 2
    r = torch.randn(a, s, generator=g)
    return TabularPOMDP.from_arrays(t / t.sum(-1, keepdim=True), z / z.sum(-1, keepdim=True), r,
                                    discount=discount, terminal=terminal)


def brute_q(p: TabularPOMDP, b: torch.Tensor, depth: int, leaf=lambda b: 0.0) -> list[float]:
    """Thesis lookaheadSearch, corrected: observation-weighted, terminal states end the episode
    (reward of the entering step kept, nothing after)."""
    live = (~p.terminal).to(b.dtype)
    qs = []
    for a in range(p.num_actions):
        q = float(b @ p.expected_reward[a])
        predicted = (b @ p.transition[a]) * live
        for o in range(p.num_observations):
            joint = predicted * p.observation[a, :, o]
            prob = float(joint.sum())
            if prob > 0:
                child = joint / prob
                v = max(brute_q(p, child, depth - 1, leaf)) if depth > 1 else leaf(child)
                q += p.discount * prob * v
        qs.append(q)
    return qs


@pytest.mark.parametrize("terminal", [None, [False, True, False, False]])
@pytest.mark.parametrize("depth", [1, 2, 3, 4])
def test_matches_brute_force_recursion(depth, terminal):
    p = random_pomdp(depth, terminal=terminal)
    b = torch.tensor([0.4, 0.0, 0.35, 0.25])
    expected = torch.tensor(brute_q(p, b, depth))
    model = BeliefMDP.from_pomdp(p)
    assert torch.allclose(lookahead(model, b, depth), expected, atol=1e-12)
    assert torch.allclose(lookahead(model, b, depth, merge=False), expected, atol=1e-12)


def test_leaves_linear_qmdp_alpha_and_callable():
    p = random_pomdp(9)
    model = BeliefMDP.from_pomdp(p)
    b = torch.tensor([0.1, 0.2, 0.3, 0.4])
    v = torch.tensor([1.0, -2.0, 0.5, 3.0])
    q = torch.randn(2, 4, generator=torch.Generator().manual_seed(1))
    alpha = AlphaVectors(q, torch.tensor([0, 1]))
    for leaf, fn in [(v, lambda x: float(x @ v)), (q, lambda x: float((q @ x).max())),
                     (alpha, lambda x: float((q @ x).max())), (2.5, lambda x: 2.5),
                     (lambda x: (x ** 2).sum(-1), lambda x: float((x ** 2).sum()))]:
        for depth in (1, 3):
            expected = torch.tensor(brute_q(p, b, depth, fn))
            assert torch.allclose(lookahead(model, b, depth, leaf), expected, atol=1e-12)


def test_tiger_finite_horizon_reference():
    p = tiger()
    for d, expected in TIGER_FINITE.items():
        assert LookaheadPolicy(p, d).value(p.initial_belief) == pytest.approx(expected, abs=5e-6)


def test_exact_vi_leaf_extends_the_horizon():
    """Lookahead of depth d over the exact k-step value function = the exact (d + k)-step value."""
    p = random_pomdp(11, s=3, o=2)
    v2 = exact_value_iteration(p, horizon=2).alpha
    v4 = exact_value_iteration(p, horizon=4).alpha
    for b in torch.tensor([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0], [0.6, 0.4, 0.0]]):
        assert LookaheadPolicy(p, 2, leaf=v2).value(b) == pytest.approx(float(v4.values(b)), abs=1e-9)


def test_episodic_tiger_as_belief_agent(generator):
    """Depth 3 on the episodic Tiger (discount 0.75, chapter 6) run by a BeliefAgent: it listens
    at b0, opens a door once two more hear-left than hear-right (or vice versa) were heard, and
    the episode ends there (the terminal state)."""
    p = tiger(discount=0.75, episodic=True)
    policy = LookaheadPolicy(p, 3)
    assert policy.action(p.initial_belief) == 0
    episodes = sample_episodes(p, BeliefAgent(p, policy.action), 60, generator, max_steps=50)
    for e in episodes:
        assert e.terminated and e.actions[-1] in (1, 2) and set(e.actions[:-1]) <= {0}
        heard = [o for o in e.observations[1:-1]]
        diff = sum(1 if o == 0 else -1 for o in heard)
        assert abs(diff) == 2  # opened as soon as the counts differ by two
        assert e.actions[-1] == (2 if diff > 0 else 1)  # away from the side heard


def test_grid_4x3_depth_7_runs_and_errors():
    p = make_world("grid-4x3")
    policy = LookaheadPolicy(p, 7)
    q = policy.q_values(p.initial_belief)
    assert q.shape == (4,) and torch.isfinite(q).all()
    with pytest.raises(ValueError, match="depth"):
        LookaheadPolicy(p, 0)
    with pytest.raises(ValueError, match="distinct beliefs"):
        lookahead(BeliefMDP.from_pomdp(p), p.initial_belief, 7, max_nodes=100)


@pytest.mark.gpu
def test_cuda_matches_cpu():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    p = make_world("grid-4x3")
    cpu = LookaheadPolicy(p, 5).q_values(p.initial_belief)
    gpu = LookaheadPolicy(p.to("cuda"), 5).q_values(p.initial_belief.to("cuda"))
    assert torch.allclose(gpu.cpu(), cpu, atol=1e-10)
