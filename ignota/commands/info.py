"""``ignota info SOURCE [--json]``: summarise a world or a .POMDP file."""

from __future__ import annotations

import argparse

from ignota.commands import add_common


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("info", help="summarise a world, .POMDP or .pomdpx file",
                       description="Print a summary of SOURCE (a built-in world's name, a .POMDP file or a SARSOP .pomdpx file).")
    p.add_argument("source", metavar="SOURCE", help="built-in world name or path to a .POMDP or .pomdpx file")
    add_common(p, seed=False)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ignota.cli import print_json
    from ignota.models.sources import load_source

    pomdp = load_source(args.source)
    summary = pomdp.summary()
    if args.json:
        print_json(summary)
    else:
        print(f"{summary['name']}: {summary['states']} states, {summary['actions']} actions, "
              f"{summary['observations']} observations, discount {summary['discount']:g}")
        print(f"  terminal states: {summary['terminal_states']}, initial support: {summary['initial_support']} states")
        if summary.get("sparse"):
            print(f"  sparse model: transition density {summary['transition_density']:.3g}")
        print(f"  rewards in [{summary['reward_range'][0]:g}, {summary['reward_range'][1]:g}]"
              + (" (depend on next state or observation)" if summary["reward_depends_on_outcome"] else ""))
        print(f"  actions: {', '.join(summary['action_names'])}")
    return 0
