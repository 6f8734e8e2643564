"""``ignota simulate SOURCE --episodes N [--policy random] [--seed S] [--max-steps M] --out FILE.jsonl``."""

from __future__ import annotations

import contextlib
import json
import os

from ignota.commands import CLIError, add_common, check_writable

POLICIES = ("random",)


def register(sub) -> None:
    p = sub.add_parser("simulate", help="simulate episodes to a JSONL file",
                       description="Simulate episodes of SOURCE and write one JSON object per line with the lists "
                                   "observations, actions, rewards and states (thesis eq. 6.8 order: an episode "
                                   "of T observations has T - 1 actions).")
    p.add_argument("source", metavar="SOURCE", help="built-in world name or path to a .POMDP file")
    p.add_argument("--episodes", type=int, required=True, metavar="N", help="number of episodes")
    p.add_argument("--policy", default="random", choices=POLICIES, help="behaviour policy (default random)")
    p.add_argument("--max-steps", type=int, default=1000, metavar="M", help="step limit per episode (default 1000)")
    p.add_argument("--out", required=True, metavar="FILE.jsonl", help="output file")
    add_common(p, json=False)
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    from ignota.models import RandomAgent, sample_episode
    from ignota.models.sources import load_source

    if args.episodes < 0:
        raise CLIError(f"--episodes must be non-negative, got {args.episodes}")
    if args.max_steps < 0:
        raise CLIError(f"--max-steps must be non-negative, got {args.max_steps}")
    out = check_writable(args.out)
    pomdp = load_source(args.source)
    generator = torch.Generator().manual_seed(args.seed)
    agent = RandomAgent(pomdp.num_actions)
    tmp = out.with_name(out.name + ".tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)  # check_writable allows missing folders
        with open(tmp, "w") as f:
            for _ in range(args.episodes):
                episode = sample_episode(pomdp, agent, generator, max_steps=args.max_steps)
                f.write(json.dumps(episode.to_json()) + "\n")
        os.replace(tmp, out)
    except OSError as error:
        raise CLIError(f"cannot write {out}: {error.strerror or error}") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    return 0
