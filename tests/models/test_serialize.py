"""The pickle-free .npz format (models/serialize.py): every builtin kind round-trips, and
tree_equal (which the save/load tests lean on) tells trees apart."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
import torch

from ignota.models.serialize import load_tree, save_tree, tree_equal


@dataclass
class Point:
    x: torch.Tensor
    label: str = "p"
    cache: dict = field(default_factory=dict)
    count: int = field(default=0, init=False)


def test_every_kind_round_trips(tmp_path):
    p = Point(torch.arange(6, dtype=torch.int32).reshape(2, 3), "q", {1: (2.5, None), "a": [True, float("inf")]})
    p.count = 7
    tree = {"p": p, "ints": [1, 2], "nan": float("nan"), "arr": np.eye(2, dtype=np.float32), "t": (1, "x"),
            "grad": torch.ones(2, requires_grad=True), "bool": torch.tensor([True, False]),
            "c": torch.tensor([1 + 2j]), "empty": torch.zeros(0, 3)}
    back = load_tree(save_tree(tmp_path / "t.npz", tree, "test", {"Point": Point}), "test", {"Point": Point})
    assert tree_equal(back, tree) and back["p"].count == 7 and back["grad"].requires_grad


@pytest.mark.parametrize("other", [
    torch.tensor([1.0, 2.0 + 1e-12]), torch.tensor([1.0, 2.0], dtype=torch.float32), torch.tensor([1, 2]),
    torch.tensor([[1.0, 2.0]]), [1.0, 2.0]])
def test_tree_equal_tells_trees_apart(other):
    assert tree_equal(torch.tensor([1.0, 2.0]), torch.tensor([1.0, 2.0]))
    assert not tree_equal(torch.tensor([1.0, 2.0]), other)


def test_tree_equal_compares_every_field_and_key_order():
    a = Point(torch.zeros(2), cache={1: 1, 2: 2})
    assert tree_equal(a, Point(torch.zeros(2), cache={1: 1, 2: 2}))
    assert not tree_equal(a, Point(torch.zeros(2), cache={2: 2, 1: 1}))
    assert not tree_equal(a, Point(torch.zeros(2), label="other", cache={1: 1, 2: 2}))
    assert tree_equal(float("nan"), float("nan")) and not tree_equal(1, 1.0) and not tree_equal(1, True)


def test_unsupported_objects_are_refused(tmp_path):
    with pytest.raises(TypeError, match="cannot save a Point"):
        save_tree(tmp_path / "x.npz", Point(torch.zeros(1)), "test")  # not among the allowed types
    with pytest.raises(TypeError, match="bfloat16"):
        save_tree(tmp_path / "x.npz", torch.zeros(1, dtype=torch.bfloat16), "test")
    with pytest.raises(TypeError, match="object"):
        save_tree(tmp_path / "x.npz", np.array([object()]), "test")
    with pytest.raises(TypeError, match="set"):
        save_tree(tmp_path / "x.npz", {1, 2}, "test")
    assert not (tmp_path / "x.npz").exists()


def test_a_newer_format_version_is_refused(tmp_path):
    import json

    path = tmp_path / "v.npz"
    manifest = json.dumps({"format": "ignota", "version": 99, "kind": "test", "root": 1}).encode()
    np.savez(path, __manifest__=np.frombuffer(manifest, dtype=np.uint8))
    with pytest.raises(ValueError, match="format version 99"):
        load_tree(path, "test")
