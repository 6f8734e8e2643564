"""A bounded fuzz test of the readers of untrusted files (issue 11): a few hundred mutated
``.POMDP`` files and JSONL records, a fixed seed, run in this process through the command line
(:func:`ignota.cli.main`). It fails on any traceback (an exception other than exit status 2 with
one line), any hang (a case over :data:`CASE_SECONDS`), and any output that is not strict JSON.

The mutations are those of a hostile or careless user: tokens deleted, repeated, swapped or
replaced (huge, negative, non-finite and non-numeric values, reserved words, wildcards, stray
colons), counts made huge, text truncated, bytes inserted (NUL, invalid UTF-8, a byte-order mark);
for JSONL, fields removed or given values of every JSON type, lists lengthened or shortened, and
the same text damage. ``--max-memory 64M`` keeps the cases small (what the guard refuses above
8 GiB it refuses here above 64 MiB).
"""

from __future__ import annotations

import json
import math
import random
import signal
import time

import pytest

from ignota.cli import main
from ignota.models.pomdp_file import format_pomdp
from ignota.models.worlds import make_world

SEED = 20261215
POMDP_CASES = 300
JSONL_CASES = 200
CASE_SECONDS = 10.0
LIMIT = "64M"

pytestmark = pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="needs signal.setitimer to catch hangs")

TOKENS = ["0", "1", "-1", "2", "0.5", "1e309", "-1e309", "nan", "inf", "1e-320", "99999999999999999999", "3000000",
          "*", ":", "::", "T:", "O:", "R:", "start:", "start", "include", "exclude", "uniform", "identity", "reset",
          "discount:", "values:", "states:", "actions:", "observations:", "reward", "cost", "O", "T", "#", "\ufeff",
          "\x00", "é", "a-b", "0x10", "1.2.3", "--", "+.", "-0", ".", "e5"]


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang()


def _run(capsys, args, what):
    """``ignota ARGS`` in this process: exit 0 with strict JSON on stdout, or exit 2 with one line."""
    capsys.readouterr()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, CASE_SECONDS)
    start = time.perf_counter()
    try:
        code = main(args)
    except _Hang:
        pytest.fail(f"{what}: no answer after {CASE_SECONDS} s")
    except SystemExit as exit:  # argparse
        code = exit.code
    except BaseException as error:  # noqa: BLE001 -- any escaping exception is the failure we look for
        pytest.fail(f"{what}: traceback {type(error).__name__}: {error}")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    seconds = time.perf_counter() - start
    out = capsys.readouterr()
    if code == 0:
        try:
            json.loads(out.out, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(f"non-JSON constant {c}")))
        except ValueError as error:
            pytest.fail(f"{what}: exit 0 but stdout is not strict JSON ({error}): {out.out[:200]!r}")
    else:
        lines = out.err.strip().splitlines()
        assert code == 2, f"{what}: exit {code}: {out.err[-500:]}"
        assert len(lines) == 1 and "Traceback" not in out.err and out.out == "", f"{what}: {out.err[-500:]}"
    return code, seconds


# --------------------------------------------------------------------------- .POMDP files
def _mutate_text(rng: random.Random, text: str) -> str:
    tokens = text.split(" ")
    for _ in range(rng.randint(1, 3)):
        kind = rng.randrange(9)
        i = rng.randrange(len(tokens))
        if kind == 0:
            del tokens[i]
        elif kind == 1:
            tokens.insert(i, tokens[rng.randrange(len(tokens))])
        elif kind == 2:
            j = rng.randrange(len(tokens))
            tokens[i], tokens[j] = tokens[j], tokens[i]
        elif kind in (3, 4):
            tokens[i] = rng.choice(TOKENS)
        elif kind == 5:
            tokens.insert(i, rng.choice(TOKENS) + rng.choice(["", "\n", ":"]))
        elif kind == 6:
            text = " ".join(tokens)
            tokens = text[: rng.randrange(len(text) + 1)].split(" ") or [""]
        elif kind == 7:
            for field in ("states:", "actions:", "observations:"):
                if field in tokens and rng.random() < 0.5:
                    k = tokens.index(field)
                    if k + 1 < len(tokens):
                        tokens[k + 1] = rng.choice(["0", "1", "40", "3000", "100000000", "10" * 12]) + "\n"
        else:
            text = " ".join(tokens)
            k = rng.randrange(len(text) + 1)
            tokens = (text[:k] + rng.choice(["\x00", "\udcff", "\ufeff", "\r", "\t", "##", "\u2028", "é"]) + text[k:]).split(" ")
    return " ".join(tokens)


def _pomdp_seeds() -> list[str]:
    worlds = [format_pomdp(make_world("tiger")), format_pomdp(make_world("tiger"), names=False)]
    worlds.append("discount: 0.95\nvalues: cost\nstates: a b c\nactions: go stay\nobservations: 2\n"
                  "start include: a b\nT: go identity\nT: stay : * uniform\nO: * : * : 0 0.5\nO: * : * : 1 0.5\n"
                  "R: go : a : * : * 1\nR: stay : * : b : 1 -2.5\n")
    # without comment lines (a mutation joining lines would hide the rest in a comment), and with
    # newlines as their own tokens to the mutator
    return [" \n ".join(line for line in w.splitlines() if not line.startswith("#")) for w in worlds]


def test_mutated_pomdp_files(tmp_path, capsys):
    rng = random.Random(SEED)
    seeds = _pomdp_seeds()
    outcomes = {0: 0, 2: 0}
    start = time.perf_counter()
    for case in range(POMDP_CASES):
        text = _mutate_text(rng, rng.choice(seeds))
        path = tmp_path / f"case{case}.POMDP"
        data = text.encode("utf-8", "surrogateescape") if "\udcff" not in text else text.encode("utf-8", "surrogatepass")
        if rng.random() < 0.1:
            data = data.replace(b"\xed\xb3\xbf", b"\xff")  # a byte that is not UTF-8
        path.write_bytes(data)
        code, _ = _run(capsys, ["info", str(path), "--json", "--max-memory", LIMIT], f"case {case} ({text[:120]!r})")
        outcomes[code] += 1
    assert outcomes[0] > 10 and outcomes[2] > 10, outcomes  # the mutations reach both outcomes
    assert time.perf_counter() - start < 40


# --------------------------------------------------------------------------- JSONL episodes
VALUES = [None, True, False, 0, 1, -1, 2, 0.7, 1.0, -0.0, 1e300, 10**30, 2**63, "0", "", [], [0], [[0]], {},
          {"observations": [0]}, float("nan"), float("inf")]


def _mutate_record(rng: random.Random, record: dict):
    rec = json.loads(json.dumps(record))
    for _ in range(rng.randint(1, 3)):
        key = rng.choice(["observations", "actions", "rewards", "states", "extra"])
        kind = rng.randrange(6)
        if kind == 0:
            rec.pop(key, None)
        elif kind == 1:
            rec[key] = rng.choice(VALUES)
        elif kind == 2 and isinstance(rec.get(key), list) and rec[key]:
            rec[key][rng.randrange(len(rec[key]))] = rng.choice(VALUES)
        elif kind == 3 and isinstance(rec.get(key), list):
            rec[key] = rec[key] + [rng.choice([0, 1, 5, 10**6])] * rng.randint(1, 3)
        elif kind == 4 and isinstance(rec.get(key), list):
            rec[key] = rec[key][: rng.randrange(len(rec[key]) + 1)]
        else:
            return rng.choice([[rec], "[" * rng.choice([10, 5000, 100000]), 5, "text", None])
    return rec


def _mutate_line(rng: random.Random, line: str) -> str:
    kind = rng.randrange(5)
    if kind == 0:
        return line[: rng.randrange(len(line) + 1)]
    k = rng.randrange(len(line) + 1)
    if kind == 1:
        return line[:k] + rng.choice(["\x00", "\ufeff", "}", "]", ",", "\\", '"', "NaN", "\udcff"]) + line[k:]
    if kind == 2:
        return line[:k] + line[k + 1:]
    if kind == 3:
        return "[" * 100000 + line + "]" * 100000
    return line.replace("0", rng.choice(["0.5", "true", "-1", "1e999", "null", '"0"']), 1)


def test_mutated_jsonl_records(tmp_path, capsys):
    from ignota.models import RandomAgent, sample_episode

    import torch

    world = make_world("tiger")
    g = torch.Generator().manual_seed(SEED)
    records = [sample_episode(world, RandomAgent(world.num_actions), g, max_steps=6).to_json() for _ in range(4)]
    rng = random.Random(SEED)
    outcomes = {0: 0, 2: 0}
    start = time.perf_counter()
    for case in range(JSONL_CASES):
        lines = [json.dumps(r) for r in records]
        i = rng.randrange(len(lines))
        if rng.random() < 0.6:
            mutated = _mutate_record(rng, records[i])
            try:
                lines[i] = json.dumps(mutated)
            except ValueError:  # a self-reference cannot happen here, but keep the case valid text
                lines[i] = "{}"
        else:
            lines[i] = _mutate_line(rng, lines[i])
        path = tmp_path / f"case{case}.jsonl"
        path.write_bytes("\n".join(lines).encode("utf-8", "surrogatepass") + b"\n")
        method = rng.choice(["baum-welch", "vbem"])
        extra = rng.choice([[], [], ["--num-actions", "3"], ["--num-observations", "2"], ["--observations", "per-action"]])
        code, _ = _run(capsys, ["learn", str(path), "--states", "2", "--method", method, "--iterations", "2",
                                "--json", "--max-memory", LIMIT, *extra], f"case {case} ({lines[i][:120]!r})")
        outcomes[code] += 1
    assert outcomes[0] > 10 and outcomes[2] > 10, outcomes
    assert time.perf_counter() - start < 40


def test_the_harness_can_fail(capsys, monkeypatch):
    """An escaping exception, a non-JSON stdout and a hang are each reported."""
    import ignota.commands.info as info

    def escapes(args):
        raise TypeError("a bug")

    def nan(args):
        print('{"upper": NaN}')
        return 0

    def hangs(args):
        time.sleep(CASE_SECONDS + 5)

    monkeypatch.setattr("tests.test_fuzz.CASE_SECONDS", 0.2)
    for fn, message in ((escapes, "traceback TypeError"), (nan, "not strict JSON"), (hangs, "no answer")):
        monkeypatch.setattr(info, "run", fn)
        with pytest.raises(pytest.fail.Exception, match=message):
            _run(capsys, ["info", "tiger"], "probe")
