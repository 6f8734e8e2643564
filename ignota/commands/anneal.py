"""``ignota anneal SOURCE``: one population simulated annealing run (thesis 5.3, Algorithm 5.1)."""

from __future__ import annotations

import dataclasses
import logging
import sys

from ignota.commands import CLIError, add_common, check_writable


def register(sub) -> None:
    p = sub.add_parser(
        "anneal", help="population simulated annealing over finite state controllers (thesis ch. 5)",
        description="Run population simulated annealing (thesis Algorithm 5.1, operators of Table 5.1) on SOURCE, "
                    "a goal task whose terminal states end episodes, with the thesis' defaults (5.5). One line per "
                    "temperature step goes to stderr (temperature, acceptance rate, best and mean estimated return).")
    p.add_argument("source", metavar="SOURCE", help="built-in world name or path to a .POMDP file")
    p.add_argument("--population", type=int, default=10, metavar="N", help="individuals (default 10)")
    p.add_argument("--proposals", type=int, default=1000, metavar="N",
                   help="proposals per individual per temperature step (default 1000)")
    p.add_argument("--episodes", type=int, default=10, metavar="N", help="episodes per return estimate (default 10)")
    p.add_argument("--max-states", type=int, default=5, metavar="N", help="largest controller (default 5)")
    p.add_argument("--cloning", type=float, default=0.10, metavar="P", help="cloning probability (default 0.10)")
    p.add_argument("--jumping", type=float, default=0.05, metavar="P", help="jumping probability (default 0.05)")
    p.add_argument("--gaps", type=float, default=0.0, metavar="P",
                   help="GAPS probability (default 0); perturbation has the rest")
    p.add_argument("--initial-temperature", type=float, default=100.0, metavar="T", help="default 100")
    p.add_argument("--final-temperature", type=float, default=0.001, metavar="T", help="default 0.001")
    p.add_argument("--cooling", type=float, default=0.9, metavar="F", help="geometric cooling factor (default 0.9)")
    p.add_argument("--max-steps", type=int, default=1000, metavar="M", help="episode step limit (default 1000)")
    p.add_argument("--tau", type=float, default=1.0, metavar="TAU", help="Boltzmann temperature of the controllers (default 1)")
    p.add_argument("--gaps-step-size", type=float, default=0.001, metavar="ALPHA", help="GAPS step size (default 0.001)")
    p.add_argument("--acceptance", choices=("text", "metropolis"), default="text",
                   help="worse proposals accepted with min(1, temp/|d|) (text of 5.3.3, default) or exp(d/temp)")
    p.add_argument("--cloning-source", choices=("iteration-start", "current"), default="iteration-start",
                   help="cloning copies the population as the iteration began (default) or as it is now")
    p.add_argument("--reestimate", action="store_true",
                   help="re-estimate the incumbent's return at every proposal (Algorithm 5.1 read literally)")
    p.add_argument("--max-iterations", type=int, default=None, metavar="N", help="stop after N temperature steps")
    p.add_argument("--checkpoint", metavar="FILE", help="checkpoint after every temperature step; resume from it if it exists")
    p.add_argument("--threads", type=int, default=None, metavar="N", help="threads for the simulation kernel")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    from ignota.cli import print_json
    from ignota.models.sources import load_source
    from ignota.policies.annealing import AnnealingConfig, population_annealing
    from ignota.policies.fsc_evaluation import fsc_value
    from ignota.policies.rollout import set_threads

    if args.max_states < 1:
        raise CLIError(f"--max-states must be at least 1, got {args.max_states}")
    if args.threads is not None:
        if args.threads < 1:
            raise CLIError(f"--threads must be at least 1, got {args.threads}")
        set_threads(args.threads)
    if args.checkpoint:
        check_writable(args.checkpoint)
    config = AnnealingConfig(
        population=args.population, proposals=args.proposals, episodes=args.episodes, max_states=args.max_states,
        cloning=args.cloning, jumping=args.jumping, gaps=args.gaps, initial_temperature=args.initial_temperature,
        final_temperature=args.final_temperature, cooling=args.cooling, max_steps=args.max_steps, tau=args.tau,
        gaps_step_size=args.gaps_step_size, acceptance=args.acceptance, max_iterations=args.max_iterations,
        reestimate=args.reestimate, cloning_source=args.cloning_source)
    config.validate()  # ValueError -> one line, exit status 2
    pomdp = load_source(args.source).to("cpu", torch.float64)
    if not args.quiet:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("ignota anneal: %(message)s"))
        logger = logging.getLogger("ignota.policies.annealing")
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    result = population_annealing(pomdp, config, torch.Generator().manual_seed(args.seed),
                                  checkpoint=args.checkpoint, progress=not args.quiet)
    best = result.population.member(result.best_index)
    with torch.no_grad():
        truncated = float(fsc_value(pomdp, best, horizon=args.max_steps))
        try:
            exact = float(fsc_value(pomdp, best))
            method = "linear solve"
        except ValueError:
            exact, method = truncated, f"{args.max_steps}-step backups (the linear system is singular)"
    out = result.to_json()
    out.update({
        "source": args.source,
        "best_exact_value": exact,
        "best_exact_value_method": method,
        "best_exact_value_truncated": truncated,
        "seed": args.seed,
        "config": dataclasses.asdict(config),
    })
    if args.json:
        print_json(out)
    else:
        print(f"{args.source}: best estimated return {out['best_estimated_return']:.3f} "
              f"(exact {exact:.3f}, {out['states']} states), mean {out['mean_estimated_return']:.3f}, "
              f"{out['iterations']} temperature steps ({out['stopped']}), {out['env_steps']:,} env steps, "
              f"{out['seconds']:.1f} s")
    return 0
