"""The gymnasium view: the checker on every built-in world and on files, seeding, exact sampling
(chi-square against the model's tables), rewards R(a, s, s', o), termination and truncation."""

from __future__ import annotations

import subprocess
import sys

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env
from scipy import stats

from ignota.models import TabularPOMDP
from ignota.models.gym_env import POMDPEnv, env_id, make_env, register_envs
from ignota.models.pomdp_file import write_pomdp
from ignota.models.worlds import WORLDS, tiger


def rollout(env: POMDPEnv, seed: int, actions) -> list:
    obs, info = env.reset(seed=seed)
    out = [(obs, info["state"])]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated, info["state"]))
        if terminated or truncated:
            break
    return out


def random_pomdp(rng: np.random.Generator, S=3, A=2, O=3) -> TabularPOMDP:
    def stochastic(shape):
        x = rng.random(shape) ** 3  # some small probabilities
        return x / x.sum(-1, keepdims=True)
    return TabularPOMDP.from_arrays(
        stochastic((A, S, S)), stochastic((A, S, O)), rng.normal(size=(A, S, S, O)),
        initial_belief=stochastic((S,)), discount=0.9,
        initial_observation=torch.as_tensor(stochastic((S, O))))


@pytest.mark.parametrize("world", list(WORLDS))
def test_every_built_in_world_passes_the_checker(world):
    register_envs()
    env = gymnasium.make(env_id(world))
    check_env(env.unwrapped)
    assert env.unwrapped.spec.id == env_id(world)
    assert env.observation_space == gymnasium.spaces.Discrete(env.unwrapped.pomdp.num_observations)
    assert env.action_space == gymnasium.spaces.Discrete(env.unwrapped.pomdp.num_actions)
    check_env(make_env(world, render_mode="ansi"))
    env.close()


def test_every_world_is_registered():
    ids = register_envs()
    assert ids == [env_id(w) for w in WORLDS]
    assert all(i in gymnasium.registry for i in ids)
    assert env_id("tiger") == "ignota/Tiger-v0"
    assert env_id("grid-4x3") == "ignota/Grid4x3-v0"
    assert env_id("small-maze-stochastic") == "ignota/SmallMazeStochastic-v0"
    env = gymnasium.make("ignota/Tiger-v0", max_steps=7, discount=0.5, accuracy=0.6)
    assert env.unwrapped.max_steps == 7 and env.unwrapped.pomdp.discount == 0.5


def test_import_ignota_registers_every_world_without_torch():
    """``import ignota`` lists the worlds itself (no torch import): the list must be WORLDS'."""
    from ignota._gym_ids import WORLD_NAMES

    assert WORLD_NAMES == tuple(WORLDS)
    code = ("import sys, ignota, gymnasium; assert 'torch' not in sys.modules, 'torch imported'; "
            "from ignota._gym_ids import WORLD_NAMES, env_id; "
            "assert all(env_id(w) in gymnasium.registry for w in WORLD_NAMES); "
            "env = gymnasium.make('ignota/Grid4x3-v0', max_steps=3); print(env.reset(seed=0)[0])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    # gymnasium 1.x's module:id form imports ignota, then finds the id, in a fresh interpreter
    code = "import gymnasium; env = gymnasium.make('ignota:ignota/Tiger-v0'); print(type(env.unwrapped).__name__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "POMDPEnv"


def test_files_open_as_environments(pomdp_dir, tmp_path):
    check_env(make_env(pomdp_dir / "tiger.95.POMDP"))
    check_env(make_env(str(pomdp_dir / "hallway.pomdp")))
    path = write_pomdp(random_pomdp(np.random.default_rng(0)), tmp_path / "random.POMDP", allow_lossy=True)
    env = make_env(path, max_steps=3)
    check_env(env)
    assert env.spec.id == "ignota/POMDPFile-v0" and env.spec.kwargs["source"] == str(path)


def test_same_seed_same_episode_other_seed_another():
    env = make_env("tiger", max_steps=50)
    actions = [0] * 50
    assert rollout(env, 5, actions) == rollout(env, 5, actions)
    assert rollout(env, 5, actions) != rollout(env, 6, actions)


def test_transitions_observations_and_rewards_are_exact():
    """Chi-square of (a, s, s', o) counts against T[a, s, s'] O[a, s', o]; the reward of every
    step equals R(a, s, s', o). With the fixed seed the test is deterministic; over seeds it
    fails with probability 1e-3 per table (the threshold on the p-value)."""
    rng = np.random.default_rng(1)
    model = random_pomdp(rng)
    env = POMDPEnv(model, max_steps=20_000)
    T, O, R = (x.numpy() for x in (model.transition, model.observation, model.full_reward))
    counts = np.zeros(T.shape[:2] + O.shape[1:2] + O.shape[2:])  # (A, S, S', O)
    obs, info = env.reset(seed=11)
    state = info["state"]
    policy = np.random.default_rng(2)
    for _ in range(20_000):
        a = int(policy.integers(model.num_actions))
        obs, reward, terminated, truncated, info = env.step(a)
        assert reward == R[a, state, info["state"], obs]
        counts[a, state, info["state"], obs] += 1
        state = info["state"]
    assert truncated and not terminated
    for a in range(model.num_actions):
        for s in range(model.num_states):
            n = counts[a, s].sum()
            expected = (T[a, s][:, None] * O[a]).ravel() * n
            keep = expected > 0
            assert counts[a, s].ravel()[~keep].sum() == 0  # zero-probability outcomes never drawn
            assert stats.chisquare(counts[a, s].ravel()[keep], expected[keep]).pvalue > 1e-3


def test_first_state_and_observation_follow_b0_and_initial_observation():
    """Chi-square on 4000 resets (failure rate 1e-3 over seeds)."""
    model = random_pomdp(np.random.default_rng(3))
    env = POMDPEnv(model)
    counts = np.zeros((model.num_states, model.num_observations))
    for seed in range(4000):
        obs, info = env.reset(seed=seed)
        counts[info["state"], obs] += 1
    expected = (model.initial_belief[:, None] * model.initial_observation).numpy().ravel() * 4000
    assert stats.chisquare(counts.ravel(), expected).pvalue > 1e-3


def test_termination_truncation_and_misuse():
    env = make_env("tiger", max_steps=4)
    env.reset(seed=0)
    results = [env.step(0) for _ in range(4)]
    assert [r[3] for r in results] == [False, False, False, True]
    assert not any(r[2] for r in results)
    with pytest.raises(ResetNeeded):
        env.step(0)
    assert POMDPEnv(tiger()).max_steps == 1000
    episodic = make_env("tiger", episodic=True)
    episodic.reset(seed=0)
    obs, reward, terminated, truncated, info = episodic.step(1)  # open a door: the episode ends
    assert terminated and not truncated and info["state_name"] == "done" and info["terminal"]
    assert reward in (10.0, -100.0)
    env.reset(seed=0)
    for bad in (3, -1, 1.0, "0", True):
        with pytest.raises(ValueError, match="action must be an integer"):
            env.step(bad)
    assert env.step(np.int64(0))[1] == -1.0
    with pytest.raises(ValueError, match="max_steps"):
        POMDPEnv(tiger(), max_steps=0)
    with pytest.raises(TypeError):
        POMDPEnv("tiger")
    with pytest.raises(ValueError, match="neither a built-in world"):
        make_env("no-such-world")


def test_info_holds_the_hidden_state_but_no_belief():
    env = make_env("tiger")
    _, info = env.reset(seed=1)
    assert set(info) == {"state", "state_name", "terminal", "steps"}
    *_, info = env.step(0)
    assert set(info) == {"state", "state_name", "terminal", "steps"} and info["steps"] == 1


def test_exports_from_ignota_models():
    import ignota.models as models
    from ignota.models import gym_env

    assert models.make_env is gym_env.make_env and models.POMDPEnv is gym_env.POMDPEnv
    with pytest.raises(AttributeError):
        models.no_such_name  # noqa: B018
    env = gymnasium.make("ignota.models.gym_env:ignota/Tiger-v0")
    assert isinstance(env.unwrapped, POMDPEnv)


def test_float32_model_samples_like_float64():
    env32 = POMDPEnv(tiger(dtype=torch.float32))
    env64 = POMDPEnv(tiger())
    assert rollout(env32, 9, [0] * 30) == rollout(env64, 9, [0] * 30)


@pytest.mark.gpu
def test_cuda_models_parse_and_sample(pomdp_dir):
    from ignota.models.pomdp_file import read_pomdp

    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    model = read_pomdp(pomdp_dir / "hallway.pomdp", device="cuda")
    assert model.device.type == "cuda" and model.reward.device.type == "cuda"
    env_gpu, env_cpu = POMDPEnv(model), POMDPEnv(model.to("cpu"))
    assert rollout(env_gpu, 4, [1, 2, 3] * 10) == rollout(env_cpu, 4, [1, 2, 3] * 10)
