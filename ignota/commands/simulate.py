"""``ignota simulate SOURCE --episodes N [--policy random] [--seed S] [--max-steps M] --out FILE.jsonl``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ignota.commands import CLIError, add_common, check_writable
from ignota.models.atomic import STDOUT, atomic_path, resolve_target

POLICIES = ("random",)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("simulate", help="simulate episodes to a JSONL file",
                       description="Simulate episodes of SOURCE and write one JSON object per line with the lists "
                                   "observations, actions, rewards and states (thesis eq. 6.8 order: an episode "
                                   "of T observations has T - 1 actions).")
    p.add_argument("source", metavar="SOURCE", help="built-in world name or path to a .POMDP file")
    p.add_argument("--episodes", type=int, required=True, metavar="N", help="number of episodes")
    p.add_argument("--policy", default="random", metavar="POLICY",
                   help="behaviour policy: 'random' (default), 'pomcp' (online tree search in SOURCE, see --simulations), an FSC file written by 'ignota anneal --out' "
                        "(stochastic weights kept), a pomdp-solve policy graph FILE.pg, or alpha vectors FILE.alpha "
                        "(greedy on the belief tracked in the model)")
    p.add_argument("--belief-model", metavar="MODEL", default=None,
                   help="for an .alpha policy: track the belief in MODEL (a world name or .POMDP file with the "
                        "same actions and observations) instead of SOURCE")
    p.add_argument("--simulations", type=int, default=None, metavar="N",
                   help="for --policy pomcp: simulations per step (default 1000)")
    p.add_argument("--max-steps", type=int, default=1000, metavar="M", help="step limit per episode (default 1000)")
    p.add_argument("--out", required=True, metavar="FILE.jsonl",
                   help="output file ('-' for standard output; a symbolic link is written through)")
    add_common(p, json=False)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from ignota.models import sample_episode
    from ignota.models.sources import load_source

    if args.episodes < 0:
        raise CLIError(f"--episodes must be non-negative, got {args.episodes}")
    if args.max_steps < 0:
        raise CLIError(f"--max-steps must be non-negative, got {args.max_steps}")
    out = _output(args.out)
    pomdp = load_source(args.source)
    generator = torch.Generator().manual_seed(args.seed)
    agent = _policy(args, pomdp, load_source)
    lines = (json.dumps(sample_episode(pomdp, agent, generator, max_steps=args.max_steps).to_json(),
                        allow_nan=False) + "\n" for _ in range(args.episodes))
    if out is None:  # --out -: standard output
        for line in lines:
            sys.stdout.write(line)
        sys.stdout.flush()
        return 0
    try:
        out.parent.mkdir(parents=True, exist_ok=True)  # check_writable allows missing folders
        with atomic_path(out) as tmp, open(tmp, "w") as f:
            f.writelines(lines)
    except OSError as error:
        raise CLIError(f"cannot write {out}: {error.strerror or error}") from None
    return 0


def _policy(args, pomdp, load_source):
    """The agent ``--policy`` names (ignota.policies.policy_files.load_policy); errors exit 2."""
    simulations = _simulations(args)
    if args.policy == "random" and args.belief_model is None:
        from ignota.models import RandomAgent

        return RandomAgent(pomdp.num_actions)
    from ignota.policies.policy_files import load_policy

    belief_model = None
    if args.belief_model is not None:
        try:
            belief_model = load_source(args.belief_model)
        except ValueError as error:
            raise CLIError(f"--belief-model: {error}") from None
    try:
        return load_policy(args.policy, pomdp, belief_model=belief_model, simulations=simulations)
    except ValueError as error:
        raise CLIError(str(error)) from None


def _simulations(args) -> int | None:
    """``--simulations``, which only --policy pomcp takes."""
    n = getattr(args, "simulations", None)
    if n is not None and args.policy != "pomcp":
        raise CLIError("--simulations applies to --policy pomcp only")
    if n is not None and n < 1:
        raise CLIError(f"--simulations must be at least 1, got {n}")
    return n


def _output(path: str) -> Path | None:
    """The file ``--out`` names (None for standard output), checked before any work starts."""
    if path == STDOUT:
        return None
    check_writable(path)
    resolve_target(path)  # a device or FIFO is refused here, before the episodes are simulated
    return Path(path)
