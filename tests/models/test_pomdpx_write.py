"""POMDPX writer: the file parses as XML in the layout of SARSOP's examples, and the tables read
back from it (by a small reader here, for the full-table form the writer uses) are the model's,
bit for bit; models the format cannot hold are refused unless allow_lossy."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from ignota.models.pomdp import TabularPOMDP
from ignota.models.pomdpx_write import format_pomdpx, pomdpx_names, write_pomdpx
from ignota.models.worlds import make_world


def _read_back(text: str) -> dict:
    """The tables of a POMDPX file in the writer's form (one state, obs and action variable;
    full tables per action)."""
    root = ET.fromstring(text.encode())
    enum = {v.tag: v.find("ValueEnum").text.split() for v in root.find("Variable") if v.find("ValueEnum") is not None}
    S, O, A = len(enum["StateVar"]), len(enum["ObsVar"]), len(enum["ActionVar"])

    def per_action(section: str, tag: str, shape) -> tuple[np.ndarray, list[str]]:
        node = root.find(section)[0]
        out = np.empty((A, *shape))
        for entry in node.find("Parameter"):
            parts = entry.find("Instance").text.split()
            assert parts[1:] == ["-"] * (len(parts) - 1)
            out[enum["ActionVar"].index(parts[0])] = np.array(
                [float(x) for x in entry.find(tag).text.split()]).reshape(shape)
        return out, node.find("Parent").text.split()

    b0 = np.array([float(x) for x in root.find("InitialStateBelief/CondProb/Parameter/Entry/ProbTable").text.split()])
    T, t_parents = per_action("StateTransitionFunction", "ProbTable", (S, S))
    Z, z_parents = per_action("ObsFunction", "ProbTable", (S, O))
    parents = root.find("RewardFunction/Func/Parent").text.split()
    shape = {"state_0": S, "state_1": S, "obs": O}
    R, _ = per_action("RewardFunction", "ValueTable", tuple(shape[p] for p in parents[1:]))
    assert t_parents == ["action", "state_0"] and z_parents == ["action", "state_1"] and parents[:2] == ["action", "state_0"]
    full = R.reshape((A, S) + tuple(S if "state_1" in parents else 1 for _ in [0]) + (O if "obs" in parents else 1,))
    return {"discount": float(root.find("Discount").text), "initial": b0, "transition": T, "observation": Z,
            "reward": full, "names": enum}


def _random_pomdp(seed: int, reward_shape: tuple) -> TabularPOMDP:
    g = torch.Generator().manual_seed(seed)
    A, S, O = 3, 4, 2
    T = torch.rand(A, S, S, generator=g, dtype=torch.float64)
    Z = torch.rand(A, S, O, generator=g, dtype=torch.float64)
    b0 = torch.rand(S, generator=g, dtype=torch.float64)
    R = torch.randn(*reward_shape, generator=g, dtype=torch.float64)
    return TabularPOMDP(T / T.sum(-1, keepdim=True), Z / Z.sum(-1, keepdim=True), R, b0 / b0.sum(), 0.9, name="rnd")


@pytest.mark.parametrize("reward_shape", [(3, 4, 1, 1), (3, 4, 4, 1), (3, 4, 1, 2), (3, 4, 4, 2)])
def test_tables_read_back_bit_for_bit(reward_shape):
    pomdp = _random_pomdp(sum(reward_shape), reward_shape)
    back = _read_back(format_pomdpx(pomdp))
    assert back["discount"] == 0.9
    assert np.array_equal(back["initial"], pomdp.initial_belief.numpy())
    assert np.array_equal(back["transition"], pomdp.transition.numpy())
    assert np.array_equal(back["observation"], pomdp.observation.numpy())
    assert np.array_equal(back["reward"], pomdp.reward.numpy())


def test_tiger_in_the_layout_of_sarsops_example(tmp_path):
    tiger = make_world("tiger")
    path = write_pomdpx(tiger, tmp_path / "tiger.pomdpx")
    back = _read_back(path.read_text())
    assert back["names"]["StateVar"] == ["tiger-left", "tiger-right"]
    assert back["names"]["ActionVar"] == ["listen", "open-left", "open-right"]
    root = ET.fromstring(path.read_bytes())
    assert root.tag == "pomdpx" and root.find("Variable/StateVar").get("fullyObs") == "false"
    assert [c.tag for c in root] == ["Description", "Discount", "Variable", "InitialStateBelief",
                                     "StateTransitionFunction", "ObsFunction", "RewardFunction"]
    assert np.array_equal(back["reward"][:, :, 0, 0], tiger.expected_reward.numpy())


def test_models_the_format_cannot_hold_need_allow_lossy():
    grid = make_world("grid-4x3")
    with pytest.raises(ValueError, match="POMDPX cannot express terminal states"):
        format_pomdpx(grid)
    text = format_pomdpx(grid, allow_lossy=True)
    assert "not expressible in POMDPX and dropped: terminal states" in text
    assert np.array_equal(_read_back(text)["transition"], grid.transition.numpy())


def test_names_that_are_not_tokens_are_replaced():
    assert pomdpx_names(["a b", "c"], "s") == ["s0", "s1"]
    assert pomdpx_names(["x", "x"], "o") == ["o0", "o1"]
    assert pomdpx_names(["-", "y"], "a") == ["a0", "a1"]
    assert pomdpx_names(["left", "right-1"], "s") == ["left", "right-1"]
    pomdp = _random_pomdp(1, (3, 4, 1, 1))
    pomdp = TabularPOMDP(pomdp.transition, pomdp.observation, pomdp.reward, pomdp.initial_belief, 0.9,
                         state_names=["a b", "c", "d", "e"], name="x <&> y")
    text = format_pomdpx(pomdp)
    assert "<ValueEnum>s0 s1 s2 s3</ValueEnum>" in text and "x &lt;&amp;&gt; y" in text


def test_round_trip_through_ignotas_pomdpx_reader(tmp_path):
    reader = pytest.importorskip("ignota.models.pomdpx", reason="the POMDPX reader (models/pomdpx.py) is not there yet")
    read = getattr(reader, "read_pomdpx", None)
    if read is None:
        pytest.skip("models/pomdpx.py has no read_pomdpx")
    pomdp = _random_pomdp(7, (3, 4, 4, 2))
    back = read(write_pomdpx(pomdp, tmp_path / "rnd.pomdpx"))
    assert torch.equal(back.transition, pomdp.transition) and torch.equal(back.observation, pomdp.observation)
    assert torch.equal(back.initial_belief, pomdp.initial_belief) and back.discount == pomdp.discount
    assert torch.equal(torch.broadcast_to(back.reward, (3, 4, 4, 2)), torch.broadcast_to(pomdp.reward, (3, 4, 4, 2)))


def test_tiger_round_trips_through_the_reader_with_its_names(tmp_path):
    reader = pytest.importorskip("ignota.models.pomdpx", reason="the POMDPX reader (models/pomdpx.py) is not there yet")
    tiger = make_world("tiger").to(dtype=torch.float64)
    back = reader.read_pomdpx(write_pomdpx(tiger, tmp_path / "tiger.pomdpx"))
    assert list(back.state_names) == list(tiger.state_names) and list(back.action_names) == list(tiger.action_names)
    assert list(back.observation_names) == list(tiger.observation_names)
    assert torch.equal(back.transition, tiger.transition) and torch.equal(back.observation, tiger.observation)
    assert torch.equal(back.expected_reward, tiger.expected_reward) and back.discount == tiger.discount
