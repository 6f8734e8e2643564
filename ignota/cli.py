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
import sys
import zipfile

from ignota import __version__
from ignota.commands import COMMANDS, CLIError

DESCRIPTION = """\
ignota: learning and acting in unknown, partially observable worlds.

SOURCE, wherever a subcommand takes one, is a built-in world's name (see `ignota worlds`)
or a path to a Cassandra .POMDP file. The subcommands share one style of options:
  --seed S    every run is reproducible from its seed (default 0)
  --json      print one JSON object on stdout instead of text
  --out PATH  where results go (a file or a folder, as the subcommand says)
  --max-memory SIZE  refuse inputs whose estimated allocation is over SIZE (default 8G)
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
    for command in sub.choices.values():
        try:
            command.add_argument("--max-memory", type=_size, default=None, metavar="SIZE",
                                 help="refuse an input whose estimated allocation is over SIZE, e.g. 16G "
                                      "(default 8G, or $IGNOTA_MAX_MEMORY)")
        except argparse.ArgumentError:  # the subcommand defines its own
            pass
    return parser


def _size(text: str) -> int:
    from ignota.models.limits import parse_size

    try:
        return parse_size(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


#: Exceptions that bad or too large input raises from deep inside a reader or a library, reported
#: like user errors (one line, exit 2) rather than as tracebacks.
INPUT_ERRORS = (CLIError, ValueError, OSError, KeyError, EOFError, RecursionError, MemoryError,
                zipfile.BadZipFile)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "max_memory", None) is None:
        return _run(args)
    from ignota.models.limits import memory_limit

    with memory_limit(args.max_memory):  # for this command only (main may run again in this process)
        return _run(args)


def _run(args) -> int:
    try:
        result = args.func(args)
    except KeyboardInterrupt as error:
        signum = getattr(error, "signum", 2)  # SIGINT, or the runner's Interrupted(SIGTERM)
        print("ignota: interrupted" + (" (SIGTERM)" if signum == 15 else ""), file=sys.stderr)
        return 128 + signum
    except INPUT_ERRORS as error:
        print(f"ignota {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return 2
    return int(result or 0)


def _one_line(error: BaseException) -> str:
    """The first line of ``error``'s message, saying what kind of failure it is where the message
    alone would not."""
    text = str(error).strip()
    message = text.splitlines()[0] if text else ""
    if isinstance(error, KeyError):
        return f"unknown name {message}"
    if isinstance(error, MemoryError):
        return ("out of memory" + (f" ({message})" if message else "")
                + ": the input is too large for this machine's memory")
    if isinstance(error, RecursionError):
        return f"input nested too deeply ({message or 'maximum recursion depth exceeded'})"
    if isinstance(error, EOFError):
        return f"unexpected end of input: the file is truncated ({message or 'EOFError'})"
    if isinstance(error, zipfile.BadZipFile):
        return f"a damaged archive file ({message or 'BadZipFile'})"
    return message or type(error).__name__


def print_json(obj: object) -> None:
    """One JSON object on one line of stdout, strict JSON (no ``NaN`` or ``Infinity``): a
    non-finite number is written as ``null``, with a warning on stderr naming where it was
    (:func:`ignota.models.atomic.dumps_strict`)."""
    from ignota.models.atomic import dumps_strict

    sys.stdout.write(dumps_strict(obj, "the JSON output", sort_keys=False) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    raise SystemExit(main())
