"""AlphaVectors: evaluation, pruning against brute force and the LP, and pomdp-solve's .alpha files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ignota.policies.alpha_vectors import (
    AlphaVectors,
    _ascent_beliefs,
    _lark_prune,
    find_witness,
    pair_dominated,
    pointwise_dominated,
    prune,
    read_alpha,
    write_alpha,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def _simplex_grid(s: int, n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(7)
    e = -torch.log(torch.rand(n, s, generator=g))
    return torch.cat([torch.eye(s), e / e.sum(1, keepdim=True)])


def test_values_best_action(generator):
    v = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.4, 0.4]])
    alpha = AlphaVectors(v, torch.tensor([2, 0, 1]))
    b = torch.tensor([[1.0, 0.0], [0.5, 0.5], [0.2, 0.8]])
    assert torch.allclose(alpha.values(b), torch.tensor([1.0, 0.5, 0.8]))
    assert alpha.best(b).tolist() == [0, 0, 1]
    assert alpha.action(torch.tensor([0.1, 0.9])) == 0
    assert alpha.values(torch.tensor([0.5, 0.5])).shape == ()
    with pytest.raises(ValueError, match="shape"):
        alpha.values(torch.ones(3))
    with pytest.raises(ValueError, match="actions"):
        AlphaVectors(v, torch.tensor([0, 1]))


@pytest.mark.parametrize("states", [2, 3, 5])
def test_prune_keeps_the_surface_and_only_useful_vectors(states):
    g = torch.Generator().manual_seed(states)
    v = torch.rand(40, states, generator=g)
    keep = prune(v)
    grid = _simplex_grid(states, 4000)
    # same upper surface (brute force on many beliefs)
    assert torch.allclose((grid @ v.T).max(1).values, (grid @ v[keep].T).max(1).values, atol=1e-9)
    # every kept vector is strictly best somewhere (the LP finds a witness against the others)
    vn = v.numpy()
    for i in keep.tolist():
        others = np.delete(vn[keep.numpy()], keep.tolist().index(i), axis=0)
        assert find_witness(vn[i], others) is not None
    # every dropped vector has no witness against the full set minus itself
    for i in set(range(40)) - set(keep.tolist()):
        assert find_witness(vn[i], vn[keep.numpy()]) is None



def _lp_only_prune(v: torch.Tensor, tolerance: float = 1e-9) -> set:
    """The reference: exact duplicates and pointwise-dominated rows dropped, then a vector kept
    iff the witness LP finds it beating every other remaining row by more than ``tolerance``."""
    rest = torch.nonzero(~pointwise_dominated(v, tolerance=0.0)).squeeze(1).tolist()
    vn = v.numpy()
    kept = [i for i in rest if find_witness(vn[i], vn[[j for j in rest if j != i]], tolerance) is not None]
    return {tuple(r) for r in vn[kept].tolist()}


def _line_set(g: torch.Generator, k: int, states: int, ties: bool) -> torch.Tensor:
    """Random vectors with (optionally) values on a coarse grid (ties, concurrent lines, shared
    corners), exact duplicates and vectors shifted below others."""
    v = torch.randn(k, states, generator=g)
    if ties:
        v = torch.round(v * 4) / 4
    return torch.cat([v, v[: k // 2], v[:3] - 0.1, v[3:5] - torch.tensor([0.0] * (states - 1) + [0.5])])


@pytest.mark.parametrize("ties", [False, True])
def test_two_state_envelope_equals_lp_prune(ties):
    g = torch.Generator().manual_seed(11 + ties)
    grid = _simplex_grid(2, 2000)
    for trial in range(40):
        v = _line_set(g, int(torch.randint(5, 120, (1,), generator=g)), 2, ties)
        keep, witnesses = prune(v, return_witnesses=True)  # two states: the sorted sweep
        assert {tuple(r) for r in v[keep].tolist()} == _lp_only_prune(v), trial
        assert len(keep) == len({tuple(r) for r in v[keep].tolist()})  # no duplicate kept
        assert torch.allclose((grid @ v.T).max(1).values, (grid @ v[keep].T).max(1).values, atol=1e-12)
        # each kept vector beats all the others at its witness belief
        vals = witnesses @ v[keep].T
        own = vals.diagonal().clone()
        vals.fill_diagonal_(-float("inf"))
        assert bool((own > vals.max(1).values + 1e-9).all()) or len(keep) == 1
        # the same set as the general Lark filter with witness LPs
        lark = _lark_prune(v, 1e-9, None, False)
        assert {tuple(r) for r in v[lark].tolist()} == {tuple(r) for r in v[keep].tolist()}


def test_two_state_envelope_large_sets_and_degenerate_inputs():
    g = torch.Generator().manual_seed(5)
    v = torch.randn(5000, 2, generator=g)  # the qhull pre-filter path
    keep = prune(v)
    assert {tuple(r) for r in v[keep].tolist()} == {tuple(r) for r in v[_lark_prune(v, 1e-9, None, False)].tolist()}
    same = torch.ones(50, 2)  # all equal: one survives, the first
    assert prune(same).tolist() == [0]
    parallel = torch.stack([torch.linspace(0, 1, 60), torch.linspace(0, 1, 60) + 1.0], 1)  # collinear duals
    assert prune(parallel).tolist() == [59]
    # three lines through one point: the middle one only touches the envelope and is dropped
    fan = torch.tensor([[0.0, 2.0], [1.0, 1.0], [2.0, 0.0]])
    assert prune(fan).tolist() == [0, 2]
    # a line better than the rest by less than the tolerance is dropped
    close = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.5 + 5e-10, 0.5 + 5e-10]])
    assert prune(close).tolist() == [0, 1]


@pytest.mark.parametrize("states", [3, 4])
@pytest.mark.parametrize("ties", [False, True])
def test_lark_filters_keep_exactly_the_lp_prune_set(states, ties):
    g = torch.Generator().manual_seed(20 * states + ties)
    for trial in range(6):
        v = _line_set(g, 30, states, ties)
        keep = prune(v)
        assert {tuple(r) for r in v[keep].tolist()} == _lp_only_prune(v), trial



def test_ascent_beliefs_are_true_witnesses():
    g = torch.Generator().manual_seed(9)
    others = torch.rand(12, 5, generator=g)
    cand = torch.rand(40, 5, generator=g) * 0.9 + 0.05
    points = _simplex_grid(5, 50)
    found = _ascent_beliefs(cand, others, points)
    assert found.shape[0] > 0
    assert torch.allclose(found.sum(1), torch.ones(found.shape[0])) and bool((found >= 0).all())
    # each belief returned is one where some candidate beats every row of others
    assert bool(((found @ cand.T).max(1).values > (found @ others.T).max(1).values).all())


def test_lark_filters_on_a_value_function_like_set():
    """Many useful vectors with small regions (where the sample points miss most of them)."""
    g = torch.Generator().manual_seed(31)
    b = _simplex_grid(4, 60)[4:]
    v = torch.cat([b * 2.0 - (b * b).sum(1, keepdim=True), torch.rand(30, 4, generator=g) * 0.3])  # tangents of |b|^2
    keep = prune(v)
    assert {tuple(r) for r in v[keep].tolist()} == _lp_only_prune(v)


def test_pointwise_and_pair_dominance():
    v = torch.tensor([[1.0, 1.0], [1.0, 1.0], [0.5, 0.9], [2.0, 0.0], [0.0, 2.0]])
    assert pointwise_dominated(v).tolist() == [False, True, True, False, False]
    # (0.9, 0.9) lies below the mixture of (2, 0) and (0, 2); (1.1, 1.1) does not
    others = torch.tensor([[2.0, 0.0], [0.0, 2.0]])
    assert pair_dominated(torch.tensor([[0.9, 0.9], [1.1, 1.1]]), others).tolist() == [True, False]


def test_pair_dominance_is_exact_for_two_states():
    g = torch.Generator().manual_seed(3)
    cand = torch.rand(200, 2, generator=g)
    others = torch.rand(6, 2, generator=g) + 0.2
    by_pairs = pair_dominated(cand, others, tolerance=0.0)
    by_lp = torch.tensor([find_witness(c.numpy(), others.numpy(), tolerance=1e-12) is None for c in cand])
    assert torch.equal(by_pairs, by_lp)


def test_read_shared_alpha_files(pomdp_dir):
    a1 = read_alpha(pomdp_dir / "ejs1.initial.alpha")
    assert a1.vectors.tolist() == [[2.0, 1.0, 0.0]] and a1.actions.tolist() == [0]
    a4 = read_alpha(pomdp_dir / "ejs4.initial.alpha", num_states=3)
    assert a4.vectors.tolist() == [[0.0, -3.5, 0.0]] and a4.actions.tolist() == [0]


def test_write_read_round_trip(tmp_path, generator):
    alpha = AlphaVectors(torch.randn(5, 4, generator=generator), torch.tensor([0, 3, 1, 1, 2]))
    path = tmp_path / "out.alpha"
    write_alpha(alpha, path)
    back = read_alpha(path)
    assert torch.equal(back.vectors, alpha.vectors) and torch.equal(back.actions, alpha.actions)
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize(
    "text, where, what",
    [
        ("0\n1.0 2.0\n\nx\n1 2\n", ":4:", "integer action"),
        ("0\n1.0 2.0\n\n1\n1.0 2.0 3.0\n", ":5:", "expected 2"),
        ("0\n1.0 abc\n", ":2:", "expected a number"),
        ("0 1\n1.0 2.0\n", ":1:", "action line"),
        ("0\n1.0 2.0\n1\n", ":3:", "incomplete"),
        ("\n\n", "", "no alpha vectors"),
    ],
)
def test_read_errors_name_file_and_line(tmp_path, text, where, what):
    path = tmp_path / "bad.alpha"
    path.write_text(text)
    with pytest.raises(ValueError, match=what) as err:
        read_alpha(path)
    assert str(path) + where in str(err.value)
