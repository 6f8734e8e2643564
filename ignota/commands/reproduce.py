"""``ignota reproduce [all | ch2 | ch5 | ch6 | ch7 | NAME] --scale quick|paper --out DIR``."""

from __future__ import annotations

import argparse

from ignota.commands import CLIError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "reproduce",
        help="reproduce the thesis' tables and figures into a report",
        description="Run the thesis experiments and write results (JSON per run), figures (PNG) and report.md "
                    "into DIR. Interrupting and restarting with the same arguments loses no finished run. "
                    "Use `ignota reproduce --list` to see the experiments.",
    )
    p.add_argument("target", nargs="?", default="all", metavar="TARGET",
                   help="all (default), ch2, ch5, ch6, ch7, or an experiment's name")
    p.add_argument("--scale", default="quick", help="quick (minutes) or paper (the thesis' protocol)")
    p.add_argument("--out", default="results", metavar="DIR", help="output folder (default ./results)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: all cores; 1 runs in this process)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run on a Ray cluster at ADDRESS ('auto' to find one, 'local' to start one here)")
    p.add_argument("--list", action="store_true", help="list the experiments and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ignota.experiments.registry import check_scale, experiments, select
    from ignota.experiments.runner import reproduce

    if args.list:
        for name, e in experiments().items():
            print(f"{name:<28} {e.chapter}  {e.title}")
        return 0
    if args.workers is not None and args.workers < 1:
        raise CLIError(f"--workers must be at least 1, got {args.workers}")
    check_scale(args.scale)
    select(args.target)
    report = reproduce(args.target, args.scale, args.out, workers=args.workers, ray_address=args.ray,
                       progress=not args.quiet)
    print(f"report written to {report}")
    return 0
