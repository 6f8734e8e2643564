"""The command line's reference page, generated from the argument parsers.

``python -m ignota.cli_reference`` prints the page; ``python -m ignota.cli_reference --write``
rewrites ``docs/cli.md``; ``--check`` exits with status 1 when the page on disk is stale.
Every subcommand, positional argument and option (with its default and choices) is read from
:func:`ignota.cli.build_parser`, so the page cannot list an option the parser lacks. The JSON
keys each subcommand prints with ``--json`` cannot be read from a parser: they are written down
in :data:`JSON_KEYS` below, and ``tests/test_cli_reference.py`` runs each subcommand and fails
when a printed key is missing from the table (or a documented key is never printed). Adding a
key to a subcommand's output means adding a line here and regenerating the page.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: Where the page lives, relative to the repository root.
PAGE = Path("docs") / "cli.md"

#: ``{subcommand: {key: meaning}}``: the keys of the one JSON object each subcommand prints with
#: ``--json`` (``a[].b`` is key ``b`` of each element of list ``a``). A meaning that starts with
#: "only" names when the key is present; every other key is always present.
JSON_KEYS: dict[str, dict[str, str]] = {
    "worlds": {
        "worlds": "list of the built-in worlds, in `ignota worlds` order",
        "worlds[].name": "the world's name (a SOURCE for the other subcommands)",
        "worlds[].states": "number of states S",
        "worlds[].actions": "number of actions A",
        "worlds[].observations": "number of observations O",
        "worlds[].discount": "discount factor",
        "worlds[].description": "one line describing the world",
    },
    "info": {
        "name": "the model's name",
        "states": "number of states S",
        "actions": "number of actions A",
        "observations": "number of observations O",
        "discount": "discount factor",
        "terminal_states": "number of terminal states (episodes end on entering one)",
        "transition_density": "fraction of nonzero entries of transition[a, s, s']",
        "sparse": "true when the model's transition or observation is held sparse (large sparse files; planners then never form the dense (A, O, S, S) tensors)",
        "reward_range": "[min, max] of the reward tensor",
        "reward_depends_on_outcome": "true when the reward depends on the next state or the observation",
        "initial_support": "number of states with nonzero initial belief",
        "state_names": "the first 20 state names",
        "action_names": "every action name",
        "observation_names": "the first 20 observation names",
    },
    "solve": {
        "source": "SOURCE as given",
        "method": "the planner (--method)",
        "lower": "lower bound on V*(b0) (or on the H-step value with --horizon); see `ignota solve --help`",
        "upper": "upper bound on V*(b0) (or on the H-step value with --horizon)",
        "seconds": "wall-clock time of the solve",
        "converged": "hsvi: the gap target was met; exact, value-iteration: the Bellman residual fell below "
                     "--epsilon (always true with --horizon)",
        "alpha_vectors": "number of lower-bound alpha vectors (what --out writes)",
        "discount": "the model's discount factor",
        "iterations": "only with --method value-iteration: MDP value iteration sweeps (or --horizon)",
        "mdp_solver": "only with --method value-iteration and no --horizon: how the MDP was solved "
                      "(policy iteration or value iteration)",
        "mdp_residual": "only with --method value-iteration and no --horizon: the MDP solution's last Bellman residual",
        "epochs": "only with --method exact: value iteration epochs run",
        "residual": "only with --method exact: the last epoch's Bellman residual",
        "value": "only with --method exact: V_t(b0) of the last complete epoch's alpha vectors",
        "tolerance": "only with --method exact: the pruning tolerance (--tolerance)",
        "stopped_by": "only with --method exact: converged, horizon, time limit or max epochs",
        "interrupted": "only with --method exact: the time limit (or memory cap) stopped an epoch, which was dropped",
        "trials": "only with --method hsvi: HSVI trials run",
        "upper_points": "only with --method hsvi: belief points in the sawtooth upper bound",
        "gap_target": "only with --method hsvi: --gap",
        "time_limit": "only with --method hsvi or --time-limit: the time limit used (seconds; null with "
                      "--max-trials alone)",
        "max_trials": "only with --max-trials (--method hsvi): the trial budget",
        "out": "only with --out: the .alpha file written",
        "checkpoint": "only with --checkpoint (--method exact or hsvi): the checkpoint file, written after every "
                      "epoch (exact) or every 10 trials and at the end (hsvi)",
    },
    "anneal": {
        "best_estimated_return": "the best member's estimated return (mean of --episodes episodes)",
        "worst_estimated_return": "the worst member's estimated return",
        "mean_estimated_return": "mean estimated return over the population",
        "sd_estimated_return": "standard deviation of the estimated returns over the population",
        "estimated_returns": "every member's estimated return, in population order",
        "sizes": "every member's number of controller states",
        "states": "the best member's number of controller states",
        "env_steps": "environment steps simulated in the whole run",
        "seconds": "wall-clock time of the run",
        "iterations": "temperature steps run",
        "stopped": "why the run stopped (final temperature reached, --max-iterations, ...)",
        "source": "SOURCE as given",
        "task": "goal (terminal states end episodes), discounted, or environment (a gym: source, only sampled)",
        "engine": "fast (the compiled engine on the tabular model) or general (any gymnasium environment)",
        "best_exact_value": "the best member's exact value without the step limit (a linear solve; the truncated "
                            "value when the controller can loop forever in an undiscounted task); null without a "
                            "tabular model",
        "best_exact_value_method": "how best_exact_value was computed",
        "best_exact_value_truncated": "the best member's value over --max-steps steps",
        "seed": "--seed",
        "config": "the AnnealingConfig the run used (every field, by name)",
        "policy_file": "only with --out: the best controller's ignota FSC file",
        "policy_graph_file": "only with --out: the pomdp-solve .pg file beside it when the controller is "
                             "deterministic, else null",
    },
    "learn": {
        "method": "baum-welch or vbem (--method)",
        "states": "number of hidden states K (--states)",
        "actions": "number of actions in the data",
        "observations": "number of observations in the data",
        "episodes": "number of episodes read",
        "steps": "number of observations read, over all episodes",
        "trace": "log-likelihood (baum-welch) or lower bound F (vbem) after each iteration of the best start",
        "log_likelihood": "log-likelihood of the data under the point model written",
        "iterations": "EM iterations run",
        "converged": "the last rise was below --tolerance",
        "seconds": "wall-clock time of learning",
        "point_model": "which point model: maximum-likelihood, map, posterior-mean or posterior-mode",
        "reward_function": "learned R[a, s] (reward spread over states by occupancy), or null without rewards",
        "out": "the .POMDP file written, or null without --out",
        "observation_model": "the observation model learned: shared (Z[s, o]) or per-action (O[a, s', o])",
        "observation_model_choice": "with --observations auto and more than one action: the criterion (bic or "
                                    "lower_bound) and each model's score; otherwise null",
        "rewards": "how rewards were used: observation, occupancy or none",
        "restarts": "the final log-likelihood (baum-welch) or bound F (vbem) of each random initialisation",
        "lower_bound": "only with --method vbem: the final variational lower bound F",
        "decoded": "only with --decode: the Viterbi state path of each episode under the point model",
        "saved_result": "only with --save-result: the .npz file holding the whole result",
        "checkpoint": "only with --checkpoint: the checkpoint file, written after every iteration",
    },
    "map": {
        "model": "itm or ptm (--model)",
        "iterations": "Gibbs sweeps recorded",
        "distinct_samples": "distinct maps among the samples, up to relabelling",
        "distinct_assignments": "distinct labelled assignments among the samples (labels count)",
        "log_likelihood_variance": "variance of log p(x | z) over the samples",
        "places_histogram": "{number of places: number of samples}",
        "best_index": "index of the sample of highest log joint",
        "best_places": "the best sample's place of each observation (canonical labels)",
        "best_num_places": "number of places in the best sample",
        "best_log_joint": "log p(x, z) of the best sample",
        "best_edge_probabilities": "the best map's edge probabilities between places",
        "best_adjusted_rand_index": "adjusted Rand index of the best sample against the truth, or null",
        "mean_adjusted_rand_index": "mean adjusted Rand index over the samples, or null",
        "seconds": "wall-clock time of sampling",
        "chains": "number of independent chains (--chains), pooled in the summary",
        "r_hat": "split R-hat of each trace over the chains (null with one chain's too-short trace)",
        "effective_samples": "effective sample size of each trace",
        "dataset": "the data set's name",
        "observations": "number of observations T",
        "true_places": "number of places in the ground truth, or null",
        "matcher": "robot logs: the scan matcher used (idc, correlative); null for other data sets",
        "laser_scale": "robot logs: the laser model's scale rule (mean, std, rms) or number; null otherwise",
        "odometry_prior": "robot logs: the odometry prior used (the walk's default unless --odometry-prior); null otherwise",
        "figures": "only with --out: the figures written",
        "graphml": "only with --out: the best map as GraphML (null without networkx, the graph extra)",
        "checkpoint": "only with --checkpoint: the checkpoint file, written every 100 sweeps",
    },
}


def _default(action: argparse.Action) -> str:
    if action.required:
        return "required"
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        return "off" if action.default is False else "on"
    if action.default is None or action.default is argparse.SUPPRESS:
        return "—"
    return f"`{action.default}`"


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _name(action: argparse.Action) -> str:
    if not action.option_strings:
        return f"`{action.metavar or action.dest}`"
    metavar = ""
    if action.nargs != 0:
        if action.choices is not None and action.metavar is None:
            metavar = " {" + ",".join(map(str, action.choices)) + "}"
        else:
            metavar = f" {action.metavar or action.dest.upper()}"
    return ", ".join(f"`{s}{metavar}`" for s in action.option_strings)


def _usage(parser: argparse.ArgumentParser) -> str:
    # a fixed width, so the page does not depend on the terminal it was generated in
    formatter = argparse.HelpFormatter(prog=parser.prog, width=100)
    formatter.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups)
    return formatter.format_help().strip()


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """``{name: subparser}`` in the order ``ignota --help`` lists them."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    """A (sub)parser's arguments, without ``--help``."""
    return [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]


def generate(parser: argparse.ArgumentParser | None = None) -> str:
    """The reference page (Markdown) for ``parser`` (default: :func:`ignota.cli.build_parser`)."""
    from ignota import __version__
    from ignota.cli import build_parser

    parser = build_parser() if parser is None else parser
    subs = subcommands(parser)
    unknown = sorted(set(JSON_KEYS) - set(subs))
    if unknown:
        raise ValueError(f"JSON_KEYS documents subcommands the parser lacks: {unknown}")
    lines = [
        "# Command-line reference",
        "",
        f"<!-- generated by `python -m ignota.cli_reference --write` (ignota {__version__}) from the argument "
        "parsers and ignota/cli_reference.py's JSON_KEYS; do not edit by hand -->",
        "",
        "This page is the command line's contract: subcommands, options and JSON keys are added, never renamed "
        "or removed. `tests/test_cli_reference.py` fails when it and the parsers disagree.",
        "",
        "```",
        _usage(parser),
        "```",
        "",
        "`ignota --version` prints the version. User errors print one line on stderr and exit with status 2.",
        "",
        "| subcommand | what it does |",
        "|---|---|",
    ]
    helps = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
    for name in subs:
        lines.append(f"| [`{name}`](#ignota-{name}) | {_cell(helps.get(name, ''))} |")
    for name, sub in subs.items():
        lines += ["", f"## ignota {name}", "", "```", _usage(sub), "```", ""]
        if sub.description:
            lines += [_cell(sub.description), ""]
        lines += ["| argument | default | choices | meaning |", "|---|---|---|---|"]
        for action in options(sub):
            choices = ", ".join(f"`{c}`" for c in action.choices) if action.choices is not None else ""
            lines.append(f"| {_name(action)} | {_default(action)} | {choices} | {_cell(action.help or '')} |")
        keys = JSON_KEYS.get(name)
        lines.append("")
        if keys is None:
            lines.append("This subcommand prints no JSON.")
        else:
            lines += [f"JSON keys (`ignota {name} --json`, one object on one line of stdout):", "",
                      "| key | meaning |", "|---|---|"]
            lines += [f"| `{key}` | {_cell(meaning)} |" for key, meaning in keys.items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ignota.cli_reference", description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help=f"rewrite {PAGE} (from the repository root)")
    ap.add_argument("--check", action="store_true", help=f"exit 1 when {PAGE} differs from the parsers")
    ap.add_argument("--root", default=".", help="repository root (default: the current folder)")
    args = ap.parse_args(argv)
    page = generate()
    path = Path(args.root) / PAGE
    if args.check:
        current = path.read_text() if path.exists() else ""
        if current != page:
            print(f"{path} is stale: run python -m ignota.cli_reference --write", file=sys.stderr)
            return 1
        return 0
    if args.write:
        from ignota.models.atomic import write_text_atomic

        write_text_atomic(path, page)
        return 0
    sys.stdout.write(page)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
