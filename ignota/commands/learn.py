"""``ignota learn EPISODES.jsonl --states K --method baum-welch|vbem [...]``: learn a POMDP from episodes.

Reads the JSONL that ``ignota simulate`` writes (actions and rewards optional: episodes without
actions are plain HMM data). Baum-Welch (thesis 6.3.2) returns the maximum-likelihood model
(with ``--prior-count C > 0``: add-C smoothing, the MAP model under Dirichlet(1 + C));
VBEM (6.3.3) returns a Dirichlet posterior under a symmetric Dirichlet(C) prior, written as its
posterior mean (``--point mean``, default) or its mode (``--point map``).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from ignota.commands import CLIError, add_common, check_writable
from ignota.models.atomic import STDOUT, resolve_target, write_output

if TYPE_CHECKING:
    from ignota.models.bayes_pomdp import EpisodeBatch

METHODS = ("baum-welch", "vbem")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "learn", help="learn a POMDP from episodes (Baum-Welch or variational Bayes)",
        description="Learn a POMDP with K hidden states from EPISODES.jsonl (the format `ignota simulate` writes: "
                    "lists observations, and optionally actions and rewards, per line). --method baum-welch gives "
                    "the maximum-likelihood model (thesis 6.3.2); --method vbem a Dirichlet posterior (6.3.3), "
                    "written as its posterior mean or (--point map) its mode. With rewards in the data the "
                    "written model's reward R[a, s] is the reward distributed over states by occupancy "
                    "(thesis 6.3.3, 'Incorporating Rewards'); without, zero. The .POMDP format cannot hold the "
                    "learned distribution of the first observation, which is dropped (a comment says so); "
                    "--save-result keeps the whole result.")
    p.add_argument("episodes", metavar="EPISODES.jsonl", help="episodes, one JSON object per line")
    p.add_argument("--states", type=int, required=True, metavar="K", help="number of hidden states")
    p.add_argument("--method", required=True, choices=METHODS, help="learning algorithm")
    p.add_argument("--iterations", type=int, default=100, metavar="N", help="at most N EM iterations (default 100)")
    p.add_argument("--tolerance", type=float, default=1e-6, metavar="X",
                   help="stop when the log-likelihood (Baum-Welch) or bound F (VBEM) rises by less than X (default 1e-6)")
    p.add_argument("--prior-count", type=float, default=None, metavar="C",
                   help="symmetric Dirichlet concentration for VBEM (default 1); add-C smoothing for Baum-Welch (default 0)")
    p.add_argument("--observations", choices=("auto", "shared", "per-action"), default="auto",
                   help="observation model: the thesis' action-free Z[s, o] (shared), O[a, s', o] with its own "
                        "first-observation row (per-action), or auto (default): with more than one action, fit "
                        "both and keep the one with the higher BIC (Baum-Welch: log-likelihood - (free "
                        "parameters / 2) ln(observations)) or the higher lower bound F (VBEM, an approximation "
                        "of the log evidence); with one action, shared. JSON key observation_model")
    p.add_argument("--rewards", choices=("observation", "occupancy", "none"), default=None,
                   help="how rewards in the data are used (thesis 6.3.3): as further observations emitted by "
                        "(s, a) with their own table (observation), distributed over states by occupancy "
                        "(occupancy, the default when the data have rewards), or ignored (none)")
    p.add_argument("--decode", action="store_true",
                   help="add the Viterbi path of each episode under the learned point model (JSON key decoded)")
    p.add_argument("--restarts", type=int, default=1, metavar="R", help="random initialisations, best kept (default 1)")
    p.add_argument("--point", choices=("mean", "map"), default="mean",
                   help="VBEM: write the posterior mean (default) or the posterior mode")
    p.add_argument("--discount", type=float, default=0.95, metavar="G", help="discount of the written model (default 0.95)")
    p.add_argument("--out", metavar="MODEL.POMDP",
                   help="write the learned point model as a .POMDP file ('-' for standard output)")
    p.add_argument("--checkpoint", metavar="FILE.npz", default=None,
                   help="write the run after every iteration (atomically); a rerun with the same data and settings "
                        "continues from it to the result an uninterrupted run gives (a larger --iterations "
                        "continues a run that stopped at its limit); needs --restarts 1. With --observations auto "
                        "and more than one action, the two observation models' runs go to FILE.shared.npz and "
                        "FILE.per-action.npz beside it"),
    p.add_argument("--save-result", metavar="RESULT.npz", default=None,
                   help="also write the whole result losslessly (VBEM: the full Dirichlet posterior with the "
                        "first-observation row and reward model; Baum-Welch: the point model, trace and counts) "
                        "as .npz, read back by ignota.inference.io.load_vbem / load_em")
    p.add_argument("--num-actions", type=int, default=None, metavar="A",
                   help="the number of actions: data outside 0..A-1 is an error (default: one more than the "
                        "largest action in the data)")
    p.add_argument("--num-observations", type=int, default=None, metavar="O",
                   help="the number of observations: data outside 0..O-1 is an error (default: one more than "
                        "the largest observation in the data)")
    add_common(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from ignota.cli import print_json
    from ignota.inference.baum_welch import baum_welch
    from ignota.inference.forward_backward import expected_counts
    from ignota.inference.vbem import vbem
    from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch

    if args.states < 1:
        raise CLIError(f"--states must be at least 1, got {args.states}")
    if args.iterations < 1:
        raise CLIError(f"--iterations must be at least 1, got {args.iterations}")
    if not math.isfinite(args.tolerance):
        raise CLIError(f"--tolerance must be a finite number, got {args.tolerance}")
    if args.restarts < 1:
        raise CLIError(f"--restarts must be at least 1, got {args.restarts}")
    if not 0.0 <= args.discount <= 1.0:
        raise CLIError(f"--discount must lie in [0, 1], got {args.discount}")
    count = args.prior_count
    if count is not None and (not math.isfinite(count) or count < 0 or (args.method == "vbem" and count == 0)):
        raise CLIError(f"--prior-count must be {'positive' if args.method == 'vbem' else 'non-negative'} and finite, got {count}")
    out = _output(args.out, args.json)
    saved = check_writable(args.save_result) if args.save_result else None
    if args.checkpoint:
        check_writable(args.checkpoint)
        if args.restarts != 1:
            raise CLIError("--checkpoint needs --restarts 1 (one random start)")
    for flag, value in (("--num-actions", args.num_actions), ("--num-observations", args.num_observations)):
        if value is not None and value < 1:
            raise CLIError(f"{flag} must be at least 1, got {value}")
    batch = EpisodeBatch.from_jsonl(args.episodes, num_observations=args.num_observations,
                                    num_actions=args.num_actions)
    tied = args.observations != "per-action"
    if args.rewards in ("observation", "occupancy") and batch.rewards is None:
        raise CLIError(f"--rewards {args.rewards} needs episodes with rewards; {args.episodes} has none")
    if args.rewards is None:
        rewards = "occupancy" if batch.rewards is not None else None
    else:
        rewards = None if args.rewards == "none" else args.rewards
    generator = torch.Generator().manual_seed(args.seed)
    S, A, O = args.states, batch.num_actions, batch.num_observations
    check_learning_memory(S, A, O, batch, tied=args.observations == "shared", rewards=rewards is not None)
    _note_unused_symbols(batch, args)  # (after the checks: an error stays one line)
    def log(iteration: int, value: float, restart: int = 0) -> None:
        # progress lines on stderr (stdout stays one JSON object with --json), every 10 iterations
        if (iteration + 1) % 10 == 0:
            print(f"ignota learn: start {restart + 1}, iteration {iteration + 1}: {value:.9g}", file=sys.stderr, flush=True)

    def fit(tied: bool, gen, checkpoint=args.checkpoint):
        """One observation model: (params, trace, iterations, converged, point, extra, reward, score, values)."""
        resume = {"seed": args.seed, "method": args.method}  # a checkpoint of another seed is refused
        if args.method == "baum-welch" and checkpoint:
            from ignota.inference.resumable import resumable_baum_welch

            res = resumable_baum_welch(batch, S, checkpoint, generator=gen, iterations=args.iterations,
                                       tolerance=args.tolerance, prior_count=0.0 if count is None else count,
                                       tied=tied, rewards=rewards, progress=lambda it, v: log(it, v), settings=resume)
        elif args.method == "baum-welch":
            res = baum_welch(batch, S, restarts=args.restarts, generator=gen, iterations=args.iterations,
                             tolerance=args.tolerance, prior_count=0.0 if count is None else count, tied=tied,
                             rewards=rewards, progress=lambda r, it, v: log(it, v, r))
        if args.method == "baum-welch":
            point = "maximum-likelihood" if not count else "map"
            score = res.log_likelihood - 0.5 * _free_parameters(res.params) * math.log(batch.num_steps)
            return (res.params, res.trace, res.iterations, res.converged, point, {"restarts": res.restarts},
                    res.reward_function, score, res.reward_values, res)
        K = 0 if rewards != "observation" else int(batch.reward_values().numel())
        prior = DirichletPrior.uniform(S, A, O, count=1.0 if count is None else count, tied=tied, num_rewards=K)
        if checkpoint:
            from ignota.inference.resumable import resumable_vbem

            res = resumable_vbem(batch, prior, checkpoint, generator=gen, iterations=args.iterations,
                                 tolerance=args.tolerance, rewards=rewards, progress=lambda it, v: log(it, v),
                                 settings=resume)
        else:
            res = vbem(batch, prior, generator=gen, iterations=args.iterations, tolerance=args.tolerance,
                       rewards=rewards, restarts=args.restarts,
                       progress=lambda it, v, restart=0: log(it, v, restart))
        params = res.posterior_mean() if args.point == "mean" else res.map_model()
        point = "posterior-mean" if args.point == "mean" else "posterior-mode"
        return (params, res.trace, res.iterations, res.converged, point,
                {"lower_bound": res.final_bound, "restarts": res.restarts},
                res.reward_function, res.final_bound, res.reward_values, res)

    start = time.perf_counter()
    choice = None
    if args.observations == "auto" and A > 1:
        # both observation models from the same seed; the criterion is said in --help and in the JSON;
        # with --checkpoint, each model's run has its own file beside the one named
        fits = {name: fit(name == "shared", torch.Generator().manual_seed(args.seed),
                          _model_checkpoint(args.checkpoint, name))
                for name in ("shared", "per-action")}
        observation_model = max(fits, key=lambda name: fits[name][7])
        choice = {"criterion": "bic" if args.method == "baum-welch" else "lower_bound",
                  **{name: f[7] for name, f in fits.items()}}
        fitted = fits[observation_model]
    else:
        observation_model = "per-action" if args.observations == "per-action" else "shared"
        fitted = fit(observation_model == "shared", generator)
    params, trace, iterations, converged, point, extra, reward, _, values, result = fitted
    seconds = time.perf_counter() - start
    symbols = batch.reward_symbols(values) if params.reward is not None else None
    if args.method == "baum-welch" and not args.checkpoint:
        log_likelihood = float(result.log_likelihood)  # baum_welch's final E-step on these params
    else:
        log_likelihood = float(expected_counts(params, batch, symbols).log_likelihood)
    if out is not None:
        from ignota.models.pomdp_file import write_pomdp

        pomdp = params.to_pomdp(reward=reward, discount=args.discount, name=f"learned-{args.method}")
        if out == STDOUT:
            from ignota.models.pomdp_file import format_pomdp

            write_output(STDOUT, format_pomdp(pomdp, allow_lossy=True))
        else:
            write_pomdp(pomdp, out, allow_lossy=True)
    summary = {
        "method": args.method,
        "states": S,
        "actions": A,
        "observations": O,
        "episodes": batch.num_episodes,
        "steps": batch.num_steps,
        "trace": trace,
        "log_likelihood": log_likelihood,
        "iterations": iterations,
        "converged": converged,
        "seconds": seconds,
        "point_model": point,
        "reward_function": None if reward is None else reward.tolist(),
        "out": None if out is None else str(out),
        "observation_model": observation_model,
        "observation_model_choice": choice,
        "rewards": rewards or "none",
        **extra,
    }
    if args.checkpoint:
        summary["checkpoint"] = str(args.checkpoint)
    if saved is not None:
        from ignota.inference.io import save_em, save_vbem

        (save_em if args.method == "baum-welch" else save_vbem)(result, saved)
        summary["saved_result"] = str(saved)
    if args.decode:
        from ignota.inference.viterbi import decode

        paths, _ = decode(params, batch, symbols)
        summary["decoded"] = [paths[b, :n].tolist() for b, n in enumerate(batch.lengths.tolist())]
    if args.json:
        print_json(summary)
    else:
        what = "log-likelihood" if args.method == "baum-welch" else "lower bound F"
        print(f"{args.method}: {iterations} iterations in {seconds:.2f} s ({'converged' if converged else 'not converged'}), "
              f"{what} {trace[-1]:.6g}; log-likelihood of the {point} model {log_likelihood:.6g}",
              file=sys.stderr if out == STDOUT else sys.stdout)  # with --out -, stdout holds the model
        if choice is not None:
            print(f"observation model: {observation_model} (higher {choice['criterion']}: shared {choice['shared']:.6g}, "
                  f"per-action {choice['per-action']:.6g})", file=sys.stderr if out == STDOUT else sys.stdout)
        if out is not None and out != STDOUT:
            print(f"wrote {out}")
    return 0


def _free_parameters(params) -> int:
    """The number of free parameters of a point model (each row of K probabilities has K - 1)."""
    return sum(int(v[..., :-1].numel()) for v in params.tables().values())


def _output(path: str | None, as_json: bool):
    """``--out`` checked before any work starts: None, ``"-"`` (standard output) or a Path."""
    if path is None:
        return None
    if path == STDOUT:
        if as_json:
            raise CLIError("--out - and --json both write standard output: give --out a file, or drop --json")
        return STDOUT
    out = check_writable(path)
    resolve_target(out)  # a device or FIFO is refused here
    return out


def check_learning_memory(S: int, A: int, O: int, batch: EpisodeBatch, *, tied: bool, rewards: bool) -> None:
    """Refuse (one line, before allocating) a problem whose estimated float64 working set is over
    the memory limit: the model's tables (transition A*S*S, observation (A+1)*S*O, initial S,
    reward A*S*K) held about six times over (parameters, expected counts, prior, posterior, the
    best restart, E-step weights), plus the forward-backward arrays (likelihood, alpha, beta,
    gamma: 4*T*B*S) and one step's gathered transitions B*S*S."""
    from ignota.models.limits import check_memory

    B, T = batch.num_episodes, batch.max_length
    K = 1
    if rewards:
        K = int(batch.reward_values().numel())
    observation = (S if tied else (A + 1) * S) * O
    tables = A * S * S + observation + S + (A * S * K if rewards else 0)
    estimate = 8 * (6 * tables + 4 * T * B * S + B * S * S)
    check_memory(estimate, f"learning with states={S}, actions={A}, observations={O}"
                           f"{f', reward values={K}' if rewards else ''} on {B} episodes of up to {T} steps")


def _note_unused_symbols(batch, args) -> None:
    """A counts inferred from the largest symbol (no --num-actions / --num-observations) that
    includes symbols the data never uses is said on stderr: action 99 alone means 100 actions."""
    import torch

    for what, flag, given, count, values in (
            ("actions", "--num-actions", args.num_actions, batch.num_actions, batch.actions[batch.action_mask]),
            ("observations", "--num-observations", args.num_observations, batch.num_observations,
             batch.observations[batch.mask])):
        if given is None and values.numel():
            used = int(torch.unique(values).numel())
            if used < count:
                print(f"ignota learn: note: {count} {what} inferred from the largest value in the data, "
                      f"{count - used} of them never occur; pass {flag} to state the count", file=sys.stderr)


def _model_checkpoint(checkpoint: str | None, name: str) -> Path | None:
    """The checkpoint of one observation model's run under ``--observations auto``: ``FILE.npz``
    becomes ``FILE.shared.npz`` or ``FILE.per-action.npz`` in the same folder (None stays None)."""
    if not checkpoint:
        return None
    path = Path(checkpoint)
    return path.with_name(f"{path.stem}.{name}{path.suffix}")
