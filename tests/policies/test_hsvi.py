"""HSVI: bounds bracket exact values at every trial, close to the requested gap, reach the
reference values, and the lower-bound policy earns its lower bound in the gymnasium view."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ignota.models import TabularPOMDP
from ignota.models.worlds import tiger
from ignota.policies.exact_value_iteration import exact_value_iteration
from ignota.policies.hsvi import HSVI, SawtoothUpperBound, fast_informed_bound, hsvi
from ignota.policies.belief_mdp import BeliefMDP

pytestmark = pytest.mark.usefixtures("one_thread")

TIGER_95 = 19.371368  # pomdp-solve (../shared/reference/values.md)
GRID_4X3_95 = (1.88988, 1.89085)  # SARSOP's final bounds on 4x3.95


def random_pomdp(seed, s=3, a=2, o=2, discount=0.7):
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(a, s, s, generator=g) ** 3
    z = torch.rand(a, s, o, generator=g) ** 2
    r = torch.randn(a, s, generator=g)
    return TabularPOMDP.from_arrays(t / t.sum(-1, keepdim=True), z / z.sum(-1, keepdim=True), r, discount=discount)


def _beliefs(s, n, seed):
    g = torch.Generator().manual_seed(seed)
    e = -torch.log(torch.rand(n, s, generator=g))
    return torch.cat([torch.eye(s), e / e.sum(1, keepdim=True)])


def test_tiger_bounds_bracket_exact_value_every_trial():
    p = tiger()
    solver = HSVI(p)
    for _ in range(400):
        lo, up = solver.bounds()
        assert lo <= TIGER_95 + 1e-9 <= up + 2e-9
        if up - lo <= 0.01:
            break
        solver.run(gap=0.01, max_trials=solver.trials + 1)
    lo, up = solver.bounds()
    assert up - lo <= 0.01


@pytest.mark.parametrize("seed", [0, 1])
def test_bounds_bracket_exact_vi_at_many_beliefs(seed):
    """Against exact value iteration (converged) on a small random POMDP, at b0 and elsewhere."""
    p = random_pomdp(seed)
    exact = exact_value_iteration(p, epsilon=1e-9, tolerance=0.0).alpha  # e = 0: the old stopping rule
    solver = HSVI(p)
    pts = _beliefs(3, 200, seed)
    slack = 1e-9 * p.discount / (1 - p.discount) + 1e-9
    for trials in (0, 1, 5, 20, 80):
        solver.run(gap=1e-4, max_trials=trials)
        v = exact.values(pts)
        assert (solver.lower_bound(pts) <= v + slack).all()
        assert (solver.upper_bound(pts) >= v - slack).all()
    lo, up = solver.bounds()
    assert up - lo <= 1e-4 or solver.trials == 80


def test_fib_tighter_than_mdp_and_sawtooth_interpolates():
    from ignota.policies.value_iteration import value_iteration

    p = tiger()
    model = BeliefMDP.from_pomdp(p)
    q = fast_informed_bound(p, model)
    mdp = value_iteration(p).q_values
    assert (q <= mdp + 1e-6).all()
    ub = SawtoothUpperBound(q.max(0).values)
    b = torch.tensor([0.5, 0.5])
    ub.add(b, 20.0)
    assert float(ub(b)) == pytest.approx(20.0)
    assert float(ub(2 * b)) == pytest.approx(40.0)  # positively homogeneous
    corner = torch.tensor([1.0, 0.0])
    assert float(ub(corner)) == pytest.approx(float(q.max(0).values[0]))


def test_tiger_closes_within_gap_and_deterministic():
    p = tiger()
    r1 = hsvi(p, gap=0.01, time_limit=60)
    assert r1.converged and r1.gap <= 0.01
    assert r1.lower <= TIGER_95 <= r1.upper
    assert r1.trace[0]["trials"] == 0 and r1.trace[-1]["upper"] == r1.upper
    r2 = hsvi(p, gap=0.01, time_limit=60)
    assert r2.trials == r1.trials and torch.equal(r2.alpha.vectors, r1.alpha.vectors)


def test_lower_bound_policy_earns_its_bound_in_gym_env():
    """Simulate the lower-bound policy in POMDPEnv for H = 50 steps and close each return with
    ``gamma^H L(b_H)`` (the policy's value from b_H is at least L(b_H), so the mean of this
    estimate is at most the policy's value). It must not fall below L(b0): tested with a
    one-sided 3-sigma margin, failure rate about 0.13 % if the bound held with equality."""
    from ignota.models import belief_update, initial_belief_given
    from ignota.models.gym_env import POMDPEnv

    p = tiger()
    r = hsvi(p, gap=0.5, time_limit=60)
    horizon = 50
    env = POMDPEnv(p, max_steps=horizon)
    returns = []
    for episode in range(100):
        obs, _ = env.reset(seed=1000 + episode)
        b = initial_belief_given(p, obs)
        total, disc = 0.0, 1.0
        for _ in range(horizon):
            a = r.alpha.action(b)
            obs, reward, terminated, truncated, _ = env.step(a)
            total += disc * reward
            disc *= p.discount
            b, _ = belief_update(p, b, a, obs)
            if terminated or truncated:
                break
        returns.append(total + disc * float(r.alpha.values(b)))
    returns = np.array(returns)
    margin = 3 * returns.std(ddof=1) / math.sqrt(len(returns))
    assert returns.mean() >= r.lower - margin


@pytest.mark.slow
def test_4x3_reaches_reference_within_bounds(pomdp_dir):
    from ignota.models import read_pomdp

    p = read_pomdp(pomdp_dir / "4x3.95.POMDP")
    r = hsvi(p, gap=0.01, time_limit=120)
    assert r.converged
    assert r.lower <= GRID_4X3_95[1] and r.upper >= GRID_4X3_95[0]


def test_4x3_bounds_bracket_reference_quick(pomdp_dir):
    from ignota.models import read_pomdp

    p = read_pomdp(pomdp_dir / "4x3.95.POMDP")
    r = hsvi(p, gap=0.05, time_limit=30)
    assert r.lower <= GRID_4X3_95[1] and r.upper >= GRID_4X3_95[0]
    assert r.converged


# SARSOP after 60 s (../shared/reference/values.md), hallway with the raw file's reset convention
SARSOP_60 = {"hallway.pomdp": (0.9941, 1.2064), "hallway2.pomdp": (0.3569, 0.9035), "tiger-grid.pomdp": (2.2553, 2.5315)}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SARSOP_60))
def test_large_problems_bracket_sarsop(pomdp_dir, name):
    from ignota.models import read_pomdp

    p = read_pomdp(pomdp_dir / name)
    r = hsvi(p, gap=1e-3, time_limit=60)
    lo_ref, up_ref = SARSOP_60[name]
    # both are valid bounds on the same V*(b0): the intervals must overlap
    assert r.lower <= up_ref + 1e-6 and r.upper >= lo_ref - 1e-6


def test_errors():
    with pytest.raises(ValueError, match="discount"):
        HSVI(tiger(discount=1.0))
    with pytest.raises(ValueError, match="gap"):
        hsvi(tiger(), gap=0.0)


@pytest.mark.gpu
def test_cuda_runs_the_same_trials():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    p = tiger()
    cpu = hsvi(p, gap=0.1, max_trials=20)
    gpu = hsvi(p.to("cuda"), gap=0.1, max_trials=20)
    assert gpu.lower == pytest.approx(cpu.lower, abs=1e-8) and gpu.upper == pytest.approx(cpu.upper, abs=1e-8)


@pytest.mark.parametrize("compiled", [False, True])
def test_sawtooth_dense_and_support_filtered_paths_match_brute_force(compiled):
    """Every evaluation path of the sawtooth (plain: dense for small batches, support-filtered
    torch pairs for large ones; compiled: the kernel over support lists) against the formula
    evaluated point by point, on sparse beliefs."""
    rng = np.random.default_rng(3)
    n_s = 12
    corners = torch.from_numpy(rng.uniform(5.0, 10.0, n_s))
    ub = SawtoothUpperBound(corners, capacity=4, compiled=compiled)  # also exercises the doubling

    def sparse_beliefs(n):
        b = rng.exponential(size=(n, n_s)) * (rng.uniform(size=(n, n_s)) < 0.4)
        b[np.arange(n), rng.integers(0, n_s, n)] += 0.5
        return b / b.sum(1, keepdims=True)

    pts = sparse_beliefs(300)
    for p in pts:
        ub.add(torch.from_numpy(p), float(p @ corners.numpy()) - rng.uniform(0.0, 2.0))
    c, vals = corners.numpy(), ub.values_at_points.numpy()

    def brute(b):
        best = 0.0
        for p, v in zip(pts, vals):
            phi = min(b[s] / p[s] for s in range(n_s) if p[s] > 0)
            best = min(best, phi * (v - p @ c))
        return b @ c + best

    queries = np.concatenate([sparse_beliefs(40), pts[:5]])
    want = np.array([brute(b) for b in queries])
    small = np.array([ub.evaluate(b[None])[0] for b in queries])  # 1 x 300 x 12: dense path
    large = ub.evaluate(queries)  # 45 x 300 x 12 > 1e5: support-filtered path
    assert np.allclose(small, want, atol=1e-12) and np.allclose(large, want, atol=1e-12)
    assert torch.allclose(ub(torch.from_numpy(queries)), torch.from_numpy(want), atol=1e-12)
    assert (ub.evaluate(pts[:5]) <= vals[:5] + 1e-12).all()  # never above a stored point


def _root_choice(solver, weighted):
    """The observation a trial from ``b0`` should follow (eq. 2.38: ``P(o | b, a)`` times the
    excess of eq. 2.39), or its unweighted variant, from the solver's public bounds."""
    p = solver.pomdp
    lo, up = solver.bounds()
    threshold = max(0.01, solver.zeta * (up - lo)) / p.discount
    tau = solver.model.successors(solver.b0)  # (A, O, S), unnormalised
    q = solver.model.immediate_reward(solver.b0) + p.discount * solver.upper_bound(tau).sum(-1)
    a = int(q.argmax())
    prob = tau[a].sum(-1)
    width = solver.upper_bound(tau[a]) - solver.lower_bound(tau[a])  # P(o) (U - L)(SE(b, a, o))
    score = width - prob * threshold if weighted else width / prob - threshold
    o = int(score.argmax())
    return a, o, float(score[o]), tau[a, o] / prob[o]


def test_trial_follows_the_observation_weighting_of_eq_2_38():
    """On POMDPs where weighting by ``P(o | b, a)`` and the unweighted excess pick different
    observations at the root, the trial's second belief is the weighted choice's successor."""
    checked = 0
    for seed in range(40):
        p = random_pomdp(seed, s=4, a=2, o=3, discount=0.9)
        solver = HSVI(p)
        a, o, score, successor = _root_choice(solver, weighted=True)
        _, o_plain, _, _ = _root_choice(solver, weighted=False)
        if o == o_plain or not score > 0:
            continue
        solver.trial(max(0.01, solver.zeta * (solver.bounds()[1] - solver.bounds()[0])))
        visited = torch.from_numpy(solver._visited[: solver._n_visited])
        assert visited.shape[0] >= 2
        assert torch.allclose(visited[1], successor, atol=1e-12), (seed, a, o, o_plain)
        checked += 1
    assert checked >= 3  # the test is only discriminating where the two rules disagree


def test_sawtooth_with_subnormal_point_entries_stays_finite():
    """``1 / b_i(s)`` overflowed for subnormal entries, and ``0 * inf`` put NaN in the bound
    (issue 11, item 5); the capped inverse keeps it finite and still an upper bound."""
    corners = torch.tensor([10.0, 10.0, 10.0])
    saw = SawtoothUpperBound(corners)
    saw.add(torch.tensor([1.0 - 1e-310, 1e-310, 0.0]), 5.0)
    queries = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.2, 0.3, 0.5]])
    values = saw(queries)
    assert bool(torch.isfinite(values).all())
    assert bool((values <= 10.0 + 1e-12).all())  # never above the corner interpolation
    assert float(values[1]) <= 10.0  # b = e_0 is outside the point's support: corners only
    saw.prune()
    assert bool(torch.isfinite(saw(queries)).all())


def test_time_limit_holds_inside_trials_and_setup(pomdp_dir):
    """A run returns within 10% + 2 s of its limit, setup included (issue 11, item 4)."""
    import time

    from ignota.models.pomdp_file import read_pomdp

    p = read_pomdp(pomdp_dir / "hallway2.pomdp")
    start = time.perf_counter()
    result = hsvi(p, time_limit=1.0)
    assert time.perf_counter() - start < 1.0 * 1.1 + 2.0
    assert result.seconds < 1.0 * 1.1 + 2.0 and not result.converged
    assert result.lower <= result.upper


def test_discount_near_one_runs_and_brackets():
    """Discount 0.99999: the MDP bound by policy iteration (value iteration raised
    NotConvergedError after 100,000 iterations), bounds finite and ordered."""
    p = tiger(discount=0.99999)
    result = hsvi(p, time_limit=1.0)
    assert math.isfinite(result.lower) and math.isfinite(result.upper)
    assert result.lower <= result.upper
    assert result.lower >= -1.0 / (1 - 0.99999) - 1e-6  # at least "listen forever"


def _random_points(rng, n, n_s, density):
    b = rng.exponential(size=(n, n_s)) * (rng.uniform(size=(n, n_s)) < density)
    b[np.arange(n), rng.integers(0, n_s, n)] += 0.3
    return b / b.sum(1, keepdims=True)


@pytest.mark.parametrize("density", [0.2, 0.6, 1.0])
def test_compiled_sawtooth_is_the_plain_path_exactly(density):
    """The compiled sawtooth (early exits over support lists) gives the plain path's values bit
    for bit, from any start index, and after pruning keeps the same points; its ids stay in
    order so that first_index finds the points added since an id."""
    rng = np.random.default_rng(int(10 * density))
    n_s = 9
    corners = torch.from_numpy(rng.uniform(5.0, 10.0, n_s))
    plain, fast = SawtoothUpperBound(corners, compiled=False), SawtoothUpperBound(corners, capacity=2)
    pts = _random_points(rng, 150, n_s, density)
    pts[100:110] = pts[:10]  # duplicates, some of them redundant
    for k, p in enumerate(pts):
        value = float(p @ corners.numpy()) - rng.uniform(0.0, 3.0) + (0.5 if k >= 100 else 0.0)
        plain.add(p, value)
        fast.add(p, value)
    queries = np.concatenate([_random_points(rng, 60, n_s, density), pts[:20], 0.3 * pts[20:30]])
    for start in (0, 1, 77, 149, 150):
        assert np.array_equal(plain.evaluate(queries, start), fast.evaluate(queries, start)), start
    assert plain.prune() == fast.prune() > 0
    assert np.array_equal(plain._ids[: plain.size], fast._ids[: fast.size])
    assert np.array_equal(plain.evaluate(queries), fast.evaluate(queries))
    ids = fast._ids[: fast.size]
    assert (np.diff(ids) > 0).all()
    assert fast.first_index(int(ids[5])) == 5 and fast.first_index(fast.next_id) == fast.size
    fast.add(pts[0], float(pts[0] @ corners.numpy()) - 4.0)  # the lists are rebuilt after keep
    plain.add(pts[0], float(pts[0] @ corners.numpy()) - 4.0)
    assert np.array_equal(plain.evaluate(queries), fast.evaluate(queries))


def _check_cached_nodes(solver):
    """Every cached node's successor bound equals the bound computed afresh."""
    assert solver._nodes
    for node in solver._nodes.values():
        if node.up is None:
            continue
        tau = solver.model.successors_numpy(node.b)
        live = np.flatnonzero(tau.sum(-1).reshape(-1) > 0)
        fresh = solver._children_upper(type(node)(node.b), tau, live)
        assert np.allclose(solver._children_upper(node, tau, live), fresh, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_node_cache_and_compiled_sawtooth_give_the_plain_bounds(seed):
    """The belief-node cache (upper bounds at a node's successors kept and brought up to date
    with the points added since) and the compiled sawtooth give the bounds of the plain path
    (every node from scratch, numpy sawtooth) trial by trial, and the cached values equal
    fresh ones after many trials with pruning in between."""
    p = random_pomdp(seed, s=5, a=3, o=3, discount=0.95)
    fast, plain = HSVI(p, prune_every=7), HSVI(p, prune_every=7, cache=False, compiled=False)
    for _ in range(30):
        fast.run(gap=1e-6, max_trials=fast.trials + 1)
        plain.run(gap=1e-6, max_trials=plain.trials + 1)
        assert np.allclose(fast.bounds(), plain.bounds(), rtol=0, atol=1e-9)
    _check_cached_nodes(fast)
    assert fast.cache_hits >= 20  # the cache was used


def test_adaptive_depth_limit_is_where_trials_must_stop():
    """With ``max_depth=None`` a trial of precision eps descends at most to the first depth t
    where eps gamma^-t reaches the widest possible gap W (no belief's gap is wider), and no
    shallower; a fixed ``max_depth`` is used as given."""
    p = random_pomdp(4, s=4, a=2, o=3, discount=0.95)
    solver = HSVI(p)
    gamma, width = p.discount, solver._width
    beliefs = _beliefs(4, 200, 1)
    gaps = solver.upper_bound(beliefs) - solver.lower_bound(beliefs)
    assert float(gaps.max()) <= width + 1e-9
    for eps in (1e-3, 0.1, 0.5 * width):
        limit = solver.depth_limit(eps)
        assert eps * gamma ** -(limit - 1) >= width > eps * gamma ** -(limit - 2)
    assert solver.depth_limit(2 * width) == 1
    assert HSVI(p, max_depth=7).depth_limit(1e-3) == 7
    solver.run(gap=1e-3, max_trials=20)
    lo, up = solver.bounds()
    assert lo <= up


def test_sweep_backs_up_each_recent_belief_once():
    """A sweep over visited beliefs with repeats (trials cycle at discount 0.999) adds the same
    vectors as one over the distinct beliefs in order of their last visit, each once."""
    p = tiger(discount=0.95)
    beliefs = np.array([[x, 1.0 - x] for x in (0.5, 0.15, 0.85, 0.3, 0.97, 0.6)])
    order = [0, 1, 2, 1, 0, 3, 4, 3, 5, 2]  # last visits: 1, 0, 4, 3, 5, 2
    with_repeats, distinct = HSVI(p), HSVI(p)
    with_repeats._remember([beliefs[i] for i in order])
    distinct._remember([beliefs[i] for i in (1, 0, 4, 3, 5, 2)])
    added = with_repeats.sweep(max_beliefs=6)
    assert added == distinct.sweep(max_beliefs=6) > 0
    assert np.array_equal(with_repeats._vectors, distinct._vectors)
    assert np.array_equal(with_repeats._recent_beliefs(6), beliefs[[1, 0, 4, 3, 5, 2]])
    assert np.array_equal(with_repeats._recent_beliefs(3), beliefs[[3, 5, 2]])
    limited, last = HSVI(p), HSVI(p)
    limited._remember([beliefs[i] for i in order])
    last._remember([beliefs[i] for i in (3, 5, 2)])
    limited.sweep(max_beliefs=3)
    last.sweep(max_beliefs=3)
    assert np.array_equal(limited._vectors, last._vectors)


@pytest.mark.parametrize("density", [0.3, 1.0])
def test_sawtooth_without_dense_arrays_is_the_dense_one_exactly(density):
    """The sawtooth kept as support lists only (``dense=False``, HSVI's sparse beliefs) gives the
    dense one's values bit for bit on dense and on sparse-row queries, from any start index,
    prunes the same points and rebuilds the points it holds."""
    rng = np.random.default_rng(int(7 * density))
    n_s = 10
    corners = torch.from_numpy(rng.uniform(5.0, 10.0, n_s))
    dense, lists = SawtoothUpperBound(corners, capacity=2), SawtoothUpperBound(corners, dense=False)
    pts = _random_points(rng, 120, n_s, density)
    pts[90:100] = pts[:10]
    for k, p in enumerate(pts):
        value = float(p @ corners.numpy()) - rng.uniform(0.0, 3.0) + (0.5 if k >= 90 else 0.0)
        dense.add(p, value)
        index = np.flatnonzero(p > 0)
        lists.add_sparse(index, p[index], value) if k % 2 else lists.add(p, value)
    queries = np.concatenate([_random_points(rng, 50, n_s, density), pts[:20], 0.3 * pts[20:30]])
    rows, states = np.nonzero(queries > 0)
    pointer = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=queries.shape[0]))])
    for start in (0, 1, 57, 119, 120):
        want = dense.evaluate(queries, start)
        assert np.array_equal(want, lists.evaluate(queries, start)), start
        assert np.allclose(want, lists.evaluate_rows(pointer, states, queries[rows, states], start), rtol=0, atol=1e-12)
        assert np.allclose(want, dense.evaluate_rows(pointer, states, queries[rows, states], start), rtol=0, atol=1e-12)
    assert np.allclose(dense.values_at_points.numpy(), lists.values_at_points.numpy(), rtol=0, atol=1e-12)
    assert dense.prune() == lists.prune() > 0
    assert np.array_equal(dense._ids[: dense.size], lists._ids[: lists.size])
    assert torch.equal(dense.points, lists.points)
    assert np.array_equal(dense.evaluate(queries), lists.evaluate(queries))
    lists.add(pts[0], float(pts[0] @ corners.numpy()) - 4.0)  # appending after the compaction
    dense.add(pts[0], float(pts[0] @ corners.numpy()) - 4.0)
    assert np.array_equal(dense.evaluate(queries), lists.evaluate(queries))
    with pytest.raises(ValueError, match="compiled"):
        SawtoothUpperBound(corners, dense=False, compiled=False)


def test_lower_bound_over_the_support_is_the_dense_product():
    """``_rows_max_dot`` (the lower bound at sparse rows, over a range of vectors) equals the
    dense product's max and argmax, empty rows included."""
    from ignota.policies.hsvi import _rows_max_dot, _rows_max_dot_t

    rng = np.random.default_rng(5)
    vectors = rng.normal(size=(30, 14))
    queries = _random_points(rng, 25, 14, 0.3) * rng.uniform(0.1, 1.0, (25, 1))
    queries[[3, 17]] = 0.0
    rows, states = np.nonzero(queries > 0)
    pointer = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=25))])
    for first, last in ((0, 30), (12, 30), (29, 30)):
        best, arg = _rows_max_dot(vectors, first, last, pointer, states, queries[rows, states])
        dense = queries @ vectors[first:last].T
        assert np.allclose(best, dense.max(1), rtol=0, atol=1e-12)
        assert np.array_equal(arg, dense.argmax(1) + first)
        # the state-major kernel: the same sums in the same order, bit for bit
        padded = np.zeros((14, 40))
        padded[:, :30] = vectors.T
        best_t, arg_t = _rows_max_dot_t(padded, first, last, pointer, states, queries[rows, states])
        assert np.array_equal(best_t, best) and np.array_equal(arg_t, arg)


def _sparse_random_pomdp(seed, s=8, a=3, o=4, discount=0.95):
    """A random POMDP with zeros in T and O (observations of probability zero: empty successor
    rows) and a terminal state."""
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(a, s, s, generator=g) * (torch.rand(a, s, s, generator=g) < 0.4) + 0.01 * torch.eye(s)
    z = torch.rand(a, s, o, generator=g) * (torch.rand(a, s, o, generator=g) < 0.4)
    z[:, :, 0] += 0.05
    r = torch.randn(a, s, generator=g)
    terminal = torch.zeros(s, dtype=torch.bool)
    terminal[-1] = True
    b0 = torch.full((s,), 1.0 / (s - 1))
    b0[-1] = 0.0
    return TabularPOMDP.from_arrays(t / t.sum(-1, keepdim=True), z / z.sum(-1, keepdim=True), r, b0,
                                    discount=discount, terminal=terminal, name="zeros")


def test_sparse_beliefs_on_tiger_give_valid_converging_bounds():
    """Tiger is symmetric: at some successors two alpha vectors have exactly the same value, and
    which one a backup takes depends on the rounding of the sums (BLAS in the dense path, the
    support loop in the sparse one; torch 2.13 / numpy 2.4 broke the tie the other way from the
    versions this test was first run on), so the paths' lower bounds may part after a dozen
    trials, both valid. So here: every trial's bounds of both paths are monotone and bracket
    V*(b0), and both close to the exact value; the random models below, without ties, are held
    to the dense path trial by trial."""
    p = tiger(discount=0.95)
    for sparse_beliefs in (False, True):
        h = HSVI(p, prune_every=7, sparse_beliefs=sparse_beliefs)
        last = (-math.inf, math.inf)
        for _ in range(60):
            h.run(gap=1e-7, max_trials=h.trials + 1)
            low, up = h.bounds()
            assert low <= TIGER_95 + 1e-5 <= up + 2e-5, (sparse_beliefs, low, up)
            assert low >= last[0] - 1e-9 and up <= last[1] + 1e-9, (sparse_beliefs, last, (low, up))
            last = (low, up)
        h.run(gap=1e-3, max_trials=h.trials + 400)
        low, up = h.bounds()
        assert up - low < 1e-3 and abs(low - TIGER_95) < 2e-3, (sparse_beliefs, low, up)


@pytest.mark.parametrize("make", [lambda: random_pomdp(0, s=6, a=3, o=3, discount=0.95),
                                  lambda: random_pomdp(1, s=7, a=2, o=4, discount=0.9), lambda: _sparse_random_pomdp(2)],
                         ids=["random0", "random1", "zeros"])
def test_sparse_beliefs_give_the_dense_bounds(make):
    """Trials over sparse beliefs (successors as sparse rows, the sawtooth over support lists,
    the lower bound over the support, one action's backup, sparse sweeps and pruning) give the
    dense path's bounds to 1e-9 trial by trial, with the same points."""
    p = make()
    dense, sparse = HSVI(p, prune_every=7, sparse_beliefs=False), HSVI(p, prune_every=7, sparse_beliefs=True)
    assert not dense.sparse_beliefs and sparse.sparse_beliefs and not sparse.upper.dense
    for _ in range(30):
        dense.run(gap=1e-7, max_trials=dense.trials + 1)
        sparse.run(gap=1e-7, max_trials=sparse.trials + 1)
        assert np.allclose(dense.bounds(), sparse.bounds(), rtol=0, atol=1e-9)
    # the same points; the vectors may differ by which of two vectors equal at every visited
    # belief pruning keeps (ties broken after sums in another order), not in the bound there
    assert dense.upper.size == sparse.upper.size and abs(dense._n_vec - sparse._n_vec) <= 0.05 * dense._n_vec
    visited = torch.from_numpy(dense._visited[: dense._n_visited])
    assert torch.allclose(dense.lower_bound(visited), sparse.lower_bound(visited), rtol=0, atol=1e-9)
    beliefs = _beliefs(p.num_states, 50, 2)
    for bound in ("lower_bound", "upper_bound"):
        assert torch.allclose(getattr(dense, bound)(beliefs), getattr(sparse, bound)(beliefs), rtol=0, atol=1e-9)
    assert sparse._n_visited == dense._n_visited > 0 and len(sparse._visited_sparse) == sparse._n_visited
    assert sparse.cache_hits == dense.cache_hits
    # corner beliefs reached (the deterministic rows of "zeros") lowered the same corner values
    assert sparse.upper.corner_version == dense.upper.corner_version
    assert np.allclose(sparse.upper._c, dense.upper._c, rtol=0, atol=1e-9)
    if p.name == "zeros":
        assert dense.upper.corner_version > 0


def test_sparse_beliefs_are_chosen_by_size(monkeypatch):
    assert not HSVI(tiger()).sparse_beliefs
    monkeypatch.setattr(HSVI, "SPARSE_BELIEF_STATES", 2)
    assert HSVI(tiger()).sparse_beliefs
    with pytest.raises(ValueError, match="compiled"):
        HSVI(tiger(), compiled=False)


@pytest.mark.parametrize("dense", [True, False])
def test_lowered_corner_moves_every_point_offset(dense):
    """``lower_corner`` lowers ``c[s]`` and keeps each point's value: afterwards the sawtooth is
    the formula with the new corners (brute force), only lower, and a higher value changes
    nothing."""
    rng = np.random.default_rng(11)
    n_s = 8
    corners = torch.from_numpy(rng.uniform(5.0, 10.0, n_s))
    ub = SawtoothUpperBound(corners, dense=dense)
    pts = _random_points(rng, 40, n_s, 0.5)
    for p in pts:
        ub.add(p, float(p @ corners.numpy()) - rng.uniform(0.0, 2.0))
    vals = ub.values_at_points.numpy()
    queries = _random_points(rng, 30, n_s, 0.6)
    before = ub.evaluate(queries)
    assert not ub.lower_corner(3, 11.0) and ub.corner_version == 0
    assert ub.lower_corner(3, 2.0) and ub.lower_corner(5, 1.0) and ub.corner_version == 2
    c = corners.numpy().copy()
    c[3], c[5] = 2.0, 1.0
    assert np.array_equal(ub._c, c) and np.array_equal(ub.corners.numpy(), c)
    assert np.allclose(ub.values_at_points.numpy(), vals, rtol=0, atol=1e-12)

    def brute(b):
        best = 0.0
        for p, v in zip(pts, vals):
            phi = min(b[s] / p[s] for s in range(n_s) if p[s] > 0)
            best = min(best, phi * (v - p @ c))
        return b @ c + best

    after = ub.evaluate(queries)
    assert np.allclose(after, [brute(b) for b in queries], rtol=0, atol=1e-12)
    assert (after <= before + 1e-12).all() and (after < before - 1e-6).any()


def test_trial_beliefs_drop_tiny_entries():
    """``_trim`` zeroes the entries below TRIM times the largest and renormalises (dense and
    sparse alike), and leaves other beliefs untouched."""
    from ignota.policies.hsvi import TRIM, _trim

    b = np.array([0.5, 0.3 * TRIM, 0.0, 0.5 - 0.3 * TRIM])
    out = _trim(b)
    assert out[1] == 0.0 and out[2] == 0.0 and out.sum() == pytest.approx(1.0, abs=1e-15)
    index, values = _trim((np.array([0, 1, 3]), b[[0, 1, 3]]))
    assert np.array_equal(index, [0, 3]) and np.allclose(values, out[[0, 3]], rtol=0, atol=1e-15)
    plain = np.array([0.5, 2 * TRIM, 0.5 - 2 * TRIM])
    assert _trim(plain) is plain


def test_sparse_sweep_and_pruning_stop_at_a_deadline():
    """With sparse beliefs a sweep past its deadline backs nothing up and a pruning past its
    deadline keeps every vector and point; without a deadline both do their work."""
    import time

    p = random_pomdp(0, s=6, a=3, o=3, discount=0.95)
    solver = HSVI(p, prune_every=0, sparse_beliefs=True)
    solver.run(gap=1e-7, max_trials=25)
    n_vec, n_up, past = solver._n_vec, solver.upper.size, time.perf_counter() - 1.0
    assert solver.sweep(100, deadline=past) == 0 and solver._n_vec == n_vec
    solver.prune(deadline=past)
    assert (solver._n_vec, solver.upper.size) == (n_vec, n_up)
    added = solver.sweep(100)
    assert added > 0 and solver._n_vec == n_vec + added
    solver.prune()
    assert solver._n_vec < n_vec + added and solver.upper.size <= n_up


def test_fib_one_action_at_a_time_is_the_same_bound():
    """The FIB formed one ``a'`` at a time (large models) is the bound formed at once, and a
    deadline already passed leaves the policy-iteration start (an upper bound too)."""
    import time

    p = random_pomdp(2, s=6, a=3, o=3, discount=0.9)
    model = BeliefMDP.from_pomdp(p)
    whole = fast_informed_bound(p, model)
    parts = fast_informed_bound(p, model, chunk_entries=1)
    assert torch.allclose(whole, parts, rtol=0, atol=1e-12)
    start = fast_informed_bound(p, model, deadline=time.perf_counter() - 1.0, mdp_deadline=time.perf_counter() + 60,
                                chunk_entries=1)
    assert (start >= whole - 1e-12).all() and (start > whole + 1e-6).any()
    from ignota.policies.hsvi import _fib_future

    assert _fib_future(model, whole, time.perf_counter() - 1.0, 1) is None  # an iteration cut is dropped
    assert torch.equal(_fib_future(model, whole, time.perf_counter() - 1.0, 10**9), model.backup_vectors(whole).max(2).values)
