"""``ignota anneal SOURCE``: one population simulated annealing run (thesis 5.3, Algorithm 5.1)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys

from ignota.commands import CLIError, add_common, check_writable


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "anneal", help="population simulated annealing over finite state controllers (thesis ch. 5)",
        description="Run population simulated annealing (thesis Algorithm 5.1, operators of Table 5.1) on SOURCE "
                    "with the thesis' defaults (5.5). Episodes end at a terminal state or after --max-steps steps; a "
                    "task without terminal states runs as a discounted task (its discount, --max-steps as the "
                    "horizon). One line per temperature step goes to stderr (temperature, acceptance rate, best and "
                    "mean estimated return). Exact values of the best member (known models only): "
                    "best_exact_value_truncated is the value of episodes cut at --max-steps steps, what the run's "
                    "estimates measure (the tables use it); best_exact_value is the value without the step limit "
                    "(the linear solve; for an undiscounted task whose best controller can loop forever it is the "
                    "truncated value, and best_exact_value_method says so). Both are null for a gym: source "
                    "without a tabular model.")
    p.add_argument("source", metavar="SOURCE",
                   help="built-in world name, path to a .POMDP file, or gym:ID, a registered gymnasium environment "
                        "with Discrete observation and action spaces (e.g. gym:FrozenLake-v1), searched through "
                        "the general rollout path unless it exposes its tabular model")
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
    p.add_argument("--acceptance", choices=("text", "metropolis", "printed"), default="text",
                   help="worse proposals accepted with min(1, temp/|d|) (text of 5.3.3, default), exp(d/temp) "
                        "(metropolis) or min(1, exp(d)/temp) (the formula as printed in 5.3.3)")
    p.add_argument("--gaps-update", choices=("batch", "episode"), default="episode",
                   help="a GAPS proposal steps after every episode (eq. 4.16-4.17 per episode; default) or once "
                        "along the average over its episodes (batch)")
    p.add_argument("--discount", type=float, default=None, metavar="G",
                   help="discount of a gym: source without a tabular model (default 1)")
    p.add_argument("--out", metavar="FILE",
                   help="write the best controller to FILE as an ignota FSC file (JSON keeping its stochastic "
                        "weights; read by 'ignota simulate --policy FILE'), and beside it FILE's name with .pg, "
                        "pomdp-solve's policy graph, when the controller is deterministic")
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


GYM_PREFIX = "gym:"


def _load(source: str):
    """(world for the search, tabular model or None, description of the task)."""
    if source.startswith(GYM_PREFIX):
        import gymnasium

        from ignota.policies.rollout import _check_discrete, tabular_model

        ident = source[len(GYM_PREFIX):]
        try:
            env = gymnasium.make(ident)
        except gymnasium.error.Error as error:
            raise CLIError(f"SOURCE {source}: {error}") from None
        try:
            _check_discrete(env)
        except ValueError as error:
            raise CLIError(f"SOURCE {source}: {error}") from None
        model = tabular_model(env)
        if model is not None:
            import torch

            model = model.to("cpu", torch.float64)
        return env, model
    import torch

    from ignota.models.sources import load_source

    pomdp = load_source(source).to("cpu", torch.float64)
    return pomdp, pomdp


def _exact_values(pomdp, best, max_steps: int) -> tuple[float, str, float]:
    import torch

    from ignota.policies.fsc_evaluation import fsc_value

    with torch.no_grad():
        truncated = float(fsc_value(pomdp, best, horizon=max_steps))
        try:
            exact = float(fsc_value(pomdp, best))
            method = "linear solve"
        except ValueError:
            exact = truncated
            method = (f"{max_steps}-step backups (undiscounted and the controller can loop forever without "
                      "reaching a terminal state, so only the truncated value exists)")
    return exact, method, truncated


def _write_policy(best, path: str, metadata: dict) -> tuple[str, str | None]:
    from pathlib import Path

    from ignota.policies.policy_files import write_fsc

    out = Path(path)
    write_fsc(best, out, metadata)
    pg = None
    if best.is_deterministic():
        pg_path = out.with_suffix(".pg")
        if pg_path != out:
            best.to_pg(pg_path)
            pg = str(pg_path)
    return str(out), pg


def run(args: argparse.Namespace) -> int:
    import torch

    from ignota.cli import print_json
    from ignota.policies.annealing import AnnealingConfig, population_annealing
    from ignota.policies.rollout import set_threads

    if args.max_states < 1:
        raise CLIError(f"--max-states must be at least 1, got {args.max_states}")
    if args.threads is not None:
        if args.threads < 1:
            raise CLIError(f"--threads must be at least 1, got {args.threads}")
        set_threads(args.threads)
    if args.checkpoint:
        check_writable(args.checkpoint)
    if args.out:
        check_writable(args.out)
    if args.discount is not None and not 0.0 < args.discount <= 1.0:
        raise CLIError(f"--discount must lie in (0, 1], got {args.discount}")
    config = AnnealingConfig(
        population=args.population, proposals=args.proposals, episodes=args.episodes, max_states=args.max_states,
        cloning=args.cloning, jumping=args.jumping, gaps=args.gaps, initial_temperature=args.initial_temperature,
        final_temperature=args.final_temperature, cooling=args.cooling, max_steps=args.max_steps, tau=args.tau,
        gaps_step_size=args.gaps_step_size, acceptance=args.acceptance, max_iterations=args.max_iterations,
        reestimate=args.reestimate, cloning_source=args.cloning_source, gaps_update=args.gaps_update)
    config.validate()  # ValueError -> one line, exit status 2
    world, pomdp = _load(args.source)
    if not args.quiet:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("ignota anneal: %(message)s"))
        logger = logging.getLogger("ignota.policies.annealing")
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    result = population_annealing(world, config, torch.Generator().manual_seed(args.seed),
                                  checkpoint=args.checkpoint, progress=not args.quiet, discount=args.discount)
    best = result.population.member(result.best_index)
    if pomdp is not None:
        exact, method, truncated = _exact_values(pomdp, best, result.config.max_steps)
        task = "goal" if bool(pomdp.terminal.any()) else "discounted"
    else:
        exact = truncated = None
        method = "none (no tabular model: the environment is only sampled)"
        task = "environment"
    out = result.to_json()
    out.update({
        "source": args.source,
        "task": task,
        "best_exact_value": exact,
        "best_exact_value_method": method,
        "best_exact_value_truncated": truncated,
        "seed": args.seed,
        "config": dataclasses.asdict(config),
        "engine": "general" if pomdp is None else "fast",
    })
    if args.out:
        out["policy_file"], out["policy_graph_file"] = _write_policy(
            best, args.out, {"source": args.source, "seed": args.seed, "best_estimated_return": out["best_estimated_return"],
                             "best_exact_value_truncated": truncated, "max_steps": result.config.max_steps})
    if args.json:
        print_json(out)
    else:
        shown = "no model" if truncated is None else f"exact {truncated:.3f} over {result.config.max_steps} steps"
        print(f"{args.source}: best estimated return {out['best_estimated_return']:.3f} "
              f"({shown}, {out['states']} states), mean {out['mean_estimated_return']:.3f}, "
              f"{out['iterations']} temperature steps ({out['stopped']}), {out['env_steps']:,} env steps, "
              f"{out['seconds']:.1f} s")
    return 0
