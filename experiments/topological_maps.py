"""Thesis chapter 7 experiments: topological maps with the ITM and the PTM.

- ``two-squares`` (7.5.1): the eight-place map of fig. 7.2 with the edges of eq. 7.3. The place
  coordinates are only in a figure, so we choose (and the issue asks us to document) a layout
  consistent with the text: two square loops of side ``side`` (5 m) side by side, ``gap`` (5 m)
  apart, joined by the corridor 4-5; places 1-4 form the right square (1 top-left, 2 top-right,
  3 bottom-right, 4 bottom-left), places 5-8 the left one (5 bottom-right, 6 top-right, 7
  top-left, 8 bottom-left). The mean of the places is then (15, 5), the text's prior mean.
  Place 1 has walls to the north and west, so with readings flipped with probability 0.1 its
  obstacle parameters are (0.9, 0.1, 0.1, 0.9) as in the text; every place's walls are where
  the map has no corridor (N, E, S, W order), which makes 1 and 7, 2 and 6, 4 and 5 look alike.
  The walk starts at place 1 and moves uniformly among the edges (eq. 7.6), redrawn until it
  visits all eight places (the thesis' ground truth has eight); odometry comes from
  Algorithm 7.1 with the robot moving exactly between places ("I assume the robot moves exactly
  between the places, but its odometry readings are corrupted by noise"): each reading is the
  previous true place moved by the noisy turn and forward motion of one leg, so errors do not
  accumulate (the crosses of fig. 7.8 stay near their places); the first reading is exact.
- ``austin`` (7.5.2, :func:`run_austin`) uses the robot data sets of :mod:`ignota.models.robot_data` and the laser
  sensor of :mod:`ignota.models.laser`; registered only when those modules import.

Each is a config dataclass plus a plain function (:func:`run_two_squares`), with the
experiment's units one model each.
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ignota.experiments import verdicts
from ignota.experiments.registry import Experiment, Section, Unit, check_scale, register
from ignota.inference.map_summary import MapSummary, fit_map
from ignota.models.sensors import ObstacleSensor, OdometrySensor, ProductSensor

if TYPE_CHECKING:
    from ignota.models.robot_data import RobotDataset

__all__ = [
    "TWO_SQUARES_EDGES",
    "TWO_SQUARES_WALLS",
    "TwoSquaresConfig",
    "two_squares_layout",
    "two_squares_data",
    "two_squares_sensor",
    "run_two_squares",
    "THESIS_TWO_SQUARES",
]

#: eq. 7.3 (0-based rows and columns: place 1 is row 0)
TWO_SQUARES_EDGES = np.array([
    [0, 1, 0, 1, 0, 0, 0, 0],
    [1, 0, 1, 0, 0, 0, 0, 0],
    [0, 1, 0, 1, 0, 0, 0, 0],
    [1, 0, 1, 0, 1, 0, 0, 0],
    [0, 0, 0, 1, 0, 1, 0, 1],
    [0, 0, 0, 0, 1, 0, 1, 0],
    [0, 0, 0, 0, 0, 1, 0, 1],
    [0, 0, 0, 0, 1, 0, 1, 0],
])

#: noise-free obstacle readings (N, E, S, W) of places 1..8 in the layout above
TWO_SQUARES_WALLS = np.array([
    [1, 0, 0, 1],  # 1 top-left of the right square: exits E (2), S (4)
    [1, 1, 0, 0],  # 2 top-right: exits W (1), S (3)
    [0, 1, 1, 0],  # 3 bottom-right: exits N (2), W (4)
    [0, 0, 1, 0],  # 4 bottom-left: exits N (1), E (3), W (5)
    [0, 0, 1, 0],  # 5 bottom-right of the left square: exits E (4), N (6), W (8)
    [1, 1, 0, 0],  # 6 top-right: exits S (5), W (7)
    [1, 0, 0, 1],  # 7 top-left: exits E (6), S (8)
    [0, 0, 1, 1],  # 8 bottom-left: exits N (7), E (5)
], dtype=float)

#: what thesis 7.5.1 reports
THESIS_TWO_SQUARES = {
    "itm": {"distinct_samples": 4668, "log_likelihood_variance": 76.97},
    "ptm": {"distinct_samples": 4965, "log_likelihood_variance": 15.40},
    "true_places": 8,
    "iterations": 5000,
    "places_claim": ("ITM closer to 8", "PTM further from 8"),
}

#: what thesis 7.5.2 reports
THESIS_AUSTIN = {
    "itm": {"distinct_samples": 4830, "log_likelihood_variance": 224.13},
    "ptm": {"distinct_samples": 4874, "log_likelihood_variance": 172.16},
    "true_places": 9,
    "iterations": 5000,
    "places_claim": ("fewer maps with 9 places than the PTM", "more maps with 9 places"),
}


def two_squares_layout(side: float = 5.0, gap: float = 5.0) -> np.ndarray:
    """Place positions (8, 2) of the documented layout; their mean is (side + gap/2 + x0, side/2 + y0)
    with the origin chosen so that it is (15, 5) for the defaults."""
    x0 = 15.0 - side - gap / 2.0
    y0 = 5.0 - side / 2.0
    xl, xr = x0, x0 + side  # left square
    xL, xR = x0 + side + gap, x0 + 2 * side + gap  # right square
    top, bottom = y0 + side, y0
    return np.array([[xL, top], [xR, top], [xR, bottom], [xL, bottom],
                     [xr, bottom], [xr, top], [xl, top], [xl, bottom]])


@dataclass
class TwoSquaresConfig:
    """Two Squares (thesis 7.5.1); defaults are the thesis' settings."""

    num_observations: int = 39
    """observations in the data set (thesis: 39)"""
    flip: float = 0.1
    """probability that an obstacle reading is wrong"""
    side: float = 5.0
    """side of each square loop (m)"""
    gap: float = 5.0
    """length of the corridor 4-5 (m)"""
    data_seed: int = 0
    """seed of the walk, readings and odometry"""
    iterations: int = 5000
    """recorded Gibbs sweeps (thesis: 5000)"""
    seed: int = 0
    """seed of the sampler"""
    g: float = 0.5
    """ITM geometric ratio"""
    alpha: float = 5.0
    """PTM concentration"""
    edge_model: str = "exact"
    """ITM collapsed network model: "exact" or "thesis" """
    prior_mean: tuple = (15.0, 5.0)
    prior_variance: float = 10.0
    variance: float = 3.0
    obstacle_prior: tuple = (1.0, 1.0)


def two_squares_data(config: TwoSquaresConfig = TwoSquaresConfig()) -> dict:
    """The data set: ``places`` (T,) true places (0-based), ``obstacle`` (T, 4), ``odometry``
    (T, 2), ``positions`` (8, 2), all NumPy arrays; randomness from ``config.data_seed``."""
    from ignota.models.robot_data import synthesise_odometry

    if config.num_observations < 1:
        raise ValueError(f"TwoSquaresConfig.num_observations must be positive, got {config.num_observations}")
    gen = torch.Generator().manual_seed(int(config.data_seed))
    pos = two_squares_layout(config.side, config.gap)
    for _attempt in range(10_000):  # redraw until every place is visited (the truth has 8 places)
        places = [0]
        for _ in range(config.num_observations - 1):
            row = torch.as_tensor(TWO_SQUARES_EDGES[places[-1]], dtype=torch.float64)
            places.append(int(torch.multinomial(row, 1, generator=gen)))
        if len(set(places)) == 8 or config.num_observations < 8:
            break
    flips = torch.rand(config.num_observations, 4, generator=gen, dtype=torch.float64).numpy() < config.flip
    obstacle = np.abs(TWO_SQUARES_WALLS[places] - flips)
    odometry = np.zeros((config.num_observations, 2))
    odometry[0] = pos[places[0]]
    heading = None
    for t in range(1, config.num_observations):
        a, b = pos[places[t - 1]], pos[places[t]]
        if heading is None:
            heading = math.atan2(*(b - a)[::-1])
        leg = synthesise_odometry(np.stack([a, b]), gen, initial_heading=heading)
        odometry[t] = leg[-1, :2]
        heading = math.atan2(*(b - a)[::-1])
    return {"places": np.asarray(places), "obstacle": obstacle, "odometry": odometry, "positions": pos}


def two_squares_sensor(config: TwoSquaresConfig = TwoSquaresConfig()) -> ProductSensor:
    return ProductSensor(ObstacleSensor(*config.obstacle_prior),
                         OdometrySensor(config.prior_mean, config.prior_variance, config.variance))


def run_two_squares(config: TwoSquaresConfig = TwoSquaresConfig(), model: str = "itm",
                    progress: bool = False) -> tuple[MapSummary, dict]:
    """Sample maps of Two Squares with the ITM or the PTM; returns the summary and the data."""
    data = two_squares_data(config)
    summary, _, _ = fit_map(two_squares_sensor(config), (data["obstacle"], data["odometry"]), model=model,
                            iterations=config.iterations, seed=config.seed, truth=data["places"].tolist(),
                            g=config.g, alpha=config.alpha, edge_model=config.edge_model, progress=progress,
                            split_merge=0)  # the thesis' sampler: single-site sweeps
    return summary, data


# ----------------------------------------------------------------------------------------------
# the registered experiment

_MODELS = {"itm-exact": ("itm", "exact"), "itm-thesis": ("itm", "thesis"), "ptm": ("ptm", "exact")}


def two_squares_unit(model: str, iterations: int, seed: int = 0, data_seed: int = 0) -> dict:
    kind, edge_model = _MODELS[model]
    torch.set_num_threads(1)
    config = TwoSquaresConfig(iterations=iterations, seed=seed, data_seed=data_seed, edge_model=edge_model)
    summary, data = run_two_squares(config, kind)
    out = summary.to_json()
    out["data"] = {"places": data["places"].tolist(), "odometry": data["odometry"].tolist(),
                   "positions": data["positions"].tolist()}
    out["config"] = asdict(config)
    return out


def _two_squares_units(scale: str) -> list[Unit]:
    iterations = 5000 if check_scale(scale) == "paper" else 300
    return [Unit(key=m, fn=two_squares_unit, kwargs={"model": m, "iterations": iterations}) for m in _MODELS]


def _fmt(x, digits=2):
    return "n/a" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) else str(x))


def _summarise_maps(scale: str, results: dict, out_dir: Path, *, key: str, title: str, section: str, thesis: dict,
                    true_places: int, figs: tuple, note: str) -> Section:
    """The report section of a map experiment: the thesis' table beside ours, figures."""
    from ignota.experiments.map_plots import save_map, save_places_histogram, save_traces

    out_dir = Path(out_dir)
    figures, rows = [], []
    any_result = next(iter(results.values()))
    data = any_result["data"]
    odo = np.asarray(data["odometry"])
    sensor = OdometrySensor(any_result["config"].get("prior_mean", odo.mean(0).tolist()),
                            any_result["config"].get("prior_variance", 10.0), any_result["config"].get("variance", 3.0))
    fig_data, fig_best, fig_places = figs
    from ignota.models.ptm import canonical_partition, synthesised_edges

    truth_edges = synthesised_edges(canonical_partition(data["places"]))
    figures.append(save_map(out_dir / f"{key}_data.png", odo, data["places"],
                            np.minimum(truth_edges, 1.0), sensor, f"{title} data and true places ({fig_data})",
                            data["positions"]))
    lines = [f"### {title} (thesis {section})", "",
             f"{len(data['places'])} observations, {any_result['iterations']} Gibbs sweeps per model "
             f"({scale} scale); {note}", "",
             "| quantity | thesis ITM | ITM (exact network) | ITM (thesis eq. 7.13-7.25) | thesis PTM | PTM |",
             "|---|---|---|---|---|---|"]
    r = {k: results.get(k) for k in _MODELS}

    def cell(k, key, digits=2):
        return _fmt(r[k].get(key), digits) if r.get(k) else "not run"  # older results lack newer keys

    th = thesis
    # the ITM's labels carry weight g^j, so its states are labelled assignments and the thesis'
    # "distinct samples" are compared with those; the PTM's labels are renumbered by first
    # appearance (a CRP state is a partition), so for it both counts are the partitions
    lines.append(f"| distinct partitions (up to relabelling) | - | {cell('itm-exact', 'distinct_samples')} | "
                 f"{cell('itm-thesis', 'distinct_samples')} | {th['ptm']['distinct_samples']} of 5000 | {cell('ptm', 'distinct_samples')} |")
    lines.append(f"| distinct labelled assignments | {th['itm']['distinct_samples']} of 5000 | "
                 f"{cell('itm-exact', 'distinct_assignments')} | {cell('itm-thesis', 'distinct_assignments')} | - | "
                 f"{cell('ptm', 'distinct_assignments')} |")
    lines.append(f"| log-likelihood variance | {th['itm']['log_likelihood_variance']} | {cell('itm-exact', 'log_likelihood_variance')} | "
                 f"{cell('itm-thesis', 'log_likelihood_variance')} | {th['ptm']['log_likelihood_variance']} | {cell('ptm', 'log_likelihood_variance')} |")
    lines.append(f"| places in the best map (truth {true_places}) | {fig_best} | {cell('itm-exact', 'best_num_places')} | "
                 f"{cell('itm-thesis', 'best_num_places')} | {fig_best} | {cell('ptm', 'best_num_places')} |")
    lines.append(f"| ARI of the best map | - | {cell('itm-exact', 'best_adjusted_rand_index', 3)} | "
                 f"{cell('itm-thesis', 'best_adjusted_rand_index', 3)} | - | {cell('ptm', 'best_adjusted_rand_index', 3)} |")
    lines.append(f"| mean ARI over samples | - | {cell('itm-exact', 'mean_adjusted_rand_index', 3)} | "
                 f"{cell('itm-thesis', 'mean_adjusted_rand_index', 3)} | - | {cell('ptm', 'mean_adjusted_rand_index', 3)} |")
    modes = {k: max(v["places_histogram"].items(), key=lambda kv: kv[1])[0] for k, v in r.items() if v}
    lines.append(f"| most frequent number of places | {th['places_claim'][0]} ({fig_places}) | {modes.get('itm-exact', 'n/a')} | "
                 f"{modes.get('itm-thesis', 'n/a')} | {th['places_claim'][1]} | {modes.get('ptm', 'n/a')} |")
    lines.append("")
    for k, v in r.items():
        if not v:
            continue
        figures.append(save_map(out_dir / f"{key}_best_{k}.png", odo, v["best_places"], v["best_edge_probabilities"],
                                sensor, f"best {k} map: {v['best_num_places']} places, ARI {v['best_adjusted_rand_index']:.3f}"))
        lines.append(f"- {k}: places histogram {v['places_histogram']}")
    figures.append(save_places_histogram(out_dir / f"{key}_places.png",
                                         {k: v["places_histogram"] for k, v in r.items() if v}, true_places,
                                         f"{title}: number of places ({fig_places})"))
    figures.append(save_traces(out_dir / f"{key}_loglik.png", {k: v["log_likelihood"] for k, v in r.items() if v},
                               "log p(x | z)", f"{title}: log-likelihood traces"))
    figures.append(save_traces(out_dir / f"{key}_ari.png", {k: v["adjusted_rand_index"] for k, v in r.items() if v},
                               "adjusted Rand index vs truth", f"{title}: agreement with the true places"))
    itm, ptm = r.get("itm-exact"), r.get("ptm")
    if itm and ptm:
        better = itm["mean_adjusted_rand_index"] > ptm["mean_adjusted_rand_index"]
        lines += ["", f"The thesis' qualitative claim (the ITM's maps are closer to the truth than the PTM's): "
                      f"{'reproduced' if better else 'not reproduced'} by the mean ARI "
                      f"({itm['mean_adjusted_rand_index']:.3f} vs {ptm['mean_adjusted_rand_index']:.3f})."]
        rows.append({"experiment": key, "quantity": "ITM mean ARI > PTM mean ARI",
                     "ours": f"{itm['mean_adjusted_rand_index']:.3f} vs {ptm['mean_adjusted_rand_index']:.3f}",
                     "thesis": "ITM closer to truth", "agrees": bool(better), **verdicts.from_flag(bool(better), 1)})
    for k, model in (("itm-exact", "itm"), ("ptm", "ptm")):
        if r.get(k):
            # distinct maps per sweep, so that chains of different lengths compare (the thesis: 5000 sweeps)
            # (the ITM's as labelled assignments, see the table)
            count = r[k].get("distinct_assignments") if model == "itm" else None
            count = r[k]["distinct_samples"] if count is None else count
            ours_rate = count / max(r[k]["iterations"], 1)
            thesis_rate = th[model]["distinct_samples"] / th["iterations"]
            close = 0.5 <= ours_rate / thesis_rate <= 2.0
            rows.append({"experiment": key, "quantity": f"{model.upper()} distinct samples per sweep (within a factor 2)",
                         "ours": f"{count} of {r[k]['iterations']}",
                         "thesis": f"{th[model]['distinct_samples']} of {th['iterations']}",
                         "agrees": close, **verdicts.exact(close)})
    data_out = {k: {kk: vv for kk, vv in v.items() if kk not in ("log_likelihood", "log_joint", "adjusted_rand_index",
                                                                 "variation_of_information", "data")}
                for k, v in r.items() if v}
    return Section(markdown="\n".join(lines), data=data_out, figures=figures, summary_rows=rows)


def _summarise_two_squares(scale: str, results: dict, out_dir: Path) -> Section:
    return _summarise_maps(scale, results, out_dir, key="two-squares", title="Two Squares", section="7.5.1",
                           thesis=THESIS_TWO_SQUARES, true_places=8, figs=("fig. 7.8", "figs. 7.9-7.10", "fig. 7.11"),
                           note="layout and odometry as documented in `experiments/topological_maps.py`.")


TWO_SQUARES = register(Experiment(
    name="two-squares",
    chapter="ch7",
    title="Two Squares: ITM (both network models) and PTM maps of the eight-place map of fig. 7.2",
    units=_two_squares_units,
    summarise=_summarise_two_squares,
    estimated_seconds=lambda scale: 60.0 if scale == "paper" else 10.0,
))


# ----------------------------------------------------------------------------------------------
# data sets by name or path (used by ``ignota map`` and the robot experiments)

@dataclass
class MapProblem:
    """A data set ready for a sampler: the sensor, the observations it prepares, the odometry
    (T, 2) for the figures, the ground-truth places (or None) and true place positions."""

    name: str
    sensor: object
    observations: object
    odometry: np.ndarray
    truth: list | None = None
    positions: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)


def json_problem(path: str | os.PathLike) -> MapProblem:
    """Read a JSON data set: one object with "obstacle" (a list of T lists of 0/1 readings, any
    number of detectors), "odometry" (a list of T [x, y] pairs), or both; optional "places" (T
    ground-truth labels) and "prior" with any of "obstacle" [a, b], "odometry_mean" [x, y]
    (default: the data's mean), "odometry_prior_variance" (default 10), "odometry_variance"
    (default 3). The same text is in ``ignota map --help``."""
    import json

    path = Path(path)
    try:
        obj = json.loads(path.read_text(encoding="utf-8-sig"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}:{e.lineno}:{e.colno}: not valid JSON ({e.msg})") from None
    except RecursionError:
        raise ValueError(f"{path}: JSON nested too deeply") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    if not isinstance(obj, dict) or not ({"obstacle", "odometry"} & set(obj)):
        raise ValueError(f"{path}: expected an object with 'obstacle' and/or 'odometry' lists")
    prior = obj.get("prior", {})
    if not isinstance(prior, dict):
        raise ValueError(f"{path}: 'prior' must be an object, got {_shown(prior)}")
    unknown = sorted(set(prior) - {"obstacle", "odometry_mean", "odometry_prior_variance", "odometry_variance"})
    if unknown:
        raise ValueError(f"{path}: unknown 'prior' field {unknown[0]!r}; expected obstacle, odometry_mean, "
                         f"odometry_prior_variance or odometry_variance")
    sensors, observations = [], []
    T = None
    if "obstacle" in obj:
        x = _number_table(obj["obstacle"], path, "obstacle", "a list of equal-length lists of 0/1")
        bad = np.argwhere((x != 0) & (x != 1))
        if len(bad):
            raise ValueError(f"{path}: 'obstacle'[{bad[0][0]}][{bad[0][1]}] is {x[tuple(bad[0])]:g}, expected 0 or 1")
        a, b = _positive(prior.get("obstacle", (1.0, 1.0)), path, "prior.obstacle", 2, "[a, b]")
        sensors.append(ObstacleSensor(a, b, dims=int(x.shape[1])))
        observations.append(x)
        T = len(x)
    odo = None
    if "odometry" in obj:
        odo = _number_table(obj["odometry"], path, "odometry", "a list of [x, y] pairs")
        if odo.shape[1] != 2:
            raise ValueError(f"{path}: 'odometry' must be a list of [x, y] pairs, got rows of {odo.shape[1]}")
        if T is not None and len(odo) != T:
            raise ValueError(f"{path}: 'obstacle' has {T} readings but 'odometry' has {len(odo)}")
        mean = prior.get("odometry_mean", odo.mean(0).tolist())
        if not (isinstance(mean, list) and len(mean) == 2 and all(_is_number(v) and math.isfinite(v) for v in mean)):
            raise ValueError(f"{path}: 'prior.odometry_mean' must be [x, y] (two finite numbers), got {_shown(mean)}")
        variances = []
        for key, default in (("odometry_prior_variance", 10.0), ("odometry_variance", 3.0)):
            v = prior.get(key, default)
            variances.append(_positive(v, path, f"prior.{key}", 2 if isinstance(v, list) else 1, "a number or [x, y]"))
        sensors.append(OdometrySensor(mean, *variances))
        observations.append(odo)
        T = len(odo)
    truth = obj.get("places")
    if truth is not None:
        if not isinstance(truth, list) or not all(isinstance(v, (int, str)) and not isinstance(v, bool) for v in truth):
            raise ValueError(f"{path}: 'places' must be a list of labels (integers or strings), got {_shown(truth)}")
        if len(truth) != T:
            raise ValueError(f"{path}: 'places' has {len(truth)} labels for {T} observations")
    if odo is None:
        odo = np.stack([np.arange(T, dtype=float), np.zeros(T)], 1)
    sensor = ProductSensor(*sensors)
    return MapProblem(path.stem, sensor, tuple(observations), odo, truth)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _shown(value) -> str:
    import json

    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _number_table(value, path, name: str, expected: str) -> np.ndarray:
    """A JSON list of equal-length lists of finite numbers, as a float array of shape (T, D), T, D >= 1."""
    if (not isinstance(value, list) or not value or not all(isinstance(row, list) and row for row in value)
            or len({len(row) for row in value}) != 1):
        raise ValueError(f"{path}: '{name}' must be {expected}, got {_shown(value)}")
    for t, row in enumerate(value):
        for d, v in enumerate(row):
            if not _is_number(v) or not math.isfinite(v):
                raise ValueError(f"{path}: '{name}'[{t}][{d}] is {_shown(v)}, expected a finite number")
    return np.asarray(value, dtype=float)


def _positive(value, path, name: str, count: int, expected: str):
    """``count`` positive finite numbers (a list of them, or one number when ``count`` is 1)."""
    values = value if isinstance(value, (list, tuple)) else [value]
    if (count == 1 and isinstance(value, (list, tuple))) or len(values) != count or not all(
            _is_number(v) and math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"{path}: '{name}' must be {expected} ({count} positive number{'s' if count > 1 else ''}), "
                         f"got {_shown(list(value) if isinstance(value, tuple) else value)}")
    return values[0] if count == 1 else tuple(values)


#: the command line's laser scale (LaserSensor(scale=...)): "mean", the author's code's, chosen
#: together with :data:`DEFAULT_ODOMETRY_PRIOR` by agreement with the true places on the shared logs
#: and on held-out sub-logs (docs/deviations.md, issue 15: the defaults, second measurement)
DEFAULT_LASER_SCALE = "mean"
#: the command line's matcher (the batched correlative front end; the thesis used IDC)
DEFAULT_MATCHER = "correlative"
#: the command line's odometry prior for robot logs (:func:`odometry_sensor`): "neighbours", the
#: reading variance that each reading's nearest other reading shows (since 2026-12-25; "extent",
#: variances that scale with the building, before, and the thesis' fixed 10 and 3 m^2 before that;
#: docs/deviations.md, issue 15)
DEFAULT_ODOMETRY_PRIOR = "neighbours"
#: the command line's odometry prior for ``--walk log`` (the log's own visits): "extent". The
#: "neighbours" estimate assumes a reading's nearest other reading is one of its own place, which
#: the simulated walk makes true (it sees each place about three times) and the log's visits do
#: not (ACES: 15 observations of 9 places; best-map ARI 1.000 with "extent", 0.343 with it)
DEFAULT_ODOMETRY_PRIOR_LOG_WALK = "extent"
#: ``odometry_sensor(prior="extent")``'s reading variance as a fraction of the odometry's variance
ODOMETRY_NOISE_FRACTION = 0.03
#: the priors :func:`odometry_sensor` knows
ODOMETRY_PRIORS = ("thesis", "extent", "drift", "neighbours")


def default_odometry_prior(walk: str = "simulated") -> str:
    """The command line's odometry prior for a robot log observed by ``walk``
    (:data:`DEFAULT_ODOMETRY_PRIOR`, or :data:`DEFAULT_ODOMETRY_PRIOR_LOG_WALK` for ``"log"``)."""
    return DEFAULT_ODOMETRY_PRIOR_LOG_WALK if walk == "log" else DEFAULT_ODOMETRY_PRIOR


def odometry_drift_variance(odometry: np.ndarray, simulations: int = 200, seed: int = 0) -> np.ndarray:
    """The odometry error that Algorithm 7.1 accumulates along a walk, per axis: the variance
    over the walk's ``T`` steps of the error ``e_t`` of simulated odometry readings of the path
    the odometry ``(T, 2)`` itself traces
    (:func:`ignota.models.robot_data.synthesise_odometry`'s noise), averaged over
    ``simulations`` draws (a fixed ``seed``: deterministic). It equals half the mean of
    ``(e_s - e_t)^2`` over all pairs of steps, the spread that two readings of one place taken
    at random times of the walk show; shape ``(2,)``."""
    from ignota.models.robot_data import synthesise_odometry

    path = np.asarray(odometry, dtype=np.float64)[:, :2]
    if len(path) < 2:
        return np.zeros(2)
    generator = torch.Generator().manual_seed(int(seed))
    error = np.stack([synthesise_odometry(path, generator)[:, :2] - path for _ in range(int(simulations))])
    return error.var(axis=1, ddof=1).mean(axis=0)


def odometry_neighbour_variance(odometry: np.ndarray, chunk: int = 1024) -> float:
    """The reading variance per axis that each reading's nearest other reading shows: the mean
    over readings of the squared distance to the nearest other one, over 4. Two readings of one
    place with independent noise of variance ``v`` per axis differ by ``|x_s - x_t|^2`` of mean
    ``4 v``, so where a reading's nearest neighbour is a reading of its own place this estimates
    ``v``, whatever the building's size (readings seen once, whose nearest is another place,
    raise it). ``odometry (T, 2)``, ``T >= 2``; O(T^2) time in row chunks of ``chunk``, O(T chunk)
    memory."""
    x = np.asarray(odometry, dtype=np.float64)[:, :2]
    T = len(x)
    if T < 2:
        raise ValueError(f"odometry_neighbour_variance needs at least two readings, got {T}")
    nearest = np.empty(T)
    for start in range(0, T, chunk):
        block = x[start:start + chunk]
        d2 = ((block[:, None, :] - x[None, :, :]) ** 2).sum(-1)
        d2[np.arange(len(block)), np.arange(start, start + len(block))] = np.inf
        nearest[start:start + len(block)] = d2.min(1)
    return float(nearest.mean() / 4.0)


def odometry_sensor(odometry: np.ndarray, prior: str = "thesis") -> OdometrySensor:
    """The odometry sensor of a robot log: prior mean the odometry's mean (thesis 7.5.2) and
    ``prior="thesis"``: prior variance 10 m^2, reading variance 3 m^2 (the thesis' Austin values);
    ``prior="extent"``: prior variance the odometry's own per-axis variance and reading variance
    :data:`ODOMETRY_NOISE_FRACTION` of it, so that both scale with the building
    (docs/deviations.md, issue 15: the odometry prior); ``prior="drift"``: prior variance the
    odometry's own, reading variance the drift Algorithm 7.1 accumulates along this walk
    (:func:`odometry_drift_variance`); ``prior="neighbours"``: prior variance the odometry's own,
    reading variance (both axes) what each reading's nearest other reading shows
    (:func:`odometry_neighbour_variance`; one reading: extent's; docs/deviations.md, issue 15: unseen logs).
    ``odometry (T, 2)``."""
    odo = np.asarray(odometry, dtype=np.float64)[:, :2]
    if prior == "thesis":
        return OdometrySensor(odo.mean(0).tolist(), 10.0, 3.0)
    if prior not in ODOMETRY_PRIORS:
        raise ValueError(f"odometry prior must be one of {', '.join(ODOMETRY_PRIORS)}, got {prior!r}")
    spread = np.maximum(odo.var(0), 1e-6)
    if prior == "drift":
        return OdometrySensor(odo.mean(0).tolist(), spread.tolist(),
                              np.maximum(odometry_drift_variance(odo), 1e-6).tolist())
    if prior == "neighbours" and len(odo) >= 2:
        return OdometrySensor(odo.mean(0).tolist(), spread.tolist(), max(odometry_neighbour_variance(odo), 1e-6))
    return OdometrySensor(odo.mean(0).tolist(), spread.tolist(), (ODOMETRY_NOISE_FRACTION * spread).tolist())


def robot_problem(dataset: RobotDataset, matcher: str = "idc", combine: str = "mean",
                  cache_dir: str | os.PathLike | None = None, *,
                  laser_scale: str | float = "std", device: str = "cpu", progress: bool = False,
                  odometry_gate: float | None = None, odometry_prior: str = "thesis") -> MapProblem:
    """A :class:`ignota.models.robot_data.RobotDataset` with the laser sensor on pairwise
    ``matcher`` errors and the odometry sensor (prior mean the odometry's mean, thesis 7.5.2).
    ``laser_scale`` is :class:`~ignota.models.laser.LaserSensor`'s ``scale``; ``device`` and
    ``progress`` go to the matcher (a progress bar on stderr). ``odometry_gate`` (m) matches only
    pairs whose odometry lies that close (:func:`ignota.models.laser.odometry_candidates`);
    ``odometry_prior`` is :func:`odometry_sensor`'s ``prior``."""
    from ignota.models.laser import LaserSensor, odometry_candidates

    extra = {} if odometry_gate is None else {"candidates": odometry_candidates(dataset.odometry, odometry_gate)}
    errors = dataset.match_errors(matcher, cache_dir=cache_dir, device=device, progress=progress, **extra)
    odo = np.asarray(dataset.odometry)[:, :2]
    sensor = ProductSensor(LaserSensor(combine=combine, scale=laser_scale), odometry_sensor(odo, odometry_prior))
    return MapProblem(dataset.name, sensor, (errors, odo), odo, np.asarray(dataset.labels).tolist(),
                      np.asarray(dataset.place_positions), dict(dataset.metadata))


def load_problem(dataset: str, seed: int = 0, cache_dir: str | os.PathLike | None = None, *, matcher: str = "idc", laser_scale: str | float = "std",
                 places: int | None = None, place_radius: float = 1.5, place_separation: float = 8.0,
                 walk: str = "simulated", device: str = "cpu", progress: bool = False,
                 odometry_gate: float | None = None, odometry_prior: str = "thesis") -> MapProblem:
    """``two-squares``, ``austin``, ``csail``, a CARMEN log (``.log``, ``.log.gz``, ``.clf``,
    ``.gfs``) or a JSON data set. For the robot logs: the matcher and laser scale of the laser
    sensor, and the place selection of :func:`ignota.models.robot_data.carmen_dataset`
    (``places``: how many, default all that qualify, nine for Austin; ``place_radius``,
    ``place_separation`` in m; ``walk``: ``"simulated"`` or ``"log"``; ``odometry_prior``:
    :func:`odometry_sensor`'s ``prior``, the thesis' constants by default, the command line's
    :data:`DEFAULT_ODOMETRY_PRIOR` otherwise)."""
    robot = dict(matcher=matcher, laser_scale=laser_scale, device=device, progress=progress,
                 cache_dir=cache_dir or default_cache_dir(), odometry_gate=odometry_gate, odometry_prior=odometry_prior)
    select = dict(radius=place_radius, min_separation=place_separation, walk=walk, seed=seed)
    if dataset == "two-squares":
        config = TwoSquaresConfig(data_seed=seed)
        data = two_squares_data(config)
        return MapProblem("two-squares", two_squares_sensor(config), (data["obstacle"], data["odometry"]),
                          data["odometry"], data["places"].tolist(), data["positions"])
    if dataset in ("austin", "csail"):
        from ignota.models import robot_data

        if dataset == "austin":
            ds = robot_data.austin_dataset(n_places=9 if places is None else places, **select)
        else:
            ds = robot_data.csail_dataset(n_places=places, **select)
        return robot_problem(ds, **robot)
    path = Path(dataset)
    if not path.exists():
        raise ValueError(f"unknown data set {dataset!r}: expected two-squares, austin, csail, a CARMEN log or a JSON file")
    if path.suffix.lower() == ".json":
        return json_problem(path)
    from ignota.models import robot_data

    return robot_problem(robot_data.carmen_dataset(path, n_places=places, **select), **robot)


# ----------------------------------------------------------------------------------------------
# Austin (thesis 7.5.2): the ACES log, nine places chosen automatically, the laser model

def default_cache_dir() -> Path:
    """Where pairwise scan-match errors are cached: the one cache of
    :func:`ignota.models.laser.default_cache_dir` (the API, the experiments and ``ignota map``
    share it, so a matrix computed by one is reused by the others)."""
    from ignota.models.laser import default_cache_dir as laser_cache_dir

    return laser_cache_dir()


@dataclass
class AustinConfig:
    """Austin (thesis 7.5.2): :func:`ignota.models.robot_data.austin_dataset` (nine places of
    the ACES log, a 31-step walk drawing real scans, Algorithm 7.1 odometry), the thesis' laser
    model on IDC match errors (``combine="mean"``) and the odometry model with the odometry's
    mean as prior mean."""

    iterations: int = 5000
    num_observations: int = 31
    """walk length (31, the author's subset; the quick scale uses 12 to keep scan matching short)"""
    seed: int = 0
    data_seed: int = 0
    g: float = 0.5
    alpha: float = 5.0
    edge_model: str = "exact"
    matcher: str = "idc"
    combine: str = "mean"


def run_austin(config: AustinConfig = AustinConfig(), model: str = "itm", robot_dir: str | os.PathLike | None = None) -> tuple[MapSummary, MapProblem]:
    from ignota.models import robot_data

    ds = robot_data.austin_dataset(robot_dir, seed=config.data_seed, n_observations=config.num_observations)
    problem = robot_problem(ds, matcher=config.matcher, combine=config.combine, cache_dir=default_cache_dir())
    summary, _, _ = fit_map(problem.sensor, problem.observations, model=model, iterations=config.iterations,
                            seed=config.seed, truth=problem.truth, g=config.g, alpha=config.alpha,
                            edge_model=config.edge_model, split_merge=0)  # the thesis' sampler
    return summary, problem


def austin_unit(model: str, iterations: int, num_observations: int = 31, seed: int = 0, data_seed: int = 0) -> dict:
    kind, edge_model = _MODELS[model]
    torch.set_num_threads(1)
    config = AustinConfig(iterations=iterations, num_observations=num_observations, seed=seed, data_seed=data_seed,
                          edge_model=edge_model)
    summary, problem = run_austin(config, kind)
    out = summary.to_json()
    out["data"] = {"places": list(problem.truth), "odometry": problem.odometry.tolist(),
                   "positions": problem.positions.tolist()}
    out["config"] = {**asdict(config), "prior_mean": problem.odometry.mean(0).tolist(), "prior_variance": 10.0,
                     "variance": 3.0}
    return out


def _austin_units(scale: str) -> list[Unit]:
    paper = check_scale(scale) == "paper"
    kwargs = {"iterations": 5000, "num_observations": 31} if paper else {"iterations": 100, "num_observations": 12}
    return [Unit(key=m, fn=austin_unit, kwargs={"model": m, **kwargs}) for m in _MODELS]


def _summarise_austin(scale: str, results: dict, out_dir: Path) -> Section:
    return _summarise_maps(scale, results, out_dir, key="austin", title="Austin", section="7.5.2",
                           thesis=THESIS_AUSTIN, true_places=9, figs=("fig. 7.12", "figs. 7.13-7.14", "fig. 7.15"),
                           note="places, walk and odometry by `ignota.models.robot_data.austin_dataset`, laser model "
                                "on IDC match errors (`ignota.models.laser`).")


def _robot_data_available() -> bool:
    try:
        from ignota.models import laser, robot_data  # noqa: F401
        from ignota.models.robot_data import _shared_robot_dir

        return (Path(_shared_robot_dir()) / "aces-corrected.log.gz").exists()
    except Exception:  # the laser part is another module's; register Austin only when it runs
        return False


if _robot_data_available():
    AUSTIN = register(Experiment(
        name="austin",
        chapter="ch7",
        title="Austin: ITM (both network models) and PTM maps of the ACES log with the laser model",
        units=_austin_units,
        summarise=_summarise_austin,
        estimated_seconds=lambda scale: 400.0 if scale == "paper" else 200.0,
    ))
