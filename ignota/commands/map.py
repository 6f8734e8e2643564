"""``ignota map DATASET --model itm|ptm [--iterations N] [--seed S] [--json] [--out DIR]``:
sample topological maps (thesis chapter 7) and summarise them."""

from __future__ import annotations

import argparse

from ignota.commands import CLIError, add_common, check_writable
from ignota.models.atomic import dumps_strict, write_text_atomic


JSON_FORMAT = """A JSON data set is one object with "obstacle" (a list of T lists of 0/1 readings, any
number of detectors), "odometry" (a list of T [x, y] pairs), or both; optional "places" (T
ground-truth labels, for the agreement figures) and "prior" with any of "obstacle" [a, b],
"odometry_mean" [x, y] (default: the data's mean), "odometry_prior_variance" (default 10) and
"odometry_variance" (default 3)."""


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("map", help="infer a topological map (ITM or PTM) by collapsed Gibbs sampling",
                       description="Sample topological maps of DATASET (two-squares, austin, csail, a CARMEN log "
                                   "with corrected poses, or a JSON file of observations) with the ITM or the PTM "
                                   "and report distinct samples, the log-likelihood variance, the number of places, "
                                   "the best map and its agreement with the ground truth. " + JSON_FORMAT)
    p.add_argument("dataset", metavar="DATASET")
    p.add_argument("--model", required=True, choices=("itm", "ptm"), help="infinite topological map or PTM")
    p.add_argument("--iterations", type=int, default=5000, metavar="N", help="Gibbs sweeps recorded (default 5000)")
    p.add_argument("--edge-model", default="exact", choices=("exact", "thesis"),
                   help="ITM network model: exact marginal (default) or the thesis' eq. 7.13-7.25")
    p.add_argument("--g", type=float, default=0.5, help="ITM geometric ratio (default 0.5)")
    p.add_argument("--alpha", type=float, default=5.0, help="PTM concentration (default 5)")
    p.add_argument("--out", metavar="DIR", help="write figures, samples.json, summary.json and best_map.graphml (the "
                                                "best map and its edge probabilities; needs networkx) here")
    p.add_argument("--checkpoint", metavar="FILE.npz", default=None,
                   help="write the sampler's state every 100 sweeps (atomically); a rerun with the same arguments "
                        "continues from it to the samples an uninterrupted run gives")
    p.add_argument("--progress", action="store_true",
                   help="progress bars on stderr: scan matching (robot logs, cold cache) and every chain's sweeps")
    robot = p.add_argument_group("robot logs (austin, csail, a CARMEN log)")
    robot.add_argument("--matcher", choices=("idc", "correlative"), default=None,
                       help="scan matcher for the laser sensor: correlative (batched Olson 2009, the default) or idc "
                            "(the thesis' Iterative Dual Correspondence, slow)")
    robot.add_argument("--laser-scale", default=None, metavar="S",
                       help="laser model scale s: mean (default: the author's code; chosen with --odometry-prior by "
                            "agreement with the true places on the shared logs), std (the thesis' text), rms or a "
                            "positive number in m^2")
    robot.add_argument("--places", type=int, default=None, metavar="N",
                       help="number of places to select (default: every qualifying one; nine for austin)")
    robot.add_argument("--place-radius", type=float, default=1.5, metavar="M",
                       help="radius (m) of a place's disc of scans (default 1.5)")
    robot.add_argument("--place-separation", type=float, default=8.0, metavar="M",
                       help="least distance (m) between place centres, at least twice the radius (default 8)")
    robot.add_argument("--walk", choices=("simulated", "log"), default="simulated",
                       help="observations: a simulated walk on the place graph drawing real scans (default) or the "
                            "log's own visits in order")
    robot.add_argument("--odometry-gate", type=float, default=None, metavar="M",
                       help="candidate filter: match only scans whose odometry lies within M m (others count as "
                            "no match); default off")
    robot.add_argument("--odometry-prior", choices=("thesis", "extent", "drift", "neighbours"), default=None,
                       help="odometry model: neighbours (default for the simulated walk: prior variance the odometry's "
                            "own, reading variance a quarter of the mean squared distance from each reading to its "
                            "nearest other one), extent (default for --walk log, whose places are mostly seen once: prior "
                            "variance the odometry's own, reading variance 0.03 of it: scales with the building), thesis (place prior variance 10 m^2, reading "
                            "variance 3 m^2) or drift (prior variance the odometry's own, reading variance the drift that "
                            "the simulated odometry's noise accumulates along this walk)")
    robot.add_argument("--device", default="cpu", metavar="DEV",
                       help="torch device for scan matching, e.g. cuda (default cpu; sampling runs on the CPU)")
    robot.add_argument("--threads", type=int, default=1, metavar="N",
                       help="torch threads for scan matching on the CPU (default 1: where other work holds the "
                            "cores, the thread pool's waiting costs several times the work; on idle cores more "
                            "threads save under a second on a log of 30 scans; benchmarks/README.md)")
    p.add_argument("--chains", type=int, default=1, metavar="C",
                   help="independent chains (seeds S, S+1, ...); the summary pools them and reports split R-hat and "
                        "effective sample size of the log joint and the number of places (default 1)")
    p.add_argument("--split-merge", type=int, default=None, metavar="M",
                   help="split-merge Metropolis-Hastings moves (Jain and Neal 2004, sequential allocation, half the "
                        "pairs by sensor similarity) after every sweep (default 40 for the ITM with the exact network, "
                        "0 otherwise)")
    p.add_argument("--blocked", type=int, default=0, metavar="B",
                   help="blocked sweeps after every sweep: runs of observations' places resampled jointly by forward "
                        "filtering, backward sampling, Metropolis-Hastings corrected (default 0)")
    p.add_argument("--block-length", type=int, default=8, metavar="L",
                   help="observations per run of a blocked sweep (default 8)")
    add_common(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    if args.dataset not in ("two-squares", "austin", "csail") and not Path(args.dataset).exists():
        if any(c in args.dataset for c in "/\\."):
            raise CLIError(f"{args.dataset}: no such file (expected two-squares, austin, csail, a CARMEN log or a "
                           f"JSON file)")
        raise CLIError(f"unknown data set {args.dataset!r}: expected two-squares, austin, csail, a CARMEN log or a "
                       f"JSON file")
    if args.iterations < 1:
        raise CLIError(f"--iterations must be positive, got {args.iterations}")
    if not 0.0 < args.g < 1.0:
        raise CLIError(f"--g must lie in (0, 1), got {args.g}")
    if not args.alpha > 0.0:
        raise CLIError(f"--alpha must be positive, got {args.alpha}")
    if args.split_merge is not None and args.split_merge < 0:
        raise CLIError(f"--split-merge must be non-negative, got {args.split_merge}")
    if args.blocked < 0:
        raise CLIError(f"--blocked must be non-negative, got {args.blocked}")
    if args.block_length < 1:
        raise CLIError(f"--block-length must be positive, got {args.block_length}")
    if args.chains < 1:
        raise CLIError(f"--chains must be positive, got {args.chains}")
    if args.threads < 1:
        raise CLIError(f"--threads must be at least 1, got {args.threads}")
    if args.places is not None and args.places < 1:
        raise CLIError(f"--places must be positive, got {args.places}")
    if not args.place_radius > 0.0:
        raise CLIError(f"--place-radius must be positive, got {args.place_radius}")
    if not args.place_separation >= 2 * args.place_radius:
        raise CLIError(f"--place-separation must be at least twice --place-radius ({2 * args.place_radius:g}), got "
                       f"{args.place_separation:g}")
    scale = _laser_scale(args.laser_scale)
    if args.odometry_gate is not None and not args.odometry_gate > 0.0:
        raise CLIError(f"--odometry-gate must be positive, got {args.odometry_gate}")
    if args.device != "cpu":
        import torch

        try:
            torch.empty(1, device=args.device)
        except (RuntimeError, AssertionError) as e:
            raise CLIError(f"--device {args.device}: not available here ({str(e).splitlines()[0][:100]})") from None
    out = check_writable(args.out, directory=True) if args.out else None
    if args.checkpoint:
        check_writable(args.checkpoint)
    import torch

    from ignota.experiments.topological_maps import DEFAULT_MATCHER, default_odometry_prior, load_problem
    from ignota.inference.map_summary import fit_map

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(args.threads)
    matcher, prior = args.matcher or DEFAULT_MATCHER, args.odometry_prior or default_odometry_prior(args.walk)
    problem = load_problem(args.dataset, seed=args.seed, matcher=matcher, laser_scale=scale,
                           places=args.places, place_radius=args.place_radius, place_separation=args.place_separation,
                           walk=args.walk, device=args.device, progress=args.progress,
                           odometry_gate=args.odometry_gate, odometry_prior=prior)
    robot = any(getattr(c, "name", None) == "laser" for c in getattr(problem.sensor, "components", ()))
    if args.checkpoint:
        from ignota.inference.map_resumable import resumable_fit_map

        same = {k: v for k, v in sorted(vars(args).items())  # what the data and the run depend on
                if k not in ("func", "checkpoint", "out", "json", "progress", "device", "threads", "max_memory", "blocked",
                             "block_length")}
        summary, samples, kernel = resumable_fit_map(problem.sensor, problem.observations, args.checkpoint,
                                                     model=args.model, iterations=args.iterations, seed=args.seed,
                                                     truth=problem.truth, g=args.g, alpha=args.alpha,
                                                     edge_model=args.edge_model, chains=args.chains,
                                                     split_merge=args.split_merge, settings=same,
                                                     blocked=args.blocked, block_length=args.block_length)
    else:
        summary, samples, kernel = fit_map(problem.sensor, problem.observations, model=args.model,
                                           iterations=args.iterations, seed=args.seed, truth=problem.truth, g=args.g,
                                           alpha=args.alpha, edge_model=args.edge_model, progress=args.progress,
                                           chains=args.chains, split_merge=args.split_merge, blocked=args.blocked,
                                           block_length=args.block_length)
    result = summary.to_json(traces=False)
    result.pop("extra", None)
    for key in ("chains", "r_hat", "effective_samples"):
        result[key] = summary.extra[key]
    result["dataset"] = problem.name
    result["observations"] = int(samples.shape[1])
    result["true_places"] = len(set(problem.truth)) if problem.truth is not None else None
    result["matcher"] = matcher if robot else None
    result["laser_scale"] = scale if robot else None
    result["odometry_prior"] = prior if robot else None
    if args.checkpoint:
        result["checkpoint"] = str(args.checkpoint)
    if out is not None:
        from ignota.experiments.map_plots import save_map, save_places_histogram, save_traces

        out.mkdir(parents=True, exist_ok=True)
        odo_sensor = next((c for c in getattr(problem.sensor, "components", ()) if hasattr(c, "posterior")), None)
        figures = [
            save_map(out / "best_map.png", problem.odometry, summary.best_places, summary.best_edge_probabilities,
                     odo_sensor, f"best {summary.model} map of {problem.name}: {summary.best_num_places} places",
                     problem.positions),
            save_places_histogram(out / "places.png", {summary.model: summary.places_histogram},
                                  result["true_places"], f"{problem.name}: number of places"),
            save_traces(out / "log_likelihood.png", {summary.model: summary.log_likelihood}, "log p(x | z)"),
        ]
        if summary.adjusted_rand_index is not None:
            figures.append(save_traces(out / "adjusted_rand_index.png", {summary.model: summary.adjusted_rand_index},
                                       "adjusted Rand index vs truth"))
        _write_json(out / "samples.json", {"assignment": samples.tolist(), "log_likelihood": summary.log_likelihood,
                                           "log_joint": summary.log_joint,
                                           "adjusted_rand_index": summary.adjusted_rand_index,
                                           "truth": problem.truth})
        try:
            from ignota.inference.map_summary import map_graph, write_graphml

            graph = map_graph(summary.best_places, summary.best_edge_probabilities, problem.odometry)
            write_graphml(graph, out / "best_map.graphml")
            result["graphml"] = str(out / "best_map.graphml")
        except ImportError:  # networkx is the optional "graph" extra
            result["graphml"] = None
        _write_json(out / "summary.json", result)
        result["figures"] = [str(f) for f in figures]
    if args.json:
        from ignota.cli import print_json

        print_json(result)
    else:
        ari = result["best_adjusted_rand_index"]
        print(f"{problem.name}: {summary.model}, {summary.iterations} sweeps in {summary.seconds:.1f} s")
        print(f"  distinct samples {summary.distinct_samples}, log-likelihood variance {summary.log_likelihood_variance:.2f}")
        print(f"  places histogram {dict(summary.places_histogram)}")
        print(f"  best map: {summary.best_num_places} places" + (f", ARI {ari:.3f}" if ari is not None else ""))
    return 0


def _laser_scale(text):
    from ignota.experiments.topological_maps import DEFAULT_LASER_SCALE

    if text is None:
        return DEFAULT_LASER_SCALE
    if text in ("std", "rms", "mean"):
        return text
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0.0 or value == float("inf"):
        raise CLIError(f"--laser-scale must be std, rms, mean or a positive number, got {text!r}")
    return value


def _write_json(path, obj) -> None:
    """Strict JSON: a non-finite number is written as null, with one warning naming it."""
    write_text_atomic(path, dumps_strict(obj, str(path)))
