"""``ignota solve SOURCE --method value-iteration|exact|hsvi [--gap G] [--time-limit SECONDS]
[--horizon H] [--json] [--out FILE.alpha]``: bounds on V(b0) from a planner (thesis 2.4-2.6).

What ``lower`` and ``upper`` mean (both bound the optimal V*(b0), or the optimal
``H``-step value with ``--horizon``):

- ``hsvi``: HSVI's lower (alpha vectors) and upper (sawtooth) bounds when it stopped.
- ``exact``: exact value iteration, ``V_t(b0) -/+ (gamma r + e) / (1 - gamma)`` with ``r`` the
  last epoch's Bellman residual and ``e = 2 |O| tolerance`` what pruning with ``--tolerance``
  may lose per epoch, converged or not (``--epsilon`` only decides when to stop); without
  ``--checkpoint`` the iteration starts from the blind policies' vectors (below), a lower bound
  on V*, so every ``V_t`` is one too and ``lower`` is ``V_t(b0)`` itself; with
  ``--horizon`` and all its epochs run, ``[V_H(b0), V_H(b0) + e sum_k gamma^k]``. The
  ``--time-limit`` is checked inside an epoch (an unfinished epoch is dropped). Both ends are
  then clipped to the ``value-iteration`` bracket below, which is also what a run stopped in
  its first epoch reports.
- ``value-iteration``: ``upper`` is the MDP value ``sum_s b0(s) V_MDP(s)`` (full observability
  can only help) plus the margin of its actual Bellman residual (``r / (1 - gamma)``, converged
  or not; value iteration, and policy iteration where value iteration would not converge in
  10,000 backups, e.g. at discount 0.99999); ``lower`` is the best blind policy ("always do
  a", the value of a policy that ignores observations), exact at ``b0``. ``--out`` writes the
  blind policies' vectors.

Non-finite bounds are printed as ``null`` in ``--json`` (strict JSON), with a warning on stderr.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from ignota.commands import CLIError, add_common, check_writable

METHODS = ("value-iteration", "exact", "hsvi")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("solve", help="plan in a known POMDP: bounds on V(b0)",
                       description="Solve SOURCE with MDP value iteration, exact POMDP value iteration "
                                   "(incremental pruning) or HSVI, and report bounds on the value of the "
                                   "initial belief. HSVI prints its bounds against time on stderr.")
    p.add_argument("source", metavar="SOURCE", help="built-in world name or path to a .POMDP or .pomdpx file")
    p.add_argument("--method", choices=METHODS, default="hsvi", help="planner (default hsvi)")
    p.add_argument("--gap", type=float, default=0.01, metavar="G",
                   help="hsvi: stop when upper - lower <= G at b0 (default 0.01)")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="stop after this many seconds, setup included; checked inside HSVI trials and exact-VI "
                        "epochs, and the bounds printed stay true (default: 60 for hsvi, none otherwise)")
    p.add_argument("--max-trials", type=int, default=None, metavar="N",
                   help="hsvi: stop after N trials; given without --time-limit, no wall-clock limit applies, so "
                        "the same input gives the same bounds on any machine (default: no trial budget)")
    p.add_argument("--horizon", type=int, default=None, metavar="H",
                   help="exact, value-iteration: the H-step value instead of the infinite-horizon one")
    p.add_argument("--epsilon", type=float, default=1e-6, metavar="E",
                   help="exact, value-iteration: stop when the Bellman residual is below E (default 1e-6)")
    p.add_argument("--tolerance", type=float, default=1e-9, metavar="D",
                   help="exact: pruning tolerance (keep a vector only where it beats the others by more than D; "
                        "larger is faster, and the bounds widen by at most 2 |O| D / (1 - gamma); default 1e-9)")
    p.add_argument("--out", default=None, metavar="FILE.alpha",
                   help="write the lower-bound alpha vectors in pomdp-solve's .alpha format")
    p.add_argument("--checkpoint", default=None, metavar="FILE.npz",
                   help="exact: write the value function after every epoch; hsvi: write both bounds and the trial "
                        "count every 10 trials and at the end (atomically, both); a rerun with the same model and "
                        "settings continues from it to the result an uninterrupted run gives (hsvi: with the same "
                        "--max-trials, which counts the trials of every run)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    add_common(p, seed=False)
    p.set_defaults(func=run)


def _check(args) -> None:
    if not args.gap > 0:
        raise CLIError(f"--gap must be positive, got {args.gap}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise CLIError(f"--time-limit must be positive, got {args.time_limit}")
    if args.max_trials is not None and args.max_trials < 1:
        raise CLIError(f"--max-trials must be positive, got {args.max_trials}")
    if args.max_trials is not None and args.method != "hsvi":
        raise CLIError("--max-trials applies to --method hsvi")
    if args.horizon is not None and args.horizon < 0:
        raise CLIError(f"--horizon must be non-negative, got {args.horizon}")
    if args.horizon is not None and args.method == "hsvi":
        raise CLIError("--horizon applies to --method exact and value-iteration, not hsvi")
    if not args.epsilon > 0:
        raise CLIError(f"--epsilon must be positive, got {args.epsilon}")
    if not (args.tolerance >= 0 and math.isfinite(args.tolerance)):
        raise CLIError(f"--tolerance must be a non-negative number, got {args.tolerance}")


def _blind(pomdp, horizon: int | None):
    """Blind-policy alpha vectors ``(A, S)``: infinite horizon, or ``horizon`` steps."""
    import torch

    from ignota.policies.alpha_vectors import AlphaVectors
    from ignota.policies.belief_mdp import BeliefMDP
    from ignota.policies.hsvi import blind_lower_bound

    model = BeliefMDP.from_pomdp(pomdp)
    if horizon is None:
        return blind_lower_bound(model)
    v = torch.zeros_like(model.reward)
    for _ in range(horizon):
        v = model.reward + model.discount * torch.bmm(model.live_transition, v.unsqueeze(-1)).squeeze(-1)
    return AlphaVectors(v, torch.arange(model.num_actions))


def _mdp_upper(pomdp, horizon: int | None, epsilon: float) -> tuple[float, bool, dict]:
    """An upper bound on V*(b0) from the underlying MDP: ``(value, converged, info)``."""
    import torch

    from ignota.policies.value_iteration import (mdp_upper_margin, one_value_iteration, policy_iteration,
                                                 value_iteration)

    b0 = pomdp.initial_belief
    if horizon is not None:
        v = torch.zeros(pomdp.num_states, dtype=pomdp.dtype)
        for _ in range(horizon):
            _, v, _ = one_value_iteration(pomdp.transition, pomdp.expected_reward, v, pomdp.discount, pomdp.terminal)
        return float(b0 @ v), True, {"iterations": horizon}
    if pomdp.discount < 1 and pomdp.num_states <= 4000:  # exact, whatever the discount
        mdp, solver = policy_iteration(pomdp), "policy iteration"
    else:
        mdp = value_iteration(pomdp, epsilon=epsilon, max_iterations=100_000, raise_on_failure=False)
        solver = "value iteration"
    upper = float(b0 @ mdp.values) + mdp_upper_margin(mdp)
    return upper, bool(mdp.converged), {"iterations": mdp.iterations, "mdp_solver": solver,
                                        "mdp_residual": mdp.residual}


def _finite_or_null(summary: dict) -> dict:
    """``summary`` with non-finite floats (at any depth) replaced by ``None``, warning once on
    stderr (strict JSON has no NaN or Infinity)."""
    bad: list[str] = []

    def clean(value, key):
        if isinstance(value, float) and not math.isfinite(value):
            bad.append(key)
            return None
        if isinstance(value, dict):
            return {k: clean(v, k) for k, v in value.items()}
        if isinstance(value, list):
            return [clean(v, key) for v in value]
        return value

    out = clean(summary, "")
    if bad:
        print(f"ignota solve: warning: non-finite {', '.join(sorted(set(bad)))} printed as null", file=sys.stderr)
    return out


def run(args: argparse.Namespace) -> int:
    import torch

    from ignota.cli import print_json
    from ignota.models.sources import load_source

    _check(args)
    out = check_writable(args.out) if args.out else None
    if args.checkpoint:
        if args.method not in ("exact", "hsvi"):
            raise CLIError("--checkpoint applies to --method exact and hsvi")
        check_writable(args.checkpoint)
    pomdp = load_source(args.source).to(dtype=torch.float64)  # planning in double precision
    torch.set_num_threads(1)  # small tensors: the thread pool only adds latency
    b0 = pomdp.initial_belief
    if args.method == "hsvi":  # imported before the clock starts, as the model was read
        from ignota.policies.hsvi import hsvi
    start = time.perf_counter()
    info: dict = {}
    if args.method == "hsvi":
        if not 0 < pomdp.discount < 1:
            raise CLIError(f"hsvi needs a discount in (0, 1); {args.source} has {pomdp.discount}")
        # a trial budget alone means no wall-clock limit (reproducible); otherwise 60 s by default
        limit = args.time_limit if args.time_limit is not None or args.max_trials is not None else 60.0
        if args.checkpoint:
            from ignota.policies.hsvi_checkpoint import resumable_hsvi

            result = resumable_hsvi(pomdp, args.checkpoint, gap=args.gap, time_limit=limit, max_trials=args.max_trials,
                                    progress=not args.quiet)
        else:
            result = hsvi(pomdp, gap=args.gap, time_limit=limit, max_trials=args.max_trials, progress=not args.quiet)
        lower, upper, converged, alpha = result.lower, result.upper, result.converged, result.alpha
        info = {"trials": result.trials, "upper_points": result.upper_points, "gap_target": args.gap,
                "time_limit": limit}
        if args.max_trials is not None:
            info["max_trials"] = args.max_trials
        if args.checkpoint:
            info["checkpoint"] = str(args.checkpoint)
    elif args.method == "exact":
        from ignota.policies.exact_value_iteration import exact_value_iteration

        if args.horizon is None and pomdp.discount >= 1:
            raise CLIError(f"{args.source} is undiscounted: exact value iteration needs --horizon")
        # the always-true blind / MDP bracket first (the answer when no epoch finishes); its
        # time counts against the limit
        mdp_upper, _, _ = _mdp_upper(pomdp, args.horizon, args.epsilon)
        blind_vectors = _blind(pomdp, args.horizon)
        blind = float(blind_vectors.values(b0))
        left = None if args.time_limit is None else max(args.time_limit - (time.perf_counter() - start), 1e-3)
        if args.checkpoint:
            from ignota.policies.exact_checkpoint import resumable_exact_value_iteration

            result = resumable_exact_value_iteration(pomdp, args.checkpoint, horizon=args.horizon, epsilon=args.epsilon,
                                                     time_limit=left, tolerance=args.tolerance)
        else:
            # infinite horizon: from the blind policies' values, a lower bound on V*, so every
            # V_t is one too and the lower end needs no residual slack
            start_from = blind_vectors if args.horizon is None else None
            result = exact_value_iteration(pomdp, horizon=args.horizon, epsilon=args.epsilon,
                                           time_limit=left, tolerance=args.tolerance, initial=start_from,
                                           initial_is_lower=start_from is not None)
        alpha = result.alpha
        converged = result.converged
        lower, upper = result.bounds(b0)
        lower = max(lower, blind)
        upper = min(upper, mdp_upper)
        info = {"epochs": result.epochs, "residual": result.residual, "value": result.value(b0),
                "tolerance": args.tolerance, "stopped_by": result.stopped_by, "interrupted": result.interrupted}
        if args.time_limit is not None:
            info["time_limit"] = args.time_limit
        if args.checkpoint:
            info["checkpoint"] = str(args.checkpoint)
    else:
        if args.horizon is None and pomdp.discount >= 1:
            raise CLIError(f"{args.source} is undiscounted: value iteration here needs --horizon")
        upper, converged, info = _mdp_upper(pomdp, args.horizon, args.epsilon)
        alpha = _blind(pomdp, args.horizon)
        lower = float(alpha.values(b0))
    seconds = time.perf_counter() - start
    if out is not None:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)  # check_writable allows missing folders
            alpha.write(out)
        except OSError as error:
            raise CLIError(f"cannot write {out}: {error.strerror or error}") from None
    summary = {"source": args.source, "method": args.method, "lower": lower, "upper": upper,
               "seconds": seconds, "converged": converged, "alpha_vectors": len(alpha),
               "discount": pomdp.discount, **info}
    if args.out:
        summary["out"] = str(out)
    if args.json:
        print_json(_finite_or_null(summary))
    else:
        state = "converged" if converged else "stopped"
        print(f"{pomdp.name} ({args.method}): V(b0) in [{lower:.6f}, {upper:.6f}], {state} after {seconds:.2f} s, "
              f"{len(alpha)} alpha vectors" + (f", written to {out}" if out else ""))
    return 0
