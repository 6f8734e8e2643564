"""The belief-state MDP in its two forms: the sparse form (scipy CSR of the live transition, a
dense observation factor, ``T * O`` never formed) against the dense ``(A, O, S, S)`` form as the
second implementation, on random models with terminal states and zero entries, and on files of
the collection converted to sparse: successors, backups, bounds and HSVI's results agree."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ignota.models import TabularPOMDP, read_pomdp
from ignota.models.pomdp import belief_update, choose_sparse, sample_episode
from ignota.models.agents import RandomAgent
from ignota.policies.belief_mdp import BeliefMDP
from ignota.policies.exact_value_iteration import exact_value_iteration
from ignota.policies.hsvi import HSVI, blind_lower_bound, fast_informed_bound
from ignota.policies.value_iteration import policy_iteration

pytestmark = pytest.mark.usefixtures("one_thread")


def sparse_world(seed, s=9, a=3, o=4, discount=0.9, terminal=True):
    """A random POMDP with most of T's and O's entries zero (each row keeps its diagonal or
    first entry) and, optionally, two terminal states."""
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(a, s, s, generator=g) * (torch.rand(a, s, s, generator=g) < 0.3)
    t[:, torch.arange(s), torch.arange(s)] += 0.05
    z = torch.rand(a, s, o, generator=g) * (torch.rand(a, s, o, generator=g) < 0.4)
    z[..., 0] += 0.05
    r = torch.randn(a, s, generator=g)
    dead = torch.zeros(s, dtype=torch.bool)
    if terminal:
        dead[[1, s - 1]] = True
    return TabularPOMDP.from_arrays(t / t.sum(-1, keepdim=True), z / z.sum(-1, keepdim=True), r,
                                    discount=discount, terminal=dead)


def _beliefs(s, n, seed):
    g = torch.Generator().manual_seed(seed)
    e = -torch.log(torch.rand(n, s, generator=g, dtype=torch.float64))
    e[:, 0] = 0.0  # some zero entries
    return e / e.sum(1, keepdim=True)


@pytest.mark.parametrize("seed", range(3))
def test_sparse_form_equals_dense_form(seed):
    p = sparse_world(seed)
    q = p.to_sparse()
    dense, sparse = BeliefMDP.from_pomdp(p), BeliefMDP.from_pomdp(q)
    assert sparse.sparse and sparse.dynamics is None and not dense.sparse
    n_a, n_o, n_s = dense.shape
    assert sparse.shape == dense.shape
    b = _beliefs(n_s, 6, seed)
    torch.testing.assert_close(sparse.reward, dense.reward)
    torch.testing.assert_close(sparse.successors(b), dense.successors(b))
    torch.testing.assert_close(sparse.successors(b[0]), dense.successors(b[0]))
    torch.testing.assert_close(sparse.continue_probability(b), dense.continue_probability(b))
    g = torch.Generator().manual_seed(seed)
    chosen = torch.randn(n_a, n_o, n_s, generator=g, dtype=torch.float64)
    torch.testing.assert_close(sparse.backup_chosen(chosen), dense.backup_chosen(chosen))
    vectors = torch.randn(5, n_s, generator=g, dtype=torch.float64)
    torch.testing.assert_close(sparse.backup_vectors(vectors), dense.backup_vectors(vectors))
    # numpy twins, single and batched
    bn, cn = b.numpy(), torch.randn(4, n_a, n_o, n_s, generator=g, dtype=torch.float64).numpy()
    for model in (dense, sparse):
        np.testing.assert_allclose(model.successors_numpy(bn), dense.successors(b).numpy(), atol=1e-14)
        np.testing.assert_allclose(model.successors_numpy(bn[2]), dense.successors(b[2]).numpy(), atol=1e-14)
        np.testing.assert_allclose(model.backup_numpy(cn), np.stack([dense.backup_chosen(torch.from_numpy(c)).numpy()
                                                                     for c in cn]), atol=1e-12)
        np.testing.assert_allclose(model.backup_numpy(cn[1]), dense.backup_chosen(torch.from_numpy(cn[1])).numpy(),
                                   atol=1e-12)
    # no mass into or out of terminal states in either form
    assert float(sparse.successors(b)[..., ~sparse.live].abs().max()) == 0.0


def test_successors_are_the_state_estimator():
    """``tau / tau.sum()`` of the sparse form is SE(b, a, o) of the model (thesis eq. 2.17)."""
    p = sparse_world(4, terminal=False)
    m = BeliefMDP.from_pomdp(p.to_sparse())
    b = _beliefs(p.num_states, 1, 4)[0]
    tau = m.successors(b)
    for a in range(p.num_actions):
        for o in range(p.num_observations):
            new, prob = belief_update(p, b, a, o)
            torch.testing.assert_close(tau[a, o].sum(), prob)
            torch.testing.assert_close(tau[a, o] / tau[a, o].sum(), new)


def test_batched_belief_update_sparse_equals_dense():
    p = sparse_world(5, terminal=False)
    q = p.to_sparse()
    b = _beliefs(p.num_states, 12, 5)
    g = torch.Generator().manual_seed(5)
    a = torch.randint(p.num_actions, (12,), generator=g)
    o = torch.zeros(12, dtype=torch.long)  # observation 0 has positive probability everywhere
    for x, y in zip(belief_update(p, b, a, o), belief_update(q, b, a, o)):
        torch.testing.assert_close(x, y)


def test_bounds_and_mdp_values_sparse_equal_dense():
    p = sparse_world(6, discount=0.95)
    q = p.to_sparse()
    dense, sparse = BeliefMDP.from_pomdp(p), BeliefMDP.from_pomdp(q)
    torch.testing.assert_close(blind_lower_bound(sparse).vectors, blind_lower_bound(dense).vectors)
    torch.testing.assert_close(policy_iteration(q).q_values, policy_iteration(p).q_values)
    torch.testing.assert_close(fast_informed_bound(q, sparse), fast_informed_bound(p, dense))


@pytest.mark.parametrize("name", ["tiger.95.POMDP", "4x3.95.POMDP", "hallway.pomdp"])
def test_hsvi_on_files_converted_to_sparse(name, pomdp_dir):
    p = read_pomdp(pomdp_dir / name)
    q = p.to_sparse()
    assert q.is_sparse
    dense, sparse = HSVI(p).run(max_trials=15), HSVI(q).run(max_trials=15)
    assert sparse.trials == dense.trials == 15
    assert sparse.lower == pytest.approx(dense.lower, abs=1e-9)
    assert sparse.upper == pytest.approx(dense.upper, abs=1e-9)
    assert len(sparse.alpha) == len(dense.alpha)


def test_exact_value_iteration_sparse_equals_dense(pomdp_dir):
    p = read_pomdp(pomdp_dir / "tiger.95.POMDP")
    dense = exact_value_iteration(p, horizon=6)
    sparse = exact_value_iteration(p.to_sparse(), horizon=6)
    b0 = p.initial_belief
    assert sparse.value(b0) == pytest.approx(dense.value(b0), abs=1e-9)
    assert len(sparse.alpha) == len(dense.alpha)
    torch.testing.assert_close(sparse.alpha.vectors, dense.alpha.vectors)


def test_simulation_of_a_sparse_model_is_the_dense_one():
    p = sparse_world(7)
    q = p.to_sparse()
    e1 = sample_episode(p, RandomAgent(p.num_actions), torch.Generator().manual_seed(1), max_steps=40)
    e2 = sample_episode(q, RandomAgent(p.num_actions), torch.Generator().manual_seed(1), max_steps=40)
    assert (e1.states, e1.observations, e1.rewards) == (e2.states, e2.observations, e2.rewards)


def test_form_is_chosen_by_size_and_density():
    assert not choose_sparse(1_000, 10)  # small: dense
    assert choose_sparse(10**8, 10**5)  # large and sparse
    assert not choose_sparse(10**8, 5 * 10**7)  # large but dense
    # the dense form of a sparse model is available on request
    q = sparse_world(8).to_sparse()
    assert not BeliefMDP.from_pomdp(q, sparse=False).sparse


@pytest.mark.parametrize("form", ["dense", "sparse", "sparse-compiled"])
def test_sparse_successors_of_a_sparse_belief(form):
    p = sparse_world(9)
    m = BeliefMDP.from_pomdp(p, sparse=form != "dense")
    compiled = form == "sparse-compiled"
    n_a, n_o, n_s = m.shape
    b = np.zeros(n_s)
    b[[0, 3, 4]] = [0.2, 0.5, 0.3]
    dense = m.successors_numpy(b).reshape(n_a * n_o, n_s)
    pointer, states, probs = m.successors_sparse(np.array([0, 3, 4]), np.array([0.2, 0.5, 0.3]), compiled=compiled)
    rebuilt = np.zeros_like(dense)
    for row in range(n_a * n_o):
        part = slice(pointer[row], pointer[row + 1])
        assert np.all(np.diff(states[part]) > 0)
        rebuilt[row, states[part]] = probs[part]
    np.testing.assert_allclose(rebuilt, dense, atol=1e-15)
    assert pointer[-1] == np.count_nonzero(dense)
    again = m.successors_sparse(np.array([0, 3, 4]), np.array([0.2, 0.5, 0.3]), compiled=compiled)
    assert all(np.array_equal(x, y) for x, y in zip(again, (pointer, states, probs)))  # scratch left clean
