"""MDP value iteration and QMDP against brute-force policy enumeration and exact linear solves."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from ignota.models import BeliefAgent, TabularPOMDP, sample_episodes
from ignota.models.worlds import make_world
from ignota.policies.value_iteration import (
    NotConvergedError,
    QMDPPolicy,
    StatePolicyAgent,
    evaluate_policy,
    expected_return,
    mdp_upper_margin,
    policy_iteration,
    one_value_iteration,
    qmdp_action,
    simulate_state_policy,
    value_iteration,
)


def random_mdp(seed: int, n_states: int = 4, n_actions: int = 3, discount: float = 0.9,
               terminal: int | None = None, reward_shape: str = "as") -> TabularPOMDP:
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.ones(n_states) * 0.7, size=(n_actions, n_states))
    if reward_shape == "as":
        R = rng.normal(size=(n_actions, n_states))
    else:
        R = rng.normal(size=(n_actions, n_states, n_states))
    term = np.zeros(n_states, dtype=bool)
    if terminal is not None:
        # every action reaches the terminal state with probability >= 0.2: all policies proper
        T = 0.8 * T
        T[:, :, terminal] += 0.2
        T[:, terminal, :] = 0.0
        T[:, terminal, terminal] = 1.0
        term[terminal] = True
        R = -np.abs(R)
    Z = np.eye(n_states)
    return TabularPOMDP.from_arrays(T, Z, R, discount=discount, terminal=term)


def brute_force_optimum(pomdp: TabularPOMDP) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """Evaluate every deterministic stationary policy with numpy's linear solver; the optimal
    value is the state-wise maximum (some policy attains it in every state at once)."""
    T = pomdp.transition.numpy()
    R = pomdp.expected_reward.numpy()
    keep = ~pomdp.terminal.numpy()
    best, values = None, {}
    n_s = pomdp.num_states
    for policy in itertools.product(range(pomdp.num_actions), repeat=n_s):
        t_pi = T[list(policy), np.arange(n_s)][np.ix_(keep, keep)]
        r_pi = R[list(policy), np.arange(n_s)][keep]
        v = np.zeros(n_s)
        v[keep] = np.linalg.solve(np.eye(keep.sum()) - pomdp.discount * t_pi, r_pi)
        values[policy] = v
        best = v if best is None else np.maximum(best, v)
    optimal = [p for p, v in values.items() if np.allclose(v, best, atol=1e-9)]
    return best, optimal


@pytest.mark.parametrize("seed", range(5))
def test_discounted_matches_policy_enumeration(seed):
    mdp = random_mdp(seed, reward_shape="as" if seed % 2 else "ass")
    result = value_iteration(mdp, epsilon=1e-12)
    best, optimal = brute_force_optimum(mdp)
    assert result.converged
    np.testing.assert_allclose(result.values.numpy(), best, atol=1e-9)
    assert tuple(result.policy.tolist()) in optimal
    np.testing.assert_allclose(result.q_values.max(0).values.numpy(), result.values.numpy())


@pytest.mark.parametrize("seed", range(4))
def test_undiscounted_episodic_matches_policy_enumeration(seed):
    mdp = random_mdp(seed, n_states=5, discount=1.0, terminal=seed % 5)
    result = value_iteration(mdp, epsilon=1e-12)
    best, optimal = brute_force_optimum(mdp)
    np.testing.assert_allclose(result.values.numpy(), best, atol=1e-8)
    assert tuple(result.policy.tolist()) in optimal
    term = mdp.terminal
    assert bool((result.values[term] == 0).all()) and bool((result.q_values[:, term] == 0).all())


def test_backup_is_the_thesis_loop():
    """``oneValueIteration`` written as the thesis' double loop over states and actions."""
    mdp = random_mdp(7, n_states=6, n_actions=4)
    T, R = mdp.transition, mdp.expected_reward
    v = torch.randn(6, generator=torch.Generator().manual_seed(1))
    q, v_new, pi = one_value_iteration(T, R, v, mdp.discount)
    for s in range(6):
        qs = [float(R[a, s] + mdp.discount * sum(T[a, s, t] * v[t] for t in range(6))) for a in range(4)]
        assert q[:, s].tolist() == pytest.approx(qs)
        assert int(pi[s]) == int(np.argmax(qs))
        assert float(v_new[s]) == pytest.approx(max(qs))


def test_stops_at_max_norm_change_below_epsilon():
    mdp = random_mdp(3, discount=0.9)
    eps = 1e-4
    result = value_iteration(mdp, epsilon=eps)
    assert result.residual < eps
    previous = value_iteration(mdp, epsilon=eps, max_iterations=result.iterations - 1, raise_on_failure=False)
    assert not previous.converged and previous.residual >= eps


def test_greedy_policy_value_equals_vi_value_on_stochastic_maze():
    maze = make_world("small-maze-stochastic")
    result = value_iteration(maze, epsilon=1e-12)
    np.testing.assert_allclose(evaluate_policy(maze, result.policy).numpy(), result.values.numpy(), atol=1e-8)


def test_non_convergence_names_the_states_that_cannot_terminate():
    # state 1 loops on itself with reward -1 and discount 1: its value diverges
    T = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
    R = torch.tensor([[-1.0, -1.0, 0.0]])
    mdp = TabularPOMDP.from_arrays(T, torch.eye(3), R, discount=1.0, terminal=[False, False, True],
                                   state_names=["a", "loop", "goal"])
    with pytest.raises(NotConvergedError, match=r"did not converge in 200 iterations.*1 cannot \(e\.g\. loop\)"):
        value_iteration(mdp, max_iterations=200)
    result = value_iteration(mdp, max_iterations=200, raise_on_failure=False)
    assert not result.converged and result.iterations == 200
    assert float(result.values[0]) == -1.0
    # a discount below 1 makes it converge
    assert value_iteration(mdp, discount=0.9).converged


def test_bad_input():
    mdp = random_mdp(0)
    with pytest.raises(ValueError, match="epsilon"):
        value_iteration(mdp, epsilon=0.0)
    with pytest.raises(ValueError, match="discount"):
        value_iteration(mdp, discount=1.5)
    with pytest.raises(TypeError, match="TabularPOMDP"):
        value_iteration("tiger")
    with pytest.raises(ValueError, match="initial_values"):
        value_iteration(mdp, initial_values=torch.zeros(3))
    with pytest.raises(ValueError, match="policy must have shape"):
        evaluate_policy(mdp, torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="belief has"):
        qmdp_action(value_iteration(mdp), torch.ones(3) / 3)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_qmdp_action_batched(batch):
    mdp = random_mdp(11, n_states=4, n_actions=3)
    result = value_iteration(mdp)
    beliefs = torch.distributions.Dirichlet(torch.ones(4)).sample(batch)
    actions = qmdp_action(result, beliefs)
    assert actions.shape == batch
    flat = beliefs.reshape(-1, 4)
    expected = [int(np.argmax([float(b @ result.q_values[a]) for a in range(3)])) for b in flat]
    assert actions.reshape(-1).tolist() == expected


def test_qmdp_policy_reaches_the_m_maze_optimum(generator):
    """QMDP with exact belief tracking goes north twice, reads the corner, and earns -4."""
    maze = make_world("m-maze")
    agent = BeliefAgent(maze, QMDPPolicy(maze))
    episodes = sample_episodes(maze, agent, 20, generator, max_steps=50)
    assert [e.total_reward for e in episodes] == [-4.0] * 20


def test_oracle_simulation_is_seeded_and_unbiased():
    """Monte Carlo mean of the optimal policy's return against its exact value (VI).
    The tolerance is 4.5 standard errors: a false failure rate below 1e-5."""
    world = make_world("grid-4x3")
    result = value_iteration(world, epsilon=1e-12)
    exact = expected_return(result, world.initial_belief)
    a = simulate_state_policy(world, result, 4000, torch.Generator().manual_seed(5))
    b = simulate_state_policy(world, result, 4000, torch.Generator().manual_seed(5))
    assert torch.equal(a.discounted_returns, b.discounted_returns) and torch.equal(a.lengths, b.lengths)
    se = float(a.discounted_returns.std() / 4000**0.5)
    assert abs(float(a.discounted_returns.mean()) - exact) < 4.5 * se
    assert bool(a.terminated.all())


def test_state_policy_agent_in_the_mdp_world(generator):
    """The MDP policy through sample_episode agrees with the vectorised oracle rollouts and
    with the exact value (4.5 standard errors, false failure rate below 1e-5)."""
    world = make_world("mouse-maze-mdp")
    result = value_iteration(world, epsilon=1e-12)
    episodes = sample_episodes(world, StatePolicyAgent(world, result), 400, generator)
    returns = torch.tensor([e.discounted_return(world.discount) for e in episodes])
    exact = expected_return(result, world.initial_belief)
    assert abs(float(returns.mean()) - exact) < 4.5 * float(returns.std() / 20)
    with pytest.raises(ValueError, match="not fully observable"):
        StatePolicyAgent(make_world("mouse-maze"), result)


def test_oracle_simulation_truncates():
    maze = make_world("tunnels")
    rollouts = simulate_state_policy(maze, value_iteration(maze), 10, torch.Generator().manual_seed(0), max_steps=5)
    assert rollouts.lengths.tolist() == [5] * 10 and not bool(rollouts.terminated.any())
    assert rollouts.returns.tolist() == [-5.0] * 10


@pytest.mark.gpu
def test_runs_unchanged_on_cuda():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    world = make_world("tunnels")
    cpu = value_iteration(world)
    gpu = value_iteration(world.to("cuda"))
    assert torch.allclose(gpu.values.cpu(), cpu.values) and torch.equal(gpu.policy.cpu(), cpu.policy)
    runs = simulate_state_policy(world.to("cuda"), gpu, 1000, torch.Generator("cuda").manual_seed(0))
    assert abs(runs.mean_return() - expected_return(cpu, world.initial_belief)) < 4.5 * runs.standard_error()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_policy_iteration_matches_value_iteration(seed):
    mdp = random_mdp(seed)
    pi = policy_iteration(mdp)
    vi = value_iteration(mdp, epsilon=1e-13)
    assert pi.converged and pi.residual < 1e-10
    torch.testing.assert_close(pi.values, vi.values, atol=1e-9, rtol=0)
    assert torch.equal(pi.policy, vi.policy)


def test_policy_iteration_near_discount_one_and_the_margin_bounds_v_star():
    """At discount 0.99999 value iteration would need millions of backups (NotConvergedError at
    the default cap); policy iteration solves it, and any unconverged iterate plus its margin
    is still an upper bound."""
    mdp = random_mdp(4, discount=0.99999)
    with pytest.raises(NotConvergedError):
        value_iteration(mdp, max_iterations=100)
    exact = policy_iteration(mdp)
    assert exact.converged
    torch.testing.assert_close(exact.values, evaluate_policy(mdp, exact.policy), atol=1e-6, rtol=1e-12)
    for iterations in (1, 10, 100):
        partial = value_iteration(mdp, max_iterations=iterations, raise_on_failure=False)
        assert bool((partial.values + mdp_upper_margin(partial) >= exact.values - 1e-6).all())
        assert bool((partial.values - mdp_upper_margin(partial) <= exact.values + 1e-6).all())
    with pytest.raises(ValueError, match="discount below 1"):
        policy_iteration(mdp, discount=1.0)
