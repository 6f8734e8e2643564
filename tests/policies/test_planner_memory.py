"""The planners' size guard (issue 11, item 3): the belief-state MDP's bytes are estimated from
the sizes (and the non-zeros, for a sparse model) before any ``(A, O, S, S)`` tensor exists, and
a model over the limit is refused with one line naming the sizes and the estimate."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from ignota.models import TabularPOMDP
from ignota.models.limits import (MemoryLimitError, belief_mdp_bytes, belief_mdp_nonzeros, check_planner_memory,
                                  memory_limit)
from ignota.policies.belief_mdp import BeliefMDP
from ignota.policies.exact_value_iteration import exact_value_iteration
from ignota.policies.hsvi import HSVI
from ignota.policies.lookahead import LookaheadPolicy

from ..cli._run import assert_user_error, ignota, in_process

HALLWAY = "/work/shared/data/pomdp/hallway.pomdp"


def sparse_pomdp(seed, s=7, a=3, o=4):
    """A random POMDP with about half of T's and O's entries zero (each row keeps at least one)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(a, s, s, generator=g) * (torch.rand(a, s, s, generator=g) < 0.4)
    t[:, torch.arange(s), torch.arange(s)] += 0.1
    z = torch.rand(a, s, o, generator=g) * (torch.rand(a, s, o, generator=g) < 0.5)
    z[..., 0] += 0.1
    r = torch.randn(a, s, generator=g)
    return TabularPOMDP.from_arrays(t / t.sum(-1, keepdim=True), z / z.sum(-1, keepdim=True), r, discount=0.9)


def test_dense_estimate_covers_what_belief_mdp_stores():
    p = sparse_pomdp(0, s=20, a=3, o=5)
    m = BeliefMDP.from_pomdp(p)
    stored = sum(t.untyped_storage().nbytes() for t in (m.reward, m.dynamics, m.live, m.live_transition,
                                                         m.successor_matrix, m.backup_matrix))
    estimate = belief_mdp_bytes(p.num_states, p.num_actions, p.num_observations, 8)
    assert estimate == check_planner_memory(p)
    # three stored layouts of A O S^2 plus one transient copy while they are built
    assert stored <= estimate <= 1.4 * stored, (stored, estimate)


@pytest.mark.parametrize("seed", range(3))
def test_non_zeros_counted_without_forming_the_product(seed):
    p = sparse_pomdp(seed)
    formed = torch.einsum("ast,ato->aost", p.transition, p.observation)
    expected = int((formed != 0).sum())
    assert 0 < expected < formed.numel()
    assert belief_mdp_nonzeros(p.transition, p.observation) == expected
    assert belief_mdp_nonzeros(p.transition.to_sparse(), p.observation.to_sparse()) == expected
    assert belief_mdp_nonzeros(p.transition.to_sparse(), p.observation) == expected


def _unallocated(s, a, o, sparse=False):
    """A stand-in with a POMDP's sizes and no tables (dense), or with one non-zero per row
    (sparse tensors of the full shape, holding only their entries)."""
    if not sparse:
        return SimpleNamespace(num_states=s, num_actions=a, num_observations=o, dtype=torch.float64,
                               discount=0.95, transition=torch.empty(0), observation=torch.empty(0))
    rows = torch.arange(s).repeat(a)
    acts = torch.arange(a).repeat_interleave(s)
    ones = torch.ones(a * s)
    t = torch.sparse_coo_tensor(torch.stack([acts, rows, (rows + 1) % s]), ones, (a, s, s), check_invariants=True)
    z = torch.sparse_coo_tensor(torch.stack([acts, rows, rows % o]), ones, (a, s, o), check_invariants=True)
    return SimpleNamespace(num_states=s, num_actions=a, num_observations=o, dtype=torch.float64,
                           discount=0.95, transition=t, observation=z)


@pytest.mark.parametrize("planner", [
    BeliefMDP.from_pomdp, HSVI, exact_value_iteration, lambda p: LookaheadPolicy(p, depth=1),
], ids=["belief_mdp", "hsvi", "exact", "lookahead"])
def test_large_counts_refused_before_anything_is_allocated(planner):
    fake = _unallocated(100_000, 10, 10)  # dense: 4 x (10, 10, 1e5, 1e5) float64 = 2.9e4 GiB
    with pytest.raises(MemoryLimitError) as info:
        planner(fake)
    message = str(info.value)
    assert "\n" not in message
    for part in ("100000 states, 10 actions, 10 observations", "(10, 10, 100000, 100000)", "needs about",
                 "TiB", "over the memory limit of 8 GiB", "--max-memory"):
        assert part in message, message


def test_sparse_models_are_estimated_by_their_non_zeros():
    s, a, o = 20_000, 5, 4
    dense = belief_mdp_bytes(s, a, o)
    assert dense > 2**37  # 253 GiB dense
    fake = _unallocated(s, a, o, sparse=True)
    assert belief_mdp_nonzeros(fake.transition, fake.observation) == a * s
    estimate = check_planner_memory(fake)  # not refused: about 18 MiB
    assert estimate == belief_mdp_bytes(s, a, o, nonzeros=a * s, transition_nonzeros=a * s) < 2**25
    with pytest.raises(MemoryLimitError, match=r"20000 states, 5 actions, 4 observations .*sparse: 100000 non-zeros"):
        check_planner_memory(fake, limit=2**20)
    with pytest.raises(MemoryLimitError, match="dense"):
        check_planner_memory(fake, sparse=False)


def test_sparse_estimate_covers_what_belief_mdp_stores():
    p = sparse_pomdp(2, s=40, a=3, o=5).to_sparse()
    m = BeliefMDP.from_pomdp(p)
    assert m.sparse and m.dynamics is None
    lt = m.live_transition
    stored = sum(t.untyped_storage().nbytes() for t in (m.reward, m.live, m.observation_factor,
                                                         lt.indices(), lt.values()))
    stored += sum(x.nbytes for name in ("forward", "block") for x in
                  (m._work[name].data, m._work[name].indices, m._work[name].indptr))
    estimate = check_planner_memory(p)
    assert estimate == belief_mdp_bytes(40, 3, 5, nonzeros=lt._nnz(), transition_nonzeros=lt._nnz())
    # what is kept, plus the temporaries of the build
    assert stored <= estimate <= 3 * stored, (stored, estimate)


def test_limit_is_the_command_lines(capsys):
    p = sparse_pomdp(1, s=30, a=3, o=4)
    need = belief_mdp_bytes(30, 3, 4)
    with memory_limit(need - 1):
        with pytest.raises(MemoryLimitError, match="30 states, 3 actions, 4 observations"):
            BeliefMDP.from_pomdp(p)
    with memory_limit(need):
        assert BeliefMDP.from_pomdp(p).num_states == 30


# --------------------------------------------------------------------------- the command line
def test_solve_with_a_small_max_memory_is_one_line_exit_2(capsys):
    args = (HALLWAY, "--max-memory", "1M", "--time-limit", "2", "--quiet")
    parts = ("60 states, 5 actions, 21 observations", "(5, 21, 60, 60)", "needs about 11.7 MiB",
             "over the memory limit of 1 MiB")
    # HSVI plans on the factored (sparse) form, about 0.3 MiB here: the same limit lets it run
    done = ignota("solve", *args, "--method", "hsvi", "--json")
    assert done.returncode == 0, done.stderr
    for method in ("exact", "value-iteration"):
        assert_user_error(in_process(capsys, "solve", *args, "--method", method), *parts)
