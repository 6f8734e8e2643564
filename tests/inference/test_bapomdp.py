"""The Bayes-adaptive POMDP belief against brute-force Bayesian enumeration (thesis 6.2.1).

The exact hyperstate belief after a history is, by conjugacy, the sum over state sequences of
the known factors times the Dirichlet-multinomial marginal likelihood of the sequence's counts,
grouped by (final state, counts). We enumerate every state sequence and compare.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from ignota.inference.bapomdp import BAPOMDPAgent, BayesAdaptivePOMDP, dirichlet_multinomial_log_prob
from ignota.models import TabularPOMDP, sample_episode
from ignota.models.worlds import tiger
from ignota.policies.bapomdp_lookahead import BAPOMDPLookahead


def tiger_prior() -> torch.Tensor:
    op = torch.zeros(3, 3, 2)
    op[0, 0] = torch.tensor([5.0, 3.0])
    op[0, 1] = torch.tensor([3.0, 5.0])
    return op


def random_pomdp(generator, S=2, A=2, O=2) -> TabularPOMDP:
    T = torch.rand(A, S, S, generator=generator) + 0.1
    Z = torch.rand(A, S, O, generator=generator) + 0.1
    R = torch.randn(A, S, 1, 1, generator=generator)
    b0 = torch.rand(S, generator=generator) + 0.1
    io = torch.rand(S, O, generator=generator) + 0.1
    return TabularPOMDP(T / T.sum(-1, keepdim=True), Z / Z.sum(-1, keepdim=True), R, b0 / b0.sum(), 0.9,
                        initial_observation=io / io.sum(-1, keepdim=True))


def brute_force(model: BayesAdaptivePOMDP, o1: int, steps: list[tuple[int, int]]) -> dict[tuple, float]:
    """P(s_final, counts | history) by enumerating every state sequence."""
    p = model.pomdp
    S = p.num_states
    out: dict[tuple, float] = {}
    for seq in itertools.product(range(S), repeat=len(steps) + 1):
        logp = math.log(max(float(p.initial_belief[seq[0]] * p.initial_observation[seq[0], o1]), 1e-300))
        counts = torch.zeros(model.num_cells, dtype=torch.long)
        ok = float(p.initial_belief[seq[0]] * p.initial_observation[seq[0], o1]) > 0
        for t, (a, o) in enumerate(steps):
            s, s2 = seq[t], seq[t + 1]
            if model.t_row[a, s] >= 0:
                counts[model.t_cell[a, s, s2]] += 1
            else:
                ok &= float(p.transition[a, s, s2]) > 0
                logp += math.log(max(float(p.transition[a, s, s2]), 1e-300))
            if model.o_row[a, s2] >= 0:
                counts[model.o_cell[a, s2, o]] += 1
            else:
                ok &= float(p.observation[a, s2, o]) > 0
                logp += math.log(max(float(p.observation[a, s2, o]), 1e-300))
        if not ok:
            continue
        phi = model.alpha
        for r in range(model.num_rows):
            cells = model.cell_row == r
            logp += float(dirichlet_multinomial_log_prob(phi[cells], counts[cells]))
        key = (seq[-1], *counts.tolist())
        out[key] = out.get(key, 0.0) + math.exp(logp)
    total = sum(out.values())
    return {k: v / total for k, v in out.items()}


def assert_same(support: dict, expected: dict, tol=1e-10):
    assert set(support) == set(expected)
    for k, v in expected.items():
        assert support[k] == pytest.approx(v, abs=tol), k


def run_exact(model, o1, steps):
    b = model.initial_belief(o1)
    for a, o in steps:
        b = model.update(b, a, o)
    return b


@pytest.mark.parametrize("steps", [[(0, 0)], [(0, 0), (0, 1), (0, 0)], [(0, 1), (0, 1), (0, 1), (0, 0), (0, 1)]])
def test_tiger_unknown_listening_matches_enumeration(steps):
    m = BayesAdaptivePOMDP(tiger(discount=0.75, episodic=True), observation_prior=tiger_prior(), max_hyperstates=None)
    b = run_exact(m, 1, steps)
    assert_same(b.support(), brute_force(m, 1, steps))


@pytest.mark.parametrize("length", [1, 3, 5])
def test_random_pomdp_all_unknown_matches_enumeration(generator, length):
    p = random_pomdp(generator)
    tp = torch.rand(2, 2, 2, generator=generator) * 3 + 0.2
    op = torch.rand(2, 2, 2, generator=generator) * 3 + 0.2
    tp[1, 0] = 0.0  # one transition row known
    m = BayesAdaptivePOMDP(p, transition_prior=tp, observation_prior=op, max_hyperstates=None)
    steps = [(int(torch.randint(2, (), generator=generator)), int(torch.randint(2, (), generator=generator)))
             for _ in range(length)]
    b = run_exact(m, 0, steps)
    assert_same(b.support(), brute_force(m, 0, steps))
    # the predictive P(o | b, a) is the ratio of marginal likelihoods
    a, o = 1, 0
    _, prob = m.step(b, a, o)
    assert float(m.observation_probabilities(b, a)[0, o]) == pytest.approx(float(prob[0]), rel=1e-12)


def test_most_probable_with_large_k_is_exact(generator):
    p = random_pomdp(generator, S=3)
    tp = torch.rand(2, 3, 3, generator=generator) + 0.5
    exact = BayesAdaptivePOMDP(p, transition_prior=tp, max_hyperstates=None)
    big = BayesAdaptivePOMDP(p, transition_prior=tp, max_hyperstates=10_000)
    be, bb = exact.initial_belief(1), big.initial_belief(1)
    for a, o in [(0, 1), (1, 0), (1, 1), (0, 0)]:
        be, bb = exact.update(be, a, o), big.update(bb, a, o)
    assert_same(bb.support(), be.support(), tol=1e-14)


def test_most_probable_keeps_the_k_heaviest_of_the_exact_update(generator):
    p = random_pomdp(generator, S=3)
    tp = torch.rand(2, 3, 3, generator=generator) + 0.5
    exact = BayesAdaptivePOMDP(p, transition_prior=tp, max_hyperstates=None)
    mp = BayesAdaptivePOMDP(p, transition_prior=tp, max_hyperstates=4)
    b = mp.initial_belief(0)
    for a, o in [(0, 1), (1, 0), (1, 1)]:
        full = exact.update(b, a, o).support()
        b = mp.update(b, a, o)
        kept = b.support()
        assert len(kept) == min(4, len(full))
        heaviest = sorted(full.values(), reverse=True)[: len(kept)]
        scale = sum(heaviest)
        assert sorted(kept.values(), reverse=True) == pytest.approx([v / scale for v in heaviest], abs=1e-12)
        for k in kept:
            assert kept[k] == pytest.approx(full[k] / scale, abs=1e-12)


def test_reward_evidence_and_restart_carry_counts():
    m = BayesAdaptivePOMDP(tiger(discount=0.75, episodic=True), observation_prior=tiger_prior())
    b = m.initial_belief(0)
    b = m.update(b, 0, 0, -1.0)
    b = m.update(b, 0, 0, -1.0)
    b = m.update(b, 1, 1, -100.0)  # opened the left door and met the tiger: it was on the left
    # only the sequence with the tiger on the left survives: both listens counted in O[listen, left]
    assert b.support() == {(2, 2, 0, 0, 0): pytest.approx(1.0)}
    b = m.restart(b, 0, terminated=True)
    assert b.support() == {(0, 2, 0, 0, 0): pytest.approx(0.5), (1, 2, 0, 0, 0): pytest.approx(0.5)}
    T, O = m.expected_parameters(b)
    assert O[0, 0].tolist() == pytest.approx([7 / 10, 3 / 10])
    assert O[0, 1].tolist() == pytest.approx([3 / 8, 5 / 8])
    assert torch.equal(T, m.pomdp.transition)
    with pytest.raises(ValueError, match="probability 0"):
        m.update(m.initial_belief(0), 1, 0, 3.0)  # no door pays 3


def test_bad_input():
    w = tiger(episodic=True)
    with pytest.raises(ValueError, match="observation_prior must have shape"):
        BayesAdaptivePOMDP(w, observation_prior=torch.ones(2, 2))
    with pytest.raises(ValueError, match="not a finite non-negative"):
        BayesAdaptivePOMDP(w, observation_prior=-tiger_prior())
    with pytest.raises(ValueError, match="max_hyperstates"):
        BayesAdaptivePOMDP(w, max_hyperstates=0)
    with pytest.raises(TypeError, match="TabularPOMDP"):
        BayesAdaptivePOMDP("tiger")
    m = BayesAdaptivePOMDP(w, observation_prior=tiger_prior())
    with pytest.raises(ValueError, match="action out of range"):
        m.update(m.initial_belief(0), 5, 0)
    with pytest.raises(ValueError, match="observation out of range"):
        m.update(m.initial_belief(0), 0, 2)
    with pytest.raises(ValueError, match="depth"):
        BAPOMDPLookahead(m, depth=0)


# ---------------------------------------------------------------------- lookahead
def recursive_value(model: BayesAdaptivePOMDP, belief, depth: int, discount: float) -> float:
    """Plain recursion over single beliefs (the second implementation of the batched tree)."""
    if depth == 0:
        return 0.0
    best = -math.inf
    for a in range(model.pomdp.num_actions):
        q = float(model.expected_reward(belief, a)[0])
        if depth > 1:
            for o in range(model.pomdp.num_observations):
                child, prob = model.step(belief, a, o)
                if float(prob[0]) > 0:
                    q += discount * float(prob[0]) * recursive_value(model, child, depth - 1, discount)
        best = max(best, q)
    return best


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_lookahead_matches_recursion(generator, depth):
    p = random_pomdp(generator, S=3, A=2, O=2)
    tp = torch.rand(2, 3, 3, generator=generator) + 0.5
    op = torch.rand(2, 3, 2, generator=generator) + 0.5
    m = BayesAdaptivePOMDP(p, transition_prior=tp, observation_prior=op, max_hyperstates=5)
    b = m.update(m.initial_belief(0), 1, 1)
    planner = BAPOMDPLookahead(m, depth=depth)
    assert float(planner.value(b)[0]) == pytest.approx(recursive_value(m, b, depth, 0.9), rel=1e-12)


def test_tiger_lookahead_matches_values_md_under_a_certain_prior():
    """With prior counts 1e9 x the truth the BAPOMDP is the known Tiger; values.md lists the
    exact d-step lookahead values of tiger.95 at b = (0.5, 0.5): -1.0, -1.95, 2.3098."""
    w = tiger(discount=0.95, accuracy=0.85, episodic=False)
    m = BayesAdaptivePOMDP(w, observation_prior=w.observation * 1e9, max_hyperstates=None)
    b = m.initial_belief()
    for depth, expected in [(1, -1.0), (2, -1.95), (3, 2.3098)]:
        assert float(BAPOMDPLookahead(m, depth).value(b)[0]) == pytest.approx(expected, abs=1e-4)


def test_agent_runs_tiger_and_is_deterministic():
    w = tiger(discount=0.75, accuracy=0.85, episodic=True)

    def run(seed):
        m = BayesAdaptivePOMDP(w, observation_prior=tiger_prior(), max_hyperstates=16)
        agent = BAPOMDPAgent(m, BAPOMDPLookahead(m, 3))
        g = torch.Generator().manual_seed(seed)
        returns = []
        for _ in range(4):
            ep = sample_episode(w, agent, g, max_steps=50)
            agent.end_episode(ep.terminated)
            returns.append(ep.discounted_return(0.75))
        return returns, m.expected_parameters(agent.belief)[1][0]

    r1, o1 = run(3)
    r2, o2 = run(3)
    assert r1 == r2 and torch.equal(o1, o2)
    assert all(math.isfinite(r) for r in r1)
    assert not torch.equal(o1, tiger_prior()[0] / tiger_prior()[0].sum(-1, keepdim=True))
