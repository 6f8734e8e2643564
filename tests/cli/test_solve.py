"""``ignota solve SOURCE --method value-iteration|exact|hsvi``: JSON contract, bounds against
the reference values, the .alpha output, and user errors."""

from __future__ import annotations

import json

import pytest

from ignota.policies.alpha_vectors import read_alpha

from ._run import assert_user_error, ignota, in_process

TIGER_95 = 19.371368  # ../shared/reference/values.md (pomdp-solve)


def _json(result):
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    return json.loads(lines[0])


def test_hsvi_json_and_alpha_out(tmp_path, pomdp_dir):
    out = tmp_path / "sub" / "tiger.alpha"
    summary = _json(ignota("solve", pomdp_dir / "tiger.95.POMDP", "--method", "hsvi", "--gap", "0.05",
                           "--time-limit", "60", "--json", "--out", out))
    for key in ("lower", "upper", "seconds", "converged"):
        assert key in summary
    assert summary["converged"] is True
    assert summary["lower"] <= TIGER_95 <= summary["upper"]
    assert summary["upper"] - summary["lower"] <= 0.05
    alpha = read_alpha(out, num_states=2)
    assert len(alpha) == summary["alpha_vectors"]
    assert float(alpha.values([0.5, 0.5])) == pytest.approx(summary["lower"], abs=1e-9)


def test_exact_finite_horizon_and_value_iteration_bounds():
    exact = _json(ignota("solve", "tiger", "--method", "exact", "--horizon", "5", "--json"))
    # [V_5, V_5 + pruning loss]: the loss of --tolerance 1e-9 is a few 1e-8
    assert exact["upper"] >= exact["lower"] == pytest.approx(2.763096, abs=1e-6)
    assert exact["upper"] - exact["lower"] < 1e-7
    assert exact["converged"] is True
    vi = _json(ignota("solve", "tiger", "--method", "value-iteration", "--json"))
    # the MDP value bounds V* above, the best blind policy below
    assert vi["lower"] <= TIGER_95 <= vi["upper"]
    assert vi["upper"] == pytest.approx(10 / (1 - 0.95), rel=1e-6)  # always open the safe door


def test_text_output_and_progress_on_stderr():
    result = ignota("solve", "tiger", "--method", "hsvi", "--gap", "0.5", "--time-limit", "30")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("tiger (hsvi): V(b0) in [")
    assert "hsvi tiger:" in result.stderr  # bounds against time


@pytest.mark.parametrize(
    "args, message",
    [
        (["--gap", "0"], "--gap must be positive"),
        (["--time-limit", "-1"], "--time-limit must be positive"),
        (["--max-trials", "0"], "--max-trials must be positive"),
        (["--method", "exact", "--max-trials", "3"], "--max-trials applies to"),
        (["--method", "hsvi", "--horizon", "3"], "--horizon applies to"),
        (["--method", "exact", "--horizon", "-2"], "--horizon must be non-negative"),
    ],
)
def test_user_errors(capsys, args, message):
    assert_user_error(in_process(capsys, "solve", "tiger", *args), "ignota solve: error:", message)


def test_bad_source_and_unwritable_out(tmp_path, capsys):
    assert_user_error(in_process(capsys, "solve", tmp_path / "missing.POMDP"), "neither a built-in world")
    (tmp_path / "dir.alpha").mkdir()
    assert_user_error(in_process(capsys, "solve", "tiger", "--out", tmp_path / "dir.alpha"), "is a directory")


def test_exact_brackets_are_true_converged_loosely_and_interrupted(capsys):
    """--epsilon 1e-2 used to print lower == upper == V_t(b0), below V*; the bracket now
    holds the slack of the actual residual, converged or stopped by the time limit."""
    loose = _json(in_process(capsys, "solve", "tiger", "--method", "exact", "--epsilon", "1e-2", "--json"))
    assert loose["converged"] is True and loose["value"] < TIGER_95 - 1e-3
    assert loose["lower"] <= TIGER_95 <= loose["upper"]
    # started from the blind policies' values, V_t(b0) is itself a lower bound: no slack below
    assert loose["lower"] == loose["value"] > 19.0
    cut = _json(in_process(capsys, "solve", "tiger", "--method", "exact", "--time-limit", "0.05", "--json"))
    assert cut["converged"] is False and cut["stopped_by"] == "time limit"
    assert cut["lower"] <= TIGER_95 <= cut["upper"]
    coarse = _json(in_process(capsys, "solve", "tiger", "--method", "exact", "--tolerance", "0.01", "--json"))
    assert coarse["tolerance"] == 0.01 and coarse["lower"] <= TIGER_95 <= coarse["upper"]
    assert_user_error(in_process(capsys, "solve", "tiger", "--method", "exact", "--tolerance", "-1"),
                      "--tolerance must be")


def test_discount_near_one_is_solved_not_a_traceback(tmp_path, pomdp_dir):
    """discount 0.99999: the MDP bound comes from policy iteration (value iteration's cap of
    100,000 iterations raised NotConvergedError, exit 1)."""
    text = (pomdp_dir / "tiger.95.POMDP").read_text().replace("discount: 0.95", "discount: 0.99999")
    path = tmp_path / "tiger.99999.POMDP"
    path.write_text(text)
    vi = _json(ignota("solve", path, "--method", "value-iteration", "--json"))
    assert vi["lower"] <= vi["upper"] and vi["mdp_solver"] == "policy iteration"
    assert vi["upper"] == pytest.approx(10 / (1 - 0.99999), rel=1e-6)
    hs = _json(ignota("solve", path, "--method", "hsvi", "--time-limit", "2", "--json", "--quiet"))
    assert vi["lower"] - 1e-6 <= hs["lower"] <= hs["upper"] <= vi["upper"] + 1e-6


def test_non_finite_bounds_print_as_null(capsys):
    from ignota.commands.solve import _finite_or_null

    out = _finite_or_null({"lower": float("-inf"), "upper": float("nan"), "trace": [{"upper": float("inf")}], "seconds": 1.0})
    assert out == {"lower": None, "upper": None, "trace": [{"upper": None}], "seconds": 1.0}
    assert json.loads(json.dumps(out, allow_nan=False)) == out
    assert "printed as null" in capsys.readouterr().err


def test_hsvi_trial_budget_is_reproducible_without_a_clock(capsys):
    """--max-trials alone: no wall-clock limit, HSVI stops after exactly that many trials, and two
    runs print the same bounds."""
    runs = [json.loads(in_process(capsys, "solve", "tiger", "--method", "hsvi", "--gap", "1e-9", "--max-trials", "7",
                                  "--quiet", "--json").stdout) for _ in range(2)]
    assert runs[0]["trials"] == 7 and runs[0]["max_trials"] == 7 and runs[0]["time_limit"] is None
    assert not runs[0]["converged"] and runs[0]["lower"] < runs[0]["upper"]
    assert (runs[0]["lower"], runs[0]["upper"]) == (runs[1]["lower"], runs[1]["upper"])


@pytest.mark.slow
def test_hsvi_on_rock_sample_within_the_time_limit(pomdp_dir):
    """RockSample[7,8] through the sparse model: a bracket around V*(b0) (SARSOP's bounds,
    ../shared/reference/values.md: [21.0954, 24.7093]) within the limit, setup included."""
    result = ignota("solve", pomdp_dir / "RockSample_7_8.pomdpx", "--method", "hsvi", "--time-limit", "4",
                    "--json", "--quiet")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert data["lower"] <= 24.7093 and data["upper"] >= 21.0954  # V* is inside both brackets
    assert data["lower"] < data["upper"] and data["seconds"] < 4 * 1.1 + 2


# SARSOP's own files (Hallway.pomdpx) count their values: <NumValues> names actions a0.. and
# observations o0.. (states s0..); such a file was refused ("'a0' is not a value of ...")
COUNTED_POMDPX = """<?xml version="1.0"?>
<pomdpx version="0.1"><Discount>0.95</Discount>
<Variable>
  <StateVar vnamePrev="s_0" vnameCurr="s_1"><NumValues>2</NumValues></StateVar>
  <ObsVar vname="o"><NumValues>2</NumValues></ObsVar>
  <ActionVar vname="a"><NumValues>3</NumValues></ActionVar>
  <RewardVar vname="r"/>
</Variable>
<InitialStateBelief><CondProb><Var>s_0</Var><Parent>null</Parent><Parameter type="TBL">
  <Entry><Instance>-</Instance><ProbTable>uniform</ProbTable></Entry></Parameter></CondProb></InitialStateBelief>
<StateTransitionFunction><CondProb><Var>s_1</Var><Parent>a s_0</Parent><Parameter type="TBL">
  <Entry><Instance>a0 - -</Instance><ProbTable>identity</ProbTable></Entry>
  <Entry><Instance>a1 * -</Instance><ProbTable>uniform</ProbTable></Entry>
  <Entry><Instance>a2 * -</Instance><ProbTable>uniform</ProbTable></Entry></Parameter></CondProb></StateTransitionFunction>
<ObsFunction><CondProb><Var>o</Var><Parent>a s_1</Parent><Parameter type="TBL">
  <Entry><Instance>a0 s0 -</Instance><ProbTable>0.85 0.15</ProbTable></Entry>
  <Entry><Instance>a0 s1 -</Instance><ProbTable>0.15 0.85</ProbTable></Entry>
  <Entry><Instance>a1 * -</Instance><ProbTable>uniform</ProbTable></Entry>
  <Entry><Instance>a2 * -</Instance><ProbTable>uniform</ProbTable></Entry></Parameter></CondProb></ObsFunction>
<RewardFunction><Func><Var>r</Var><Parent>a s_0</Parent><Parameter type="TBL">
  <Entry><Instance>a0 *</Instance><ValueTable>-1</ValueTable></Entry>
  <Entry><Instance>a1 s0</Instance><ValueTable>-100</ValueTable></Entry>
  <Entry><Instance>a1 s1</Instance><ValueTable>10</ValueTable></Entry>
  <Entry><Instance>a2 s0</Instance><ValueTable>10</ValueTable></Entry>
  <Entry><Instance>a2 s1</Instance><ValueTable>-100</ValueTable></Entry></Parameter></Func></RewardFunction>
</pomdpx>
"""


def test_pomdpx_with_counted_values_solves_like_the_named_file(tmp_path, capsys):
    """The counted file is Tiger (listen a0, open-left a1, open-right a2): the exact solve
    brackets pomdp-solve's V*(b0) for tiger.95."""
    path = tmp_path / "counted.pomdpx"
    path.write_text(COUNTED_POMDPX)
    summary = _json(in_process(capsys, "solve", path, "--method", "exact", "--json"))
    assert summary["lower"] <= TIGER_95 <= summary["upper"]
    assert summary["upper"] - summary["lower"] < 1e-3


def test_overflowing_number_is_one_line_with_file_and_line(tmp_path, capsys):
    path = tmp_path / "big.POMDP"
    path.write_text("discount: 0.9\nvalues: reward\nstates: 2\nactions: 1\nobservations: 1\n"
                    "T: * identity\nO: * uniform\nR: * : * : * : * 1e999\n")
    assert_user_error(in_process(capsys, "solve", path, "--method", "value-iteration"),
                      f"{path}:8:18:", "'1e999' is too large for a float64")
