"""``ignota worlds``: list the built-in worlds."""

from __future__ import annotations

import argparse

from ignota.commands import add_common


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("worlds", help="list the built-in worlds", description="List the built-in worlds with their sizes.")
    add_common(p, seed=False)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ignota.cli import print_json
    from ignota.models.worlds import WORLDS, make_world

    rows = []
    for name in WORLDS:
        pomdp = make_world(name)
        rows.append({
            "name": name,
            "states": pomdp.num_states,
            "actions": pomdp.num_actions,
            "observations": pomdp.num_observations,
            "discount": pomdp.discount,
            "description": WORLDS[name].description,
        })
    if args.json:
        print_json({"worlds": rows})
    else:
        width = max(len(r["name"]) for r in rows)
        for r in rows:
            print(f"{r['name']:<{width}}  S={r['states']:<4} A={r['actions']:<2} O={r['observations']:<3} "
                  f"discount={r['discount']:<5g} {r['description']}")
    return 0
