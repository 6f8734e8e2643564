"""The benchmark worlds: Table 5.2's statistics, the stated facts of each world, and the
thesis' optimal and oracle figures (exact by value iteration, and a seeded 1000-run Monte Carlo
check as in thesis 5.4)."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import pytest
import torch

from ignota.models import BeliefAgent, check_pomdp, sample_episodes
from ignota.models.worlds import WORLDS, make_world
from ignota.models.worlds.mouse_maze import mouse_maze_walls
from ignota.policies.value_iteration import (
    QMDPPolicy,
    evaluate_policy,
    expected_return,
    simulate_state_policy,
    value_iteration,
)

LAYOUTS = Path(__file__).resolve().parents[2] / "models" / "worlds" / "layouts"
REQUIRED = ["tiger", "grid-4x3", "mouse-maze", "mouse-maze-mdp", "load-unload", "m-maze",
            "small-maze", "small-maze-stochastic", "tunnels"]


def observations_used(world) -> int:
    return int((world.observation.sum((0, 1)) > 0).sum())


@pytest.mark.parametrize("name", REQUIRED)
def test_registered_and_valid(name):
    world = make_world(name)
    check_pomdp(world)
    assert name in WORLDS and world.summary()["states"] == world.num_states


# ------------------------------------------------------------------ Table 5.2
@pytest.mark.parametrize("name, states, observations, actions", [
    ("load-unload", 10, 3, 2),
    ("m-maze", 11, 6, 4),
    ("small-maze", 44, 38, 4),
    ("small-maze-stochastic", 44, 38, 4),
    ("tunnels", 165, 44, 4),
])
def test_table_5_2(name, states, observations, actions):
    world = make_world(name)
    assert (world.num_states, world.num_observations, world.num_actions) == (states, observations, actions)
    assert observations_used(world) == observations  # every observation occurs
    assert world.discount == 1.0 and int(world.terminal.sum()) == 1


# ------------------------------------------------------------------ barrier mazes, read independently
def read_grid(name):
    rows = [line for line in (LAYOUTS / f"{name}.txt").read_text().splitlines() if line.strip()]
    return np.array([[ch != "#" for ch in row] for row in rows]), rows


def bfs(free, source):
    h, w = free.shape
    dist = {source: 0}
    queue = deque([source])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nxt = (r + dr, c + dc)
            if 0 <= nxt[0] < h and 0 <= nxt[1] < w and free[nxt] and nxt not in dist:
                dist[nxt] = dist[(r, c)] + 1
                queue.append(nxt)
    return dist


@pytest.mark.parametrize("name, size, free_cells, classes", [("small_maze", 10, 44, 38), ("tunnels", 20, 165, 44)])
def test_layout_files(name, size, free_cells, classes):
    free, rows = read_grid(name)
    assert free.shape == (size, size)
    assert not free[0].any() and not free[-1].any() and not free[:, 0].any() and not free[:, -1].any()
    assert rows[1][1] == "G" and rows[-2][1] == "S" and rows[-2][-2] == "S"
    assert int(free.sum()) == free_cells
    padded = np.pad(free, 1)
    patterns = {tuple((~padded[r:r + 3, c:c + 3]).ravel()) for r, c in zip(*np.nonzero(free))}
    assert len(patterns) == classes
    assert len(bfs(free, (1, 1))) == free_cells  # connected


def test_tunnels_are_tunnels():
    free, _ = read_grid("tunnels")
    assert not (free[1:, 1:] & free[:-1, 1:] & free[1:, :-1] & free[:-1, :-1]).any()


@pytest.mark.parametrize("name, thesis, exact", [
    ("small-maze", -12.0, -12.0),
    ("small-maze-stochastic", -10.0, 2 - (8 / 7) * (7 + 14) / 2),
    ("tunnels", -33.0, None),
])
def test_maze_optimum_and_oracle(name, thesis, exact):
    """Exact expected total of the optimal fully observed policy, from the shortest paths (BFS on
    the layout file: 8/7 steps per move at success 0.875, +1 at the goal), by value iteration,
    and by linear-system policy evaluation; then the thesis' 1000-run average, seeded, within
    4.5 standard errors of the exact value (false failure rate below 1e-5)."""
    world = make_world(name)
    free, _ = read_grid("tunnels" if name == "tunnels" else "small_maze")
    dist = bfs(free, (1, 1))
    h, w = free.shape
    starts = [(h - 2, w - 2)] if name == "small-maze" else [(h - 2, 1), (h - 2, w - 2)]
    steps_per_move = 1.0 if name == "small-maze" else 8 / 7
    from_paths = 2 - steps_per_move * float(np.mean([dist[s] for s in starts]))
    if exact is not None:
        assert from_paths == pytest.approx(exact, abs=1e-12)
    result = value_iteration(world, epsilon=1e-12)
    vi = expected_return(result, world.initial_belief)
    assert vi == pytest.approx(from_paths, abs=1e-9)
    assert expected_return(evaluate_policy(world, result.policy), world.initial_belief) == pytest.approx(vi, abs=1e-9)
    assert abs(vi - thesis) < 0.15  # tunnels: -32.857 against "about -33.0"
    runs = simulate_state_policy(world, result, 1000, torch.Generator().manual_seed(2009))
    assert bool(runs.terminated.all())
    if name == "small-maze":
        assert runs.returns.tolist() == [-12.0] * 1000
    else:
        assert abs(runs.mean_return() - vi) < 4.5 * runs.standard_error()
        assert abs(runs.mean_return() - thesis) < 0.6


@pytest.mark.parametrize("name, thesis", [("small-maze-stochastic", -681.3), ("tunnels", -917.8)])
def test_random_controllers_average_the_thesis_lower_bound(name, thesis):
    """5.4: "1000 randomly initialised policies with between one and five internal states" average
    -681.3 on the stochastic Small Maze and -917.8 on Tunnels; the layouts were searched for these
    (docs/maze_layout_search.py --refine; 20000 controllers give -677.1 +- 1.9 and -918.1 +- 1.0).
    Seeded, 3000 controllers of ``bounds_run``'s kind (s.e. about 4.8 and 2.6), held to 2% of the
    thesis' figure (13.6 and 18.4). The first layouts gave -588 and -947 here."""
    from ignota.experiments.policy_search import bounds_run

    got = bounds_run(name, seed=13, controllers=3000)
    assert abs(got["random_mean"] - thesis) < 0.02 * abs(thesis)
    assert got["random_se"] < 0.4 * 0.02 * abs(thesis)


def test_deterministic_small_maze_is_solved_in_the_pomdp(generator):
    """A known start and deterministic moves keep the belief a point mass: QMDP earns -12."""
    world = make_world("small-maze")
    episodes = sample_episodes(world, BeliefAgent(world, QMDPPolicy(world)), 3, generator, max_steps=100)
    assert [e.total_reward for e in episodes] == [-12.0] * 3


# ------------------------------------------------------------------ M-Maze and Load/Unload
def test_m_maze_structure():
    maze = make_world("m-maze")
    Z = maze.initial_observation
    assert torch.equal(Z, maze.observation[0]) and bool(((Z == 0) | (Z == 1)).all())
    assert bool((maze.transition.sum(-1) == 1).all()) and bool(((maze.transition == 0) | (maze.transition == 1)).all())
    obs = Z.argmax(-1).tolist()
    # the mirror image (column c <-> 4 - c) looks the same everywhere except at the two corners
    mirror = {0: 4, 1: 3, 2: 2, 3: 1, 4: 0, 5: 7, 6: 6, 7: 5, 8: 10, 9: 9, 10: 8}
    differs = sorted(s for s in range(11) if obs[s] != obs[mirror[s]])
    assert differs == [0, 4]
    assert obs[8] == obs[10] and obs[5] == obs[7]  # the start legs are aliased
    assert maze.initial_belief[[8, 10]].tolist() == [0.5, 0.5] and bool(maze.terminal[9])
    assert [maze.observation_names[o] for o in obs] == [
        "1001", "1010", "1000", "1010", "1100", "0101", "0101", "0101", "0111", "0111", "0111"]


def test_m_maze_optimum_from_each_start():
    maze = make_world("m-maze")
    values = value_iteration(maze).values
    assert values[8].item() == -4.0 and values[10].item() == -4.0


def test_m_maze_discounted_optimum_of_chapter_6():
    """Table 6.2's optimal return -3.95 is the discounted return at discount 0.99:
    -(1 + .99 + .99^2 + .99^3 + .99^4) + .99^5 = -3.9500."""
    maze = make_world("m-maze", discount=0.99)
    value = expected_return(value_iteration(maze, epsilon=1e-12), maze.initial_belief)
    assert value == pytest.approx(-sum(0.99**t for t in range(5)) + 0.99**5, abs=1e-12)
    assert round(value, 2) == -3.95
    # and "hopeless" (-91.98) is 251 steps of -1 at that discount
    assert round(-sum(0.99**t for t in range(251)), 2) == -91.98


def test_load_unload():
    world = make_world("load-unload")
    result = value_iteration(world)
    assert expected_return(result, world.initial_belief) == -4.0
    names = world.state_names
    assert names[int(world.initial_belief.argmax())] == "0-unloaded"
    assert [names[i] for i in torch.nonzero(world.terminal).flatten()] == ["0-loaded"]
    obs = world.initial_observation.argmax(-1).tolist()
    assert [world.observation_names[o] for o in obs[:5]] == ["left-end", "corridor", "corridor", "corridor", "right-end"]
    assert obs[:5] == obs[5:]  # the load is not observed


def test_load_unload_pomdp_optimum(generator):
    """The load is hidden, but from the known start the belief stays a point mass: -4."""
    world = make_world("load-unload")
    episodes = sample_episodes(world, BeliefAgent(world, QMDPPolicy(world)), 3, generator, max_steps=50)
    assert [e.total_reward for e in episodes] == [-4.0] * 3
    assert episodes[0].actions == [1, 1, 1, 1, 0, 0, 0, 0]
    assert episodes[0].rewards == [-1, -1, -1, 1, -1, -1, -1, 1]


# ------------------------------------------------------------------ mouse maze (thesis 2.3.3, 2.5.2)
SHARED_SQUARES = [2, 6, 9, 10, 12, 17, 20, 23, 30, 31, 38, 45, 47, 48]


def test_mouse_maze_layout_is_consistent():
    walls = mouse_maze_walls()
    for k in range(1, 50):
        r, c = divmod(k - 1, 7)
        n, e, s, w = walls[k]
        assert n == (r == 0 or walls[k - 7][2])
        assert w == (c == 0 or walls[k - 1][1])
        assert e == (c == 6 or walls[k + 1][3])
        assert s == (r == 6 or walls[k + 7][0])


def test_mouse_maze_stated_facts():
    maze = make_world("mouse-maze")
    obs = maze.initial_observation.argmax(-1)
    assert obs[0].item() == 9 and maze.observation_names[9] == "1001"
    shared = sorted(k + 1 for k in torch.nonzero(obs == obs[1]).flatten().tolist())
    assert shared == SHARED_SQUARES
    assert maze.observation_names[int(obs[1])] == "1010"
    assert maze.initial_belief[45].item() == 1.0 and bool(maze.terminal[3]) and int(maze.terminal.sum()) == 1
    # success 0.9 else stay; into a wall: stay
    T = maze.transition
    assert {round(x, 12) for x in T[T > 0].tolist()} <= {0.1, 0.9, 1.0}
    assert T[0, 45, 38].item() == pytest.approx(0.9)  # 46 up to 39 (46 observes an opening north)
    assert T[1, 45, 45].item() == 1.0  # 46 down: the bottom wall
    R = maze.expected_reward
    assert set(R[:, 0].tolist()) == {-1.0}
    result = value_iteration(maze, discount=1.0)
    assert result.converged and result.values[45].item() > 0  # the cheese is reachable from 46
    mdp = make_world("mouse-maze-mdp")
    assert torch.equal(mdp.transition, maze.transition) and mdp.num_observations == 49
    assert torch.equal(mdp.initial_observation, torch.eye(49))


def test_mouse_maze_bit_flip_noise():
    noisy = make_world("mouse-maze", flip=0.1)
    Z = noisy.initial_observation
    assert Z[0, 9].item() == pytest.approx(0.9**4)
    assert Z[0, 8].item() == pytest.approx(0.1 * 0.9**3)  # one bit (W) flipped
    assert Z[0, 6].item() == pytest.approx(0.1**4)  # 0110: every bit flipped
    assert torch.allclose(Z.sum(-1), torch.ones(49))


# ------------------------------------------------------------------ 4x3 (thesis fig. 6.2)
def read_4x3_file(path):
    """The T: blocks of ``4x3.95.POMDP`` read directly (they are full 11x11 matrices)."""
    lines = [line.split("#")[0].strip() for line in path.read_text().splitlines()]
    lines = [line for line in lines if line]
    blocks = {}
    for i, line in enumerate(lines):
        if line.startswith("T:"):
            blocks[line.split(":")[1].strip()] = np.array([[float(x) for x in lines[i + 1 + k].split()] for k in range(11)])
        if line == "O: *":
            observation = np.array([[float(x) for x in lines[i + 1 + k].split()] for k in range(11)])
    return blocks, observation


def test_grid_4x3(pomdp_dir):
    grid = make_world("grid-4x3")
    assert (grid.num_states, grid.num_actions, grid.num_observations, grid.discount) == (11, 4, 4, 0.75)
    assert torch.nonzero(grid.terminal).flatten().tolist() == [3, 6]
    b0 = grid.initial_belief
    assert bool((b0[[3, 6]] == 0).all()) and torch.allclose(b0[b0 > 0], torch.full((9,), 1 / 9))
    blocks, file_obs = read_4x3_file(pomdp_dir / "4x3.95.POMDP")
    live = [s for s in range(11) if s not in (3, 6)]
    for a, name in enumerate(["n", "s", "e", "w"]):
        ours, theirs = grid.transition[a].numpy().copy(), blocks[name].copy()
        if name == "e":
            # the file's one slip: east from square 9 (bottom row) puts its south slip (into the
            # bottom wall: stay) on square 8, to the west. Ours stays.
            assert theirs[9, 8] == pytest.approx(0.1) and theirs[9, 9] == 0.0
            assert ours[9, 9] == pytest.approx(0.1) and ours[9, 8] == 0.0
            theirs[9, 8], theirs[9, 9] = 0.0, 0.1
        np.testing.assert_allclose(ours[live], theirs[live], atol=1e-12)
    file_names = ["left", "right", "neither", "both", "good", "bad"]
    ours = [grid.observation_names[o] for o in grid.initial_observation.argmax(-1).tolist()]
    theirs = [file_names[o] for o in file_obs.argmax(-1)]
    assert [ours[s] for s in live] == [theirs[s] for s in live]
    R = grid.full_reward[:, :, :, 0]
    assert R[0, 2, 3].item() == 1.0 and R[2, 5, 6].item() == -1.0 and R[0, 0, 0].item() == -0.04


def test_grid_4x3_values():
    """Russell and Norvig's figure 17.3 utilities come from R(s) = -0.04 undiscounted with
    rewards on states; here with rewards on entering, the value is theirs minus the reward of the
    current square: U(s) - (-0.04). Their (1,1) utility 0.705 (bottom-left) gives 0.745."""
    grid = make_world("grid-4x3", discount=1.0)
    values = value_iteration(grid, epsilon=1e-12).values
    assert values[7].item() == pytest.approx(0.705 + 0.04, abs=1e-3)
    assert values[0].item() == pytest.approx(0.812 + 0.04, abs=1e-3)
    assert values[5].item() == pytest.approx(0.660 + 0.04, abs=1e-3)
