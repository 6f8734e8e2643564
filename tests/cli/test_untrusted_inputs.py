"""Large and malformed inputs on the command line (issue 11, items 3, 5, 7 and 8): a size guard
before large allocations (``--max-memory``), JSONL checked field by field (``--num-actions``,
``--num-observations``), strict JSON output, and one located line with exit 2 for what used to
be a traceback."""

from __future__ import annotations

import json
import time

import pytest

from ._run import assert_user_error, ignota, in_process

PREAMBLE = "discount: 0.9\nvalues: reward\nstates: {S}\nactions: {A}\nobservations: {O}\n"


# --------------------------------------------------------------------------- item 3: size guard
# (5000, 1000, 2): T's 2.5e10 entries are held sparse while parsing (nothing dense is
# allocated), so the refusal comes where an entry would fill them: `T: * uniform` on line 6
@pytest.mark.parametrize("S, A, O, body, line", [(100000000, 2, 2, "", 3), (5000, 1000, 2, "T: * uniform\n", 6),
                                                  (2, 2, 10**12, "", 5)])
def test_info_refuses_a_huge_model_before_allocating(tmp_path, capsys, S, A, O, body, line):
    path = tmp_path / "big.POMDP"
    path.write_text(PREAMBLE.format(S=S, A=A, O=O) + body)
    start = time.perf_counter()
    message = assert_user_error(in_process(capsys, "info", path), f"big.POMDP:{line}:", "over the memory limit of 8 GiB",
                                "--max-memory")
    assert time.perf_counter() - start < 5
    assert f"{S} states" in message and "GiB" in message or "TiB" in message


def test_named_lists_are_counted_too(tmp_path, capsys):
    path = tmp_path / "big.POMDP"
    path.write_text(PREAMBLE.format(S=5000, A=" ".join(f"a{i}" for i in range(1000)), O=2) + "T: * uniform\n")
    assert_user_error(in_process(capsys, "info", path), "big.POMDP:6:", "the T table (1000, 5000, 5000)", "2.27 TiB")


def test_an_outcome_dependent_reward_is_guarded(tmp_path, capsys):
    path = tmp_path / "r.POMDP"
    path.write_text(PREAMBLE.format(S=3000, A=40, O=3000) + "R: 0 : 0 : 1 : 2 5\n")
    assert_user_error(in_process(capsys, "info", path), "r.POMDP:6:", "reward table 40x3000x3000x3000")


def test_max_memory_lowers_and_raises_the_limit(tmp_path, capsys):
    path = tmp_path / "m.POMDP"
    path.write_text(PREAMBLE.format(S=100, A=2, O=2) + "T: * identity\nO: * uniform\n")
    assert_user_error(ignota("info", path, "--max-memory", "10K"), "over the memory limit of 10 KiB")  # end to end
    assert in_process(capsys, "info", path, "--max-memory", "1G", "--json").returncode == 0
    with pytest.raises(SystemExit) as exit:  # argparse's own usage line, then the error
        in_process(capsys, "info", path, "--max-memory", "lots")
    assert exit.value.code == 2 and "--max-memory: expected a size" in capsys.readouterr().err
    big = tmp_path / "big.POMDP"
    big.write_text(PREAMBLE.format(S=50000, A=1, O=1) + "T: * uniform\n")
    assert_user_error(in_process(capsys, "info", big), "over the memory limit of 8 GiB")  # the limit did not leak


def _jsonl(tmp_path, *records, raw=None):
    path = tmp_path / "ep.jsonl"
    path.write_text(raw if raw is not None else "".join(json.dumps(r) + "\n" for r in records))
    return path


def test_learn_refuses_a_huge_observation_or_state_count(tmp_path, capsys):
    data = _jsonl(tmp_path, {"observations": [0, 1000000000]})
    assert_user_error(in_process(capsys, "learn", data, "--states", 2, "--method", "vbem"),
                      "observations=1000000001", "over the memory limit")
    data = _jsonl(tmp_path, {"observations": [0, 1], "actions": [0]})
    assert_user_error(in_process(capsys, "learn", data, "--states", 100000, "--method", "baum-welch"),
                      "states=100000", "over the memory limit")


def test_learn_checks_symbols_against_the_declared_counts(tmp_path, capsys):
    assert_user_error(in_process(capsys, "learn", _jsonl(tmp_path, {"observations": [0]}), "--states", 2, "--method",
                                 "vbem", "--num-actions", 0), "--num-actions must be at least 1")
    data = _jsonl(tmp_path, {"observations": [0, 1, 0], "actions": [0, 1]}, {"observations": [0, 1], "actions": [99]})
    assert_user_error(in_process(capsys, "learn", data, "--states", 2, "--method", "vbem", "--num-actions", 5),
                      "ep.jsonl:2: episode 2: actions[0] (step 0) is 99, expected in 0..4")
    assert_user_error(in_process(capsys, "learn", data, "--states", 2, "--method", "vbem", "--num-observations", 1),
                      "ep.jsonl:1: episode 1: observations[1] (step 1) is 1, expected in 0..0")
    ok = in_process(capsys, "learn", data, "--states", 2, "--method", "vbem", "--num-actions", 100,
                    "--num-observations", 3, "--iterations", 2, "--json")
    assert ok.returncode == 0, ok.stderr
    summary = json.loads(ok.stdout)
    assert summary["actions"] == 100 and summary["observations"] == 3


def test_learn_counts_end_to_end():
    """``--num-actions`` through a real subprocess (the CLI contract)."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        data = Path(d) / "ep.jsonl"
        data.write_text('{"observations": [0, 1], "actions": [3]}\n')
        assert_user_error(ignota("learn", data, "--states", 2, "--method", "vbem", "--num-actions", 2),
                          "actions[0] (step 0) is 3, expected in 0..1")


# --------------------------------------------------------------------------- items 7, 8: JSONL field by field
BAD_RECORDS = [
    ('{"observations": [0, 1], "actions": 5}', "'actions' must be a list of integers, got int 5"),
    ('{"observations": [0.7, 1.7]}', "observations[0] (step 0) is 0.7, expected an integer symbol"),
    ('{"observations": [true, false]}', "observations[0] (step 0) is true, expected an integer symbol"),
    ('{"observations": [0, 1], "actions": [false]}', "actions[0] (step 0) is false"),
    ('{"observations": [0, -1]}', "observations[1] (step 1) is -1, expected non-negative"),
    ('{"observations": [0, 1], "actions": [0, 0]}', "2 observations need 1 actions, got 2"),
    ('{"observations": []}', "at least one observation"),
    ('{"observations": "01"}', "'observations' must be a list"),
    ('{"observations": [0, 1], "actions": [0], "rewards": [NaN]}', "rewards[0] (step 0) is NaN, expected a finite number"),
    ('{"observations": [0, 1], "actions": [0], "rewards": [Infinity]}', "rewards[0] (step 0) is Infinity"),
    ('{"observations": [0, 1], "actions": [0], "rewards": [1e999]}', "expected a finite number"),
    ('{"observations": [0, 1], "actions": [0], "rewards": ["1"]}', "expected a finite number"),
    ('{"observations": [0, 1], "actions": [0], "rewards": [true]}', "expected a finite number"),
    ('[1, 2]', "expected a JSON object"),
    ('{"observations": [0, 1]', "not valid JSON"),
    ("[" * 100000 + "]" * 100000, "JSON nested too deeply"),
    ('{"observations": [' + "9" * 400 + "]}", ""),  # an integer too large for any tensor
]


@pytest.mark.parametrize("line, needle", BAD_RECORDS)
def test_learn_refuses_malformed_records_with_file_and_line(tmp_path, capsys, line, needle):
    data = _jsonl(tmp_path, raw='{"observations": [0, 1], "actions": [0], "rewards": [1.5]}\n' + line + "\n")
    assert_user_error(in_process(capsys, "learn", data, "--states", 2, "--method", "vbem"), "ep.jsonl:2", needle)


def test_learn_reads_a_bom_and_refuses_bytes_that_are_not_utf8(tmp_path, capsys):
    data = tmp_path / "ep.jsonl"
    data.write_bytes(b'\xef\xbb\xbf{"observations": [0, 1]}\n')
    assert in_process(capsys, "learn", data, "--states", 2, "--method", "vbem", "--iterations", 2).returncode == 0
    data.write_bytes(b'{"observations": [0, 1]}\n{"observations": [0, \xff]}\n')
    assert_user_error(in_process(capsys, "learn", data, "--states", 2, "--method", "vbem"), "ep.jsonl:2", "not UTF-8")


# --------------------------------------------------------------------------- item 5: strict JSON
def test_json_output_is_strict_non_finite_values_become_null_with_a_warning(capsys):
    from ignota.cli import print_json

    print_json({"upper": float("nan"), "lower": 1.5, "trace": [1.0, float("inf")], "nested": {"x": -float("inf")}})
    captured = capsys.readouterr()
    obj = json.loads(captured.out, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert obj == {"upper": None, "lower": 1.5, "trace": [1.0, None], "nested": {"x": None}}
    assert "warning" in captured.err and "upper=nan" in captured.err and "nested.x=-inf" in captured.err
    print_json({"a": 1.0})
    captured = capsys.readouterr()
    assert captured.out == '{"a": 1.0}\n' and captured.err == ""


# --------------------------------------------------------------------------- item 7: what escapes becomes one line
@pytest.mark.parametrize("error, needle", [(MemoryError(), "out of memory"), (RecursionError("depth"), "nested too deeply"),
                                           (EOFError("Compressed file ended"), "truncated")])
def test_escaping_errors_are_one_line_with_exit_2(capsys, monkeypatch, error, needle):
    import ignota.commands.info as info

    def boom(args):
        raise error

    monkeypatch.setattr(info, "run", boom)
    assert_user_error(in_process(capsys, "info", "tiger"), "ignota info: error:", needle)


def test_a_zip_error_is_one_line(capsys, monkeypatch):
    import zipfile

    import ignota.commands.info as info

    def boom(args):
        raise zipfile.BadZipFile("File is not a zip file")

    monkeypatch.setattr(info, "run", boom)
    assert_user_error(in_process(capsys, "info", "tiger"), "damaged archive")


def test_an_inferred_count_with_unused_symbols_is_noted(tmp_path, capsys):
    data = _jsonl(tmp_path, {"observations": [0, 1], "actions": [99]})
    result = in_process(capsys, "learn", data, "--states", 2, "--method", "vbem", "--iterations", 2, "--json")
    assert result.returncode == 0 and json.loads(result.stdout)["actions"] == 100
    assert "note: 100 actions inferred from the largest value in the data, 99 of them never occur" in result.stderr
    quiet = in_process(capsys, "learn", data, "--states", 2, "--method", "vbem", "--iterations", 2, "--json",
                       "--num-actions", 100)
    assert "note" not in quiet.stderr
