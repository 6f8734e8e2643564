"""SARSOP's .policy files: a file written by hand in the format APPL writes
(AlphaPlanePoolSet::writeToFile, AlphaPlane::write / writeSparse) is read as alpha vectors;
ignota's vectors written and read back are bit for bit the same; a policy read back is evaluated
in ignota within the bounds its solver reported; malformed and hostile files are refused."""

from __future__ import annotations

import pytest
import torch

from ignota.models.pomdp import TabularPOMDP
from ignota.models.worlds import make_world
from ignota.policies.alpha_vectors import AlphaVectors
from ignota.policies.hsvi import hsvi
from ignota.policies.sarsop_policy import (format_policy, policy_value, read_policy, read_sarsop_policy, simulated_value,
                                           write_policy)

# As pomdpsol 0.96 writes Tiger's policy (numbers with 6 significant digits, a space after each,
# one vector per line), plus one sparse vector as AlphaPlane::writeSparse writes it.
TIGER_POLICY = """<?xml version="1.0" encoding="ISO-8859-1"?>
<Policy version="0.1" type="value" model="tiger" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="policyx.xsd">
<AlphaVector vectorLength="2" numObsValue="1" numVectors="5">
<Vector action="0" obsValue="0">24.6954 3.01448 </Vector>
<Vector action="2" obsValue="0">28.4025 -81.5975 </Vector>
<Vector action="1" obsValue="0">-81.5975 28.4025 </Vector>
<Vector action="0" obsValue="0">3.0145 24.6954 </Vector>
<SparseVector action="0" obsValue="0"><Entry>1 19.3711</Entry></SparseVector>
</AlphaVector> </Policy>
"""


def test_a_hand_written_file_is_read(tmp_path):
    path = tmp_path / "tiger.policy"
    path.write_text(TIGER_POLICY, encoding="latin-1")
    policy = read_sarsop_policy(path)
    assert policy.model == "tiger" and policy.num_observed_values == 1
    assert policy.actions.tolist() == [0, 2, 1, 0, 0] and policy.observed_values.tolist() == [0] * 5
    assert policy.vectors.tolist() == [[24.6954, 3.01448], [28.4025, -81.5975], [-81.5975, 28.4025],
                                       [3.0145, 24.6954], [0.0, 19.3711]]
    tiger = make_world("tiger")
    alpha = read_policy(path, tiger)
    assert float(alpha.values(torch.tensor([0.5, 0.5]))) == pytest.approx((24.6954 + 3.01448) / 2)
    assert alpha.action(torch.tensor([0.5, 0.5])) == 0 and alpha.action(torch.tensor([0.02, 0.98])) == 1


def test_written_vectors_read_back_exactly(tmp_path):
    g = torch.Generator().manual_seed(0)
    alpha = AlphaVectors(torch.randn(7, 4, generator=g, dtype=torch.float64) * 1e3, torch.tensor([0, 1, 2, 0, 1, 2, 0]))
    back = read_policy(write_policy(alpha, tmp_path / "x.policy", model="a <random> & \"model\""))
    assert torch.equal(back.vectors, alpha.vectors) and torch.equal(back.actions, alpha.actions)
    assert read_sarsop_policy(tmp_path / "x.policy").model == 'a <random> & "model"'


def test_a_policy_read_back_is_evaluated_within_the_solvers_bounds(tmp_path):
    tiger = make_world("tiger").to(dtype=torch.float64)
    result = hsvi(tiger, gap=0.5, time_limit=20)
    alpha = read_policy(write_policy(result.alpha, tmp_path / "tiger.policy"), tiger)
    b0 = tiger.initial_belief
    assert float(alpha.values(b0)) == pytest.approx(result.lower, abs=1e-9)
    H = 70
    mean, se = simulated_value(tiger, alpha, 100, torch.Generator().manual_seed(1), max_steps=H)
    # the return after step H lies in discount^H [min over the vectors, max R / (1 - discount)]
    tail_low = tiger.discount ** H * min(0.0, float(alpha.vectors.min()))
    tail_high = tiger.discount ** H * float(tiger.reward.max()) / (1 - tiger.discount)
    assert result.lower - 4 * se - tail_high <= mean <= result.upper + 4 * se - tail_low, (mean, se, result.lower,
                                                                                          result.upper)


def test_several_observed_values_are_kept_apart(tmp_path):
    text = TIGER_POLICY.replace('numObsValue="1"', 'numObsValue="2"').replace(
        '<Vector action="1" obsValue="0">', '<Vector action="1" obsValue="1">')
    (tmp_path / "m.policy").write_text(text)
    policy = read_sarsop_policy(tmp_path / "m.policy")
    assert policy.alpha_vectors(1).actions.tolist() == [1] and len(policy.alpha_vectors(0)) == 4
    with pytest.raises(ValueError, match="numObsValue=2"):
        read_policy(tmp_path / "m.policy")


BAD = {
    "short vector": ('<Vector action="0" obsValue="0">24.6954 3.01448 </Vector>',
                     '<Vector action="0" obsValue="0">24.6954 </Vector>', "1 numbers, vectorLength=2"),
    "count": ('numVectors="5"', 'numVectors="6"', "numVectors=6, but the file holds 5"),
    "index": ("<Entry>1 19.3711</Entry>", "<Entry>2 19.3711</Entry>", "index 2 outside 0..1"),
    "obs value": ('<Vector action="2" obsValue="0">', '<Vector action="2" obsValue="1">', "obsValue=1, but numObsValue=1"),
    "no action": ('<Vector action="2" obsValue="0">', '<Vector obsValue="0">', "has no action attribute"),
    "nan": ("28.4025 -81.5975", "28.4025 nan", "non-finite"),
    "not a number": ("28.4025 -81.5975", "28.4025 x", "could not convert"),
    "root": ("<Policy ", "<Politic ", None),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_malformed_files_are_refused_naming_the_problem(tmp_path, case):
    old, new, message = BAD[case]
    assert old in TIGER_POLICY
    text = TIGER_POLICY.replace(old, new)
    if case == "root":
        text = text.replace("</Policy>", "</Politic>")
        message = "root element is <Politic>"
    (tmp_path / "bad.policy").write_text(text)
    with pytest.raises(ValueError, match=message):
        read_sarsop_policy(tmp_path / "bad.policy")


def test_entities_and_doctypes_are_refused_before_expansion(tmp_path):
    laughs = ('<?xml version="1.0"?>\n<!DOCTYPE Policy [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;">]>\n'
              '<Policy type="value"><AlphaVector vectorLength="1"><Vector action="0" obsValue="0">&b;</Vector>'
              '</AlphaVector></Policy>')
    (tmp_path / "laughs.policy").write_text(laughs)
    with pytest.raises(ValueError, match="document type or entity declaration"):
        read_sarsop_policy(tmp_path / "laughs.policy")
    (tmp_path / "utf16.policy").write_bytes(laughs.replace('version="1.0"', 'version="1.0" encoding="UTF-16"')
                                            .encode("utf-16"))
    with pytest.raises(ValueError, match="document type or entity declaration"):
        read_sarsop_policy(tmp_path / "utf16.policy")


def test_sizes_are_checked(tmp_path):
    path = tmp_path / "tiger.policy"
    path.write_text(TIGER_POLICY)
    with pytest.raises(ValueError, match="more than max_bytes=100"):
        read_sarsop_policy(path, max_bytes=100)
    with pytest.raises(ValueError, match="vectors of length 2, but 'load-unload' has 10 states"):
        read_policy(path, make_world("load-unload"))
    with pytest.raises(ValueError, match="action 2 in the policy"):
        read_policy(path, make_world("tiger").__class__(**_two_actions()))


def _two_actions() -> dict:
    tiger = make_world("tiger")
    return dict(transition=tiger.transition[:2], observation=tiger.observation[:2], reward=tiger.reward[:2],
                initial_belief=tiger.initial_belief, discount=tiger.discount)


def test_the_older_text_format_is_refused_with_a_hint(tmp_path):
    (tmp_path / "old.policy").write_text('# This file is a POMDP policy\n{\n  policyType => "MaxPlanesLowerBound",\n}\n')
    with pytest.raises(ValueError, match="older text policy format"):
        read_sarsop_policy(tmp_path / "old.policy")


def test_format_matches_what_sarsop_reads():
    """The writer's layout is APPL's: XML declaration, <Policy type="value">, one <AlphaVector> with
    vectorLength, numObsValue and numVectors, one <Vector action obsValue> per line."""
    text = format_policy(AlphaVectors(torch.tensor([[1.0, -2.5]]), torch.tensor([1])), model="m")
    lines = text.splitlines()
    assert lines[0] == '<?xml version="1.0" encoding="ISO-8859-1"?>'
    assert lines[1].startswith('<Policy version="0.1" type="value" model="m"')
    assert lines[2] == '<AlphaVector vectorLength="2" numObsValue="1" numVectors="1">'
    assert lines[3] == '<Vector action="1" obsValue="0">1.0 -2.5 </Vector>'
    assert lines[4] == "</AlphaVector> </Policy>"


# What pomdpsol (SARSOP 0.96, built from AdaCompNUS/sarsop) wrote for ignota's Tiger written as
# POMDPX (models/pomdpx_write.py), `pomdpsol tiger.pomdpx --precision 0.01`; it reported the
# bounds [19.3687, 19.3782] on V*(b0).
POMDPSOL_TIGER = """<?xml version="1.0" encoding="ISO-8859-1"?>
<Policy version="0.1" type="value" model="tiger.pomdpx" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="policyx.xsd">
<AlphaVector vectorLength="2" numObsValue="1" numVectors="5">
<Vector action="1" obsValue="0">-81.6003 28.3997 </Vector>
<Vector action="0" obsValue="0">3.01174 24.6927 </Vector>
<Vector action="2" obsValue="0">28.3999 -81.6001 </Vector>
<Vector action="0" obsValue="0">24.6929 3.01211 </Vector>
<Vector action="0" obsValue="0">19.3687 19.3686 </Vector>
</AlphaVector> </Policy>
"""
POMDPSOL_TIGER_BOUNDS = (19.3687, 19.3782)


def test_a_pomdpsol_policy_is_evaluated_within_its_reported_bounds(tmp_path):
    tiger = make_world("tiger").to(dtype=torch.float64)
    (tmp_path / "out.policy").write_text(POMDPSOL_TIGER)
    alpha = read_policy(tmp_path / "out.policy", tiger)
    low, high = POMDPSOL_TIGER_BOUNDS
    assert float(alpha.values(tiger.initial_belief)) == pytest.approx(low, abs=1e-4)  # its lower bound, 6 digits
    horizon = 300
    tail = tiger.discount ** horizon * 100 / (1 - tiger.discount)  # |V| <= max |R| / (1 - discount)
    value = policy_value(tiger, alpha, horizon)
    assert low - 1e-4 - tail <= value <= high + tail, value


def _brute_force(pomdp, alpha, horizon):
    """The same expectation without merging beliefs: every observation sequence."""
    T, Z, R = pomdp.transition, pomdp.observation, pomdp.expected_reward
    live = (~pomdp.terminal).to(torch.float64)

    def v(b, k):
        if k == 0:
            return 0.0
        a = alpha.action(b)
        out = float(b @ R[a])
        joint = ((b @ T[a]) * live)[:, None] * Z[a]
        for o in range(joint.shape[1]):
            p = float(joint[:, o].sum())
            if p > 0:
                out += pomdp.discount * p * v(joint[:, o] / p, k - 1)
        return out

    first = pomdp.initial_belief[:, None] * pomdp.initial_observation
    return sum(float(first[:, o].sum()) * v(first[:, o] / first[:, o].sum(), horizon)
               for o in range(first.shape[1]) if first[:, o].sum() > 0)


def _random_terminal_world() -> TabularPOMDP:
    """Rewards and moves out of its terminal state, which ending the episode must ignore."""
    g = torch.Generator().manual_seed(8)
    T = torch.rand(2, 3, 3, generator=g, dtype=torch.float64)
    Z = torch.rand(2, 3, 2, generator=g, dtype=torch.float64)
    return TabularPOMDP(T / T.sum(-1, keepdim=True), Z / Z.sum(-1, keepdim=True),
                        torch.randn(2, 3, 1, 1, generator=g, dtype=torch.float64) + 1.0,
                        torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64), 0.9,
                        terminal=torch.tensor([False, True, False]))


@pytest.mark.parametrize("world, horizon", [("tiger", 6), ("grid-4x3", 4), ("random-terminal", 5)])
def test_policy_value_is_the_expectation_over_the_observation_tree(world, horizon):
    """Against enumeration; grid-4x3 has terminal states and an informative first observation."""
    pomdp = _random_terminal_world() if world == "random-terminal" else make_world(world).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    alpha = AlphaVectors(torch.randn(6, pomdp.num_states, generator=g, dtype=torch.float64),
                         torch.arange(6) % pomdp.num_actions)
    assert policy_value(pomdp, alpha, horizon) == pytest.approx(_brute_force(pomdp, alpha, horizon), abs=1e-10)
    assert policy_value(pomdp, alpha, 0) == 0.0
    if world == "grid-4x3":  # many distinct beliefs
        with pytest.raises(ValueError, match="max_beliefs=3"):
            policy_value(pomdp, alpha, horizon, max_beliefs=3)
