"""The tabular POMDP type: validation messages, the state estimator (thesis eq. 2.17) against a
hand computation, and seeded simulation."""

import pytest
import torch

from ignota.models import POMDPError, RandomAgent, TabularPOMDP, belief_update, sample_episode
from ignota.models.worlds import tiger


def test_validator_names_indices_and_sum():
    T = torch.full((2, 3, 3), 1 / 3)
    T[1, 2] = torch.tensor([0.5, 0.4, 0.03])
    with pytest.raises(POMDPError, match=r"T\[a=1, s=2, :\] sums to 0.93"):
        TabularPOMDP.from_arrays(T, torch.full((3, 2), 0.5), torch.zeros(2, 3))


def test_validator_negative_entry():
    O = torch.full((3, 2), 0.5)
    O[1] = torch.tensor([1.5, -0.5])
    with pytest.raises(POMDPError, match=r"O\[a=0, next_s=1, o=1\] = -0.5 is negative"):
        TabularPOMDP.from_arrays(torch.full((2, 3, 3), 1 / 3), O, torch.zeros(2, 3))


def test_belief_update_matches_bayes_rule_by_hand():
    m = tiger(accuracy=0.85)
    b, p = belief_update(m, torch.tensor([0.5, 0.5]), 0, 0)
    assert p.item() == pytest.approx(0.5)
    assert b.tolist() == pytest.approx([0.85, 0.15])
    b2, p2 = belief_update(m, b, 0, 0)
    assert p2.item() == pytest.approx(0.85 * 0.85 + 0.15 * 0.15)
    assert b2[0].item() == pytest.approx(0.85**2 / (0.85**2 + 0.15**2))


def test_belief_update_batched_equals_loop():
    m = tiger()
    beliefs = torch.distributions.Dirichlet(torch.ones(2)).sample((4, 3))
    actions = torch.tensor([0, 1, 2])
    obs = torch.tensor([[0], [1], [0], [1]])
    nb, p = belief_update(m, beliefs, actions, obs)
    assert nb.shape == (4, 3, 2) and p.shape == (4, 3)
    for i in range(4):
        for j in range(3):
            b1, p1 = belief_update(m, beliefs[i, j], int(actions[j]), int(obs[i, 0]))
            assert torch.allclose(nb[i, j], b1) and torch.allclose(p[i, j], p1)


def test_zero_probability_observation_is_a_clear_error():
    m = tiger(accuracy=1.0)
    with pytest.raises(ValueError, match="probability 0"):
        belief_update(m, torch.tensor([1.0, 0.0]), 0, 1)


def test_sampling_is_seeded_and_ordered_as_eq_6_8():
    m = tiger(episodic=True)
    runs = [sample_episode(m, RandomAgent(3), torch.Generator().manual_seed(5), max_steps=50) for _ in range(2)]
    assert runs[0].to_json() == runs[1].to_json()
    ep = runs[0]
    assert len(ep.observations) == len(ep.actions) + 1 == len(ep.rewards) + 1 == len(ep.states)
    assert ep.terminated and m.terminal[ep.states[-1]]


def test_expected_reward_from_outcome_dependent_reward():
    T = torch.tensor([[[0.25, 0.75], [1.0, 0.0]]])
    O = torch.tensor([[[0.5, 0.5], [0.1, 0.9]]])
    R = torch.arange(8.0).reshape(1, 2, 2, 2)
    m = TabularPOMDP(T, O, R, torch.tensor([1.0, 0.0]), 0.9)
    brute = torch.einsum("ast,ato,asto->as", T, O, R)
    assert torch.allclose(m.expected_reward, brute)
    assert m.reward_depends_on_outcome


def test_worlds_are_float64_whatever_the_global_default():
    """A user's float32 default must not coarsen a world (runner workers start in float32)."""
    from ignota.models.worlds import WORLDS, make_world

    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)
    try:
        for name in WORLDS:
            assert make_world(name).dtype == torch.float64, name
        m32 = TabularPOMDP.from_arrays(torch.full((1, 2, 2), 0.5, dtype=torch.float32),
                                       torch.full((2, 2), 0.5), torch.zeros(1, 2))
        assert m32.dtype == torch.float32  # a float32 tensor keeps its type
    finally:
        torch.set_default_dtype(old)


# --------------------------------------------------------------------------- sparse form
def test_sparse_validator_names_the_same_indices_as_the_dense_one():
    T = torch.full((2, 3, 3), 1 / 3, dtype=torch.float64)
    T[1, 2] = torch.tensor([0.5, 0.4, 0.03])
    with pytest.raises(POMDPError, match=r"T\[a=1, s=2, :\] sums to 0.93"):
        TabularPOMDP.from_arrays(T.to_sparse(), torch.full((3, 2), 0.5), torch.zeros(2, 3))
    O = torch.full((2, 3, 2), 0.5, dtype=torch.float64)
    O[0, 1] = torch.tensor([1.5, -0.5])
    with pytest.raises(POMDPError, match=r"O\[a=0, next_s=1, o=1\] = -0.5 is negative"):
        TabularPOMDP(torch.full((2, 3, 3), 1 / 3), O.to_sparse(), torch.zeros(2, 3, 1, 1), torch.full((3,), 1 / 3), 0.9)


def test_sparse_form_round_trips_and_keeps_the_expected_reward():
    T = torch.tensor([[[0.25, 0.75], [1.0, 0.0]]], dtype=torch.float64)
    O = torch.tensor([[[0.5, 0.5], [0.1, 0.9]]], dtype=torch.float64)
    R = torch.arange(8.0, dtype=torch.float64).reshape(1, 2, 2, 2)
    m = TabularPOMDP(T, O, R, torch.tensor([1.0, 0.0]), 0.9)
    s = m.to_sparse()
    assert s.is_sparse and not m.is_sparse and s.transition._nnz() == 3
    torch.testing.assert_close(s.expected_reward, m.expected_reward)
    torch.testing.assert_close(s.to_dense().transition, T)
    torch.testing.assert_close(s.transition_row(0, 0), T[0, 0])
    torch.testing.assert_close(s.observation_matrix(0), O[0])
    assert s.summary()["transition_density"] == m.summary()["transition_density"] == 0.75
    assert s.summary()["sparse"] is True
