"""The ``ignota`` command line (a contract: subcommands, options and JSON keys named in the
issues are relied on by external checks; add, never rename).

Every subcommand lives in ``ignota/commands/<name>.py`` with a ``register(subparsers)`` function;
the list is :data:`ignota.commands.COMMANDS`. User errors raise :class:`CLIError` (or
``ValueError``/``OSError`` from the library) and are reported as one line on stderr with exit
status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from ignota import __version__
from ignota.commands import COMMANDS, CLIError

DESCRIPTION = """\
ignota: learning and acting in unknown, partially observable worlds.

SOURCE, wherever a subcommand takes one, is a built-in world's name (see `ignota worlds`)
or a path to a Cassandra .POMDP file. The subcommands share one style of options:
  --seed S    every run is reproducible from its seed (default 0)
  --json      print one JSON object on stdout instead of text
  --out PATH  where results go (a file or a folder, as the subcommand says)
User errors print one line on stderr and exit with status 2.
"""

EPILOG = """\
a typical session:
  ignota info tiger --json                         what is in a world
  ignota solve tiger --method hsvi --gap 0.01      plan in the known model (ch. 2)
  ignota anneal load-unload --json                 search FSC policies without a model (ch. 5)
  ignota simulate tiger --episodes 50 --out ep.jsonl
  ignota learn ep.jsonl --states 2 --method vbem   learn the model back from data (ch. 6)
  ignota map two-squares --model itm --json        a topological map from robot data (ch. 7)
  ignota reproduce all --scale quick --out results every thesis table and figure, with report.md

`ignota COMMAND --help` describes each subcommand's options.
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ignota",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"ignota {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        module = importlib.import_module(f"ignota.commands.{name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except KeyboardInterrupt:
        print("ignota: interrupted", file=sys.stderr)
        return 130
    except (CLIError, ValueError, OSError, KeyError) as error:
        message = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        if isinstance(error, KeyError):
            message = f"unknown name {message}"
        print(f"ignota {args.command}: error: {message}", file=sys.stderr)
        return 2
    return int(result or 0)


def print_json(obj) -> None:
    """One JSON object on one line of stdout."""
    sys.stdout.write(json.dumps(obj, sort_keys=False) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    raise SystemExit(main())
