"""docs/cli.md against the argument parsers and the JSON each subcommand prints.

The page is regenerated here and compared with the file; the JSON keys documented in
``ignota.cli_reference.JSON_KEYS`` are compared with the keys that tiny runs of every
subcommand print (in this process, through :func:`ignota.cli.main`)."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

from ignota.cli import build_parser, main
from ignota.cli_reference import JSON_KEYS, PAGE, generate, options, subcommands

from .conftest import REPO


def test_page_matches_the_parsers():
    on_disk = (REPO / PAGE).read_text()
    assert on_disk == generate(), f"{PAGE} is stale: run `python -m ignota.cli_reference --write` and commit it"


def test_every_subcommand_and_option_is_on_the_page():
    page = generate()
    subs = subcommands(build_parser())
    assert len(subs) >= 8
    for name, sub in subs.items():
        section = page.split(f"## ignota {name}\n", 1)[1].split("\n## ignota ", 1)[0]
        for action in options(sub):
            for spelling in action.option_strings or [action.metavar or action.dest]:
                assert f"`{spelling}" in section, (name, spelling)


def test_the_check_mode_fails_on_a_stale_page(tmp_path, capsys):
    from ignota.cli_reference import main as reference_main

    (tmp_path / "docs").mkdir()
    (tmp_path / PAGE).write_text(generate().replace("--seed S", "--seed SEED"))
    assert reference_main(["--check", "--root", str(tmp_path)]) == 1
    assert "stale" in capsys.readouterr().err
    assert reference_main(["--write", "--root", str(tmp_path)]) == 0
    assert reference_main(["--check", "--root", str(tmp_path)]) == 0
    assert (tmp_path / PAGE).read_text() == generate()


def test_an_undocumented_option_changes_the_page():
    parser = build_parser()
    subcommands(parser)["info"].add_argument("--no-such-option", help="added by the test")
    assert "`--no-such-option NO_SUCH_OPTION`" in generate(parser) and generate(parser) != generate()


def _run_json(*args: str) -> dict:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    assert code == 0, (args, err.getvalue())
    return json.loads(out.getvalue())


@pytest.fixture(scope="module")
def printed(tmp_path_factory) -> dict[str, list[dict]]:
    """Every subcommand's JSON from tiny runs that, together, print every documented key."""
    tmp = tmp_path_factory.mktemp("cli_reference")
    episodes = tmp / "episodes.jsonl"
    assert main(["simulate", "tiger", "--episodes", "4", "--max-steps", "6", "--out", str(episodes)]) == 0
    quick_anneal = ("--population", "2", "--proposals", "2", "--episodes", "2", "--max-iterations", "1",
                    "--max-steps", "20", "--quiet")
    return {
        "worlds": [_run_json("worlds", "--json")],
        "info": [_run_json("info", "tiger", "--json")],
        "solve": [_run_json("solve", "tiger", "--method", method, "--json", "--quiet", "--time-limit", "2", *extra)
                  for method, extra in (("value-iteration", ("--out", tmp / "v.alpha")), ("exact", ()),
                                        ("hsvi", ("--max-trials", "5")))]
                 + [_run_json("solve", "tiger", "--method", "value-iteration", "--horizon", "3", "--json", "--quiet"),
                    _run_json("solve", "tiger", "--method", "exact", "--horizon", "2", "--json", "--quiet",
                              "--checkpoint", tmp / "exact.npz")],
        "learn": [_run_json("learn", episodes, "--states", "2", "--method", method, "--iterations", "3", "--json",
                            *extra)
                  for method, extra in (("baum-welch", ("--decode", "--observations", "shared", "--checkpoint", tmp / "bw.npz")),
                                        ("vbem", ("--save-result", tmp / "r.npz")))],
        "anneal": [_run_json("anneal", "tiger", *quick_anneal, "--json", "--out", tmp / "best.fsc.json")],
        "map": [_run_json("map", "two-squares", "--model", "itm", "--iterations", "3", "--json", "--out", tmp / "map",
                          "--checkpoint", tmp / "map.npz")],
    }


def _keys(objects: list[dict]) -> set[str]:
    keys = set()
    for obj in objects:
        for key, value in obj.items():
            keys.add(key)
            if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
                keys |= {f"{key}[].{k}" for v in value for k in v}
    return keys


@pytest.mark.parametrize("command", sorted(JSON_KEYS))
def test_documented_json_keys_are_the_printed_ones(printed, command):
    documented = set(JSON_KEYS[command])
    found = _keys(printed[command])
    assert not found - documented, (f"`ignota {command} --json` prints keys docs/cli.md does not document: "
                                    f"{sorted(found - documented)} (add them to JSON_KEYS in ignota/cli_reference.py "
                                    f"and regenerate the page)")
    assert not documented - found, f"documented keys that `ignota {command} --json` never printed: {sorted(documented - found)}"


def test_every_json_subcommand_is_documented():
    """A subcommand with a --json option has a JSON_KEYS table."""
    for name, sub in subcommands(build_parser()).items():
        if any("--json" in a.option_strings for a in options(sub)):
            assert name in JSON_KEYS, name
