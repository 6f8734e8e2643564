"""``ignota map DATASET --model itm|ptm [--iterations N] [--seed S] [--json] [--out DIR]``:
sample topological maps (thesis chapter 7) and summarise them."""

from __future__ import annotations

import json

from ignota.commands import CLIError, add_common, check_writable
from ignota.models.atomic import write_text_atomic


JSON_FORMAT = """A JSON data set is one object with "obstacle" (a list of T lists of 0/1 readings, any
number of detectors), "odometry" (a list of T [x, y] pairs), or both; optional "places" (T
ground-truth labels, for the agreement figures) and "prior" with any of "obstacle" [a, b],
"odometry_mean" [x, y] (default: the data's mean), "odometry_prior_variance" (default 10) and
"odometry_variance" (default 3)."""


def register(sub) -> None:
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
    p.add_argument("--out", metavar="DIR", help="write figures, samples.json and summary.json here")
    p.add_argument("--progress", action="store_true", help="show Pyro's progress bar on stderr")
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    if args.dataset not in ("two-squares", "austin", "csail") and not Path(args.dataset).exists():
        raise CLIError(f"unknown data set {args.dataset!r}: expected two-squares, austin, csail, a CARMEN log or a "
                       f"JSON file")
    if args.iterations < 1:
        raise CLIError(f"--iterations must be positive, got {args.iterations}")
    if not 0.0 < args.g < 1.0:
        raise CLIError(f"--g must lie in (0, 1), got {args.g}")
    if not args.alpha > 0.0:
        raise CLIError(f"--alpha must be positive, got {args.alpha}")
    out = check_writable(args.out, directory=True) if args.out else None
    import torch

    from ignota.experiments.topological_maps import load_problem
    from ignota.inference.map_summary import fit_map

    torch.set_default_dtype(torch.float64)
    problem = load_problem(args.dataset, seed=args.seed)
    summary, samples, kernel = fit_map(problem.sensor, problem.observations, model=args.model,
                                       iterations=args.iterations, seed=args.seed, truth=problem.truth, g=args.g,
                                       alpha=args.alpha, edge_model=args.edge_model, progress=args.progress)
    result = summary.to_json(traces=False)
    result["dataset"] = problem.name
    result["observations"] = int(samples.shape[1])
    result["true_places"] = len(set(problem.truth)) if problem.truth is not None else None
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


def _write_json(path, obj) -> None:
    write_text_atomic(path, json.dumps(obj))
