"""The POMDPX reader: SARSOP's Tiger.pomdpx equals tiger.95.POMDP, a factored file equals its
product built by hand, hostile XML is refused before parsing, sizes are checked before
allocating; and the two .POMDP-reader forms of issue 14 (``start:`` with a list of states, a
suggestion for an unknown preamble word)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ignota.models.limits import MemoryLimitError
from ignota.models.pomdp_file import POMDPParseError, parse_pomdp, read_pomdp
from ignota.models.pomdpx import POMDPXError, parse_pomdpx, read_pomdpx
from ignota.models.sources import load_source


def test_tiger_pomdpx_equals_the_cassandra_file(pomdp_dir):
    x = read_pomdpx(pomdp_dir / "Tiger.pomdpx")
    c = read_pomdp(pomdp_dir / "tiger.95.POMDP")
    assert (x.num_states, x.num_actions, x.num_observations, x.discount) == (2, 3, 2, 0.95)
    assert x.state_names == ("tiger-left", "tiger-right") and x.action_names == c.action_names
    for name in ("transition", "observation", "initial_belief", "expected_reward"):
        torch.testing.assert_close(getattr(x, name), getattr(c, name), atol=1e-12, rtol=0)
    assert load_source(str(pomdp_dir / "Tiger.pomdpx")).num_states == 2


FACTORED = """<?xml version="1.0"?>
<pomdpx version="1.0">
<Discount>0.9</Discount>
<Variable>
  <StateVar vnamePrev="p0" vnameCurr="p1"><ValueEnum>l m r</ValueEnum></StateVar>
  <StateVar vnamePrev="k0" vnameCurr="k1"><NumValues>2</NumValues></StateVar>
  <ObsVar vname="o"><ValueEnum>near far</ValueEnum></ObsVar>
  <ActionVar vname="a"><ValueEnum>stay go check</ValueEnum></ActionVar>
  <RewardVar vname="r"/>
  <RewardVar vname="cost"/>
</Variable>
<InitialStateBelief>
  <CondProb><Var>p0</Var><Parent>null</Parent><Parameter type="TBL">
    <Entry><Instance>-</Instance><ProbTable>0.2 0.3 0.5</ProbTable></Entry></Parameter></CondProb>
  <CondProb><Var>k0</Var><Parent>null</Parent><Parameter type="TBL">
    <Entry><Instance>-</Instance><ProbTable>uniform</ProbTable></Entry></Parameter></CondProb>
</InitialStateBelief>
<StateTransitionFunction>
  <CondProb><Var>p1</Var><Parent>a p0</Parent><Parameter type="TBL">
    <Entry><Instance>* - -</Instance><ProbTable>identity</ProbTable></Entry>
    <Entry><Instance>go l -</Instance><ProbTable>0.1 0.9 0</ProbTable></Entry>
    <Entry><Instance>go m -</Instance><ProbTable>0 0.2 0.8</ProbTable></Entry>
    <Entry><Instance>go r *</Instance><ProbTable>0.5</ProbTable></Entry>
    <Entry><Instance>go r m</Instance><ProbTable>0</ProbTable></Entry>
  </Parameter></CondProb>
  <CondProb><Var>k1</Var><Parent>k0</Parent><Parameter type="TBL">
    <Entry><Instance>- -</Instance><ProbTable>0.7 0.3 0.4 0.6</ProbTable></Entry></Parameter></CondProb>
</StateTransitionFunction>
<ObsFunction>
  <CondProb><Var>o</Var><Parent>a p1 k1</Parent><Parameter type="TBL">
    <Entry><Instance>* * * -</Instance><ProbTable>0.5 0.5</ProbTable></Entry>
    <Entry><Instance>check - s1 -</Instance><ProbTable>0.9 0.1 0.6 0.4 0.2 0.8</ProbTable></Entry>
  </Parameter></CondProb>
</ObsFunction>
<RewardFunction>
  <Func><Var>r</Var><Parent>a p0 k0</Parent><Parameter type="TBL">
    <Entry><Instance>* * *</Instance><ValueTable>-1</ValueTable></Entry>
    <Entry><Instance>stay r s1</Instance><ValueTable>10</ValueTable></Entry></Parameter></Func>
  <Func><Var>cost</Var><Parent>a p1</Parent><Parameter type="TBL">
    <Entry><Instance>go -</Instance><ValueTable>-0.5 -1 -2</ValueTable></Entry></Parameter></Func>
</RewardFunction>
</pomdpx>
"""


def test_factored_file_equals_its_product_by_hand():
    m = parse_pomdpx(FACTORED)
    assert (m.num_states, m.num_actions, m.num_observations, m.discount) == (6, 3, 2, 0.9)
    assert m.state_names[:3] == ("l_s0", "l_s1", "m_s0")  # the first variable varies slowest
    tp = np.stack([np.eye(3)] * 3)
    tp[1] = [[0.1, 0.9, 0], [0, 0.2, 0.8], [0.5, 0, 0.5]]  # later entries override earlier ones
    tk = np.array([[0.7, 0.3], [0.4, 0.6]])
    t = np.einsum("aij,kl->aikjl", tp, tk).reshape(3, 6, 6)
    torch.testing.assert_close(m.transition, torch.tensor(t), atol=1e-12, rtol=0)
    z = np.full((3, 3, 2, 2), 0.5)
    z[2, :, 1] = [[0.9, 0.1], [0.6, 0.4], [0.2, 0.8]]
    torch.testing.assert_close(m.observation, torch.tensor(z.reshape(3, 6, 2)), atol=1e-12, rtol=0)
    torch.testing.assert_close(m.initial_belief, torch.tensor(np.kron([0.2, 0.3, 0.5], [0.5, 0.5])))
    # R(a, s, s') = r(a, p0, k0) + cost(a, p1), and the expected reward sums over s'
    r = np.full((3, 3, 2), -1.0)
    r[0, 2, 1] = 10.0
    cost = np.zeros((3, 3))
    cost[1] = [-0.5, -1, -2]
    expected = r.reshape(3, 6) + np.einsum("ast,at->as", t, np.repeat(cost, 2, axis=1))
    torch.testing.assert_close(m.expected_reward, torch.tensor(expected), atol=1e-12, rtol=0)


@pytest.mark.parametrize("text, message", [
    ('<?xml version="1.0"?><!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol2 "&lol;&lol;">]>'
     "<pomdpx>&lol2;</pomdpx>", "DOCTYPE and ENTITY declarations are refused"),
    ('<!ENTITY x SYSTEM "file:///etc/passwd"><pomdpx/>', "refused"),
    ("<pomdpx><Discount>0.9</Discount>", "not well-formed XML"),
    ("<pomdp/>", "expected <pomdpx>"),
    (FACTORED.replace("<Instance>go l -</Instance>", "<Instance>go left -</Instance>"), "'left' is not a value of 'p0'"),
    (FACTORED.replace("0.1 0.9 0</ProbTable>", "0.1 0.9</ProbTable>"), "has 2 numbers, expected 3"),
    (FACTORED.replace("<Parent>k0</Parent>", "<Parent>k9</Parent>"), "unknown variable 'k9'"),
    (FACTORED.replace("<Discount>0.9</Discount>", "<Discount>1.5</Discount>"), "must lie in [0, 1]"),
    (FACTORED.replace("0.7 0.3 0.4 0.6", "0.7 0.2 0.4 0.6"), "sums to"),
    (FACTORED.replace("<NumValues>2</NumValues>", "<NumValues>100000000</NumValues>"), "NumValues"),
])
def test_bad_and_hostile_files_are_one_clear_error(text, message):
    with pytest.raises(POMDPXError) as info:
        parse_pomdpx(text, source="f.pomdpx")
    assert message in str(info.value) and "\n" not in str(info.value)


def test_sizes_are_checked_before_allocating():
    many = FACTORED.replace("<NumValues>2</NumValues>", "<NumValues>100000</NumValues>")
    with pytest.raises(MemoryLimitError, match="states=300000"):
        parse_pomdpx(many)


def _reachable(model):
    """States reachable from the support of b0 (breadth-first over T's non-zeros)."""
    pointer, columns, _ = model.transition_rows()
    n_s = model.num_states
    seen = set(torch.nonzero(model.initial_belief).flatten().tolist())
    frontier = list(seen)
    while frontier:
        nxt = []
        for s in frontier:
            for a in range(model.num_actions):
                r = a * n_s + s
                for t in columns[pointer[r]:pointer[r + 1]].tolist():
                    if t not in seen:
                        seen.add(t)
                        nxt.append(t)
        frontier = nxt
    return len(seen)


def test_rock_sample_reads_as_a_sparse_model(pomdp_dir):
    """12,800 product states: the dense transition would be 17 GB; the sparse product keeps
    its 166,400 non-zeros (one successor per state and action). All 12,800 are reachable;
    SARSOP's 12,545 = 49 * 256 + 1 counts the 256 exit states ``st_*`` as one."""
    m = read_pomdpx(pomdp_dir / "RockSample_7_8.pomdpx")
    assert (m.num_states, m.num_actions, m.num_observations) == (12800, 13, 2)
    assert m.is_sparse and m.transition.layout == torch.sparse_coo
    assert m.transition._nnz() == 13 * 12800
    assert m.reward.shape == (13, 12800, 1, 1)
    assert int((m.initial_belief > 0).sum()) == 256
    assert _reachable(m) == 12800


@pytest.mark.parametrize("text", ["tiger", "factored"])
def test_sparse_product_equals_the_dense_product(text, monkeypatch, pomdp_dir):
    """The sparse product (one child variable at a time over the non-zeros) against the dense
    product over the whole frame, on files forced through the sparse path."""
    import ignota.models.pomdp as pomdp_module
    import ignota.models.pomdpx as pomdpx_module

    data = (pomdp_dir / "Tiger.pomdpx").read_text() if text == "tiger" else FACTORED
    dense = parse_pomdpx(data)
    assert not dense.is_sparse
    monkeypatch.setattr(pomdpx_module, "SPARSE_MIN_ENTRIES", 0)
    monkeypatch.setattr(pomdp_module, "SPARSE_MIN_ENTRIES", 0)
    monkeypatch.setattr(pomdp_module, "SPARSE_MAX_DENSITY", 1.0)
    sparse = parse_pomdpx(data)
    assert sparse.is_sparse
    torch.testing.assert_close(sparse.transition.to_dense(), dense.transition)
    torch.testing.assert_close(sparse.to_dense().observation, dense.observation)
    torch.testing.assert_close(sparse.expected_reward, dense.expected_reward)



def test_num_values_names_follow_sarsop_per_variable_kind():
    """``<NumValues>n</NumValues>`` names the values s0.. for a state variable, a0.. for the action
    variable and o0.. for an observation variable, as SARSOP does (its Hallway.pomdpx writes
    ``<Instance>a0 s0 s0</Instance>``); the file reads the same as with the names spelled out."""
    counted = FACTORED.replace("<ValueEnum>near far</ValueEnum>", "<NumValues>2</NumValues>")
    counted = counted.replace("<ValueEnum>stay go check</ValueEnum>", "<NumValues>3</NumValues>")
    for name, number in (("stay", "a0"), ("go", "a1"), ("check", "a2")):
        counted = counted.replace(f"<Instance>{name} ", f"<Instance>{number} ")
    assert "a2 - s1 -" in counted
    m, named = parse_pomdpx(counted), parse_pomdpx(FACTORED)
    assert m.action_names == ("a0", "a1", "a2") and m.observation_names == ("o0", "o1")
    for field in ("transition", "observation", "initial_belief", "expected_reward"):
        torch.testing.assert_close(getattr(m, field), getattr(named, field), atol=0, rtol=0)


WIDE = """<?xml version="1.0"?>
<pomdpx version="1.0">
<Discount>0.9</Discount>
<Variable>
  <StateVar vnamePrev="p0" vnameCurr="p1"><NumValues>300</NumValues></StateVar>
  <StateVar vnamePrev="k0" vnameCurr="k1"><NumValues>300</NumValues></StateVar>
  <ObsVar vname="o"><NumValues>2</NumValues></ObsVar>
  <ActionVar vname="a"><NumValues>1</NumValues></ActionVar>
  <RewardVar vname="r"/>
</Variable>
<InitialStateBelief>
  <CondProb><Var>p0</Var><Parent>null</Parent><Parameter type="TBL">
    <Entry><Instance>-</Instance><ProbTable>uniform</ProbTable></Entry></Parameter></CondProb>
  <CondProb><Var>k0</Var><Parent>null</Parent><Parameter type="TBL">
    <Entry><Instance>-</Instance><ProbTable>uniform</ProbTable></Entry></Parameter></CondProb>
</InitialStateBelief>
<StateTransitionFunction>
  <CondProb><Var>p1</Var><Parent>a p0</Parent><Parameter type="TBL">
    <Entry><Instance>* - -</Instance><ProbTable>identity</ProbTable></Entry>
    <Entry><Instance>a0 s7 -</Instance><ProbTable>uniform</ProbTable></Entry></Parameter></CondProb>
  <CondProb><Var>k1</Var><Parent>k0</Parent><Parameter type="TBL">
    <Entry><Instance>- -</Instance><ProbTable>identity</ProbTable></Entry>
    <Entry><Instance>s3 s4</Instance><ProbTable>0.5</ProbTable></Entry>
    <Entry><Instance>s3 s3</Instance><ProbTable>0.5</ProbTable></Entry></Parameter></CondProb>
</StateTransitionFunction>
<ObsFunction>
  <CondProb><Var>o</Var><Parent>a p1</Parent><Parameter type="TBL">
    <Entry><Instance>* * -</Instance><ProbTable>0.5 0.5</ProbTable></Entry></Parameter></CondProb>
</ObsFunction>
<RewardFunction>
  <Func><Var>r</Var><Parent>a p0</Parent><Parameter type="TBL">
    <Entry><Instance>* s1</Instance><ValueTable>1</ValueTable></Entry></Parameter></Func>
</RewardFunction>
</pomdpx>
"""


def test_sparse_product_allocates_only_the_entries_that_come_out():
    """90,000 product states, nearly deterministic: each child variable's step allocates its
    non-zeros, not an (entries, values) block (that block was 0.6 GB here, and 11 GiB on SARSOP's
    RockSample_11_11.pomdpx, refused); the entries are the product of the two tables'."""
    from ignota.models.limits import memory_limit

    with memory_limit("60M"):
        m = parse_pomdpx(WIDE)
    assert m.num_states == 90000 and m.is_sparse
    t = m.transition.coalesce()
    assert t._nnz() == (299 + 300) * (299 + 2)  # successors of p times successors of k, summed
    index, values = t.indices(), t.values()

    def p(s, s2):  # T(s' | s) from the two tables, s = p * 300 + k
        tp = 1 / 300 if s // 300 == 7 else float(s // 300 == s2 // 300)
        k, k2 = s % 300, s2 % 300
        tk = 0.5 * (k2 in (3, 4)) if k == 3 else float(k == k2)
        return tp * tk

    rng = np.random.default_rng(0)
    for j in rng.choice(t._nnz(), 200, replace=False).tolist() + [0, t._nnz() - 1]:
        s, s2 = int(index[1, j]), int(index[2, j])
        assert float(values[j]) == pytest.approx(p(s, s2), abs=1e-12)
    row = index[1] == 7 * 300 + 3  # the one row that both tables spread
    assert sorted(index[2, row].tolist()) == sorted(q * 300 + c for q in range(300) for c in (3, 4))
    torch.testing.assert_close(torch.sparse.sum(t, dim=2).to_dense(), torch.ones(1, 90000, dtype=t.dtype))

# --------------------------------------------------------------------------- .POMDP forms
PREAMBLE = "discount: 0.9\nvalues: reward\nstates: a b c\nactions: x\nobservations: o\n"
BODY = "T: x identity\nO: x : * : o 1\nR: x : * : * : * 1\n"


def test_start_with_a_list_of_state_names_is_uniform_over_them():
    m = parse_pomdp(PREAMBLE + "start: a c\n" + BODY)
    torch.testing.assert_close(m.initial_belief, torch.tensor([0.5, 0.0, 0.5]))
    one = parse_pomdp(PREAMBLE + "start: b\n" + BODY)
    torch.testing.assert_close(one.initial_belief, torch.tensor([0.0, 1.0, 0.0]))


@pytest.mark.parametrize("word, hint", [("strat:", "did you mean start:?"), ("discont:", "did you mean discount:?"),
                                        ("observation:", "did you mean observations:?")])
def test_unknown_preamble_word_suggests_the_nearest_form(word, hint):
    with pytest.raises(POMDPParseError, match=hint.replace("?", r"\?")):
        parse_pomdp(PREAMBLE + f"{word} b\n" + BODY)
