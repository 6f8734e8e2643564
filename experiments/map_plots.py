"""Figures of topological maps in the style of thesis figs. 7.8-7.17: odometry readings as
crosses, places as circles one standard deviation wide (the posterior predictive of the place's
odometry), lines between places whose intensity is the connection probability, and a legend that
says so; the distribution over the number of places (fig. 7.11); log-likelihood traces; agreement
with the truth."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from .plotting import new_figure, save_figure

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from numpy.typing import ArrayLike

    from ignota.models.sensors import Sensor

__all__ = ["draw_map", "map_legend_handles", "save_map", "save_places_histogram", "save_traces"]


def _place_geometry(odometry: np.ndarray, places: Sequence[int], sensor=None):
    canon = list(dict.fromkeys(int(p) for p in places))
    z = np.asarray(places)
    centres, radii = [], []
    for k in canon:
        pts = odometry[z == k]
        if sensor is not None and hasattr(sensor, "posterior"):
            stats = {"sum": pts.sum(0, keepdims=True), "n": np.array([float(len(pts))])}
            mean, var = sensor.posterior(stats)
            centres.append(mean[0])
            radii.append(float(np.sqrt((var[0] + sensor.variance).mean())))
        else:
            centres.append(pts.mean(0))
            radii.append(float(np.sqrt(pts.var(0).mean())) if len(pts) > 1 else 0.5)
    return canon, np.array(centres), np.array(radii)


def draw_map(ax: Axes, odometry: ArrayLike, places: Sequence[int] | np.ndarray,
             edges: ArrayLike | None = None,
             sensor: Sensor | None = None, title: str = "", truth_positions: ArrayLike | None = None,
             legend: str | None = "inside") -> None:
    """Draw one map on ``ax``. ``odometry`` (T, 2); ``places`` (T,) labels; ``edges`` (P, P)
    connection intensities over the places in order of first appearance. ``legend``: ``"inside"``
    (the axes' emptiest corner), ``"outside"`` (right of the axes) or None."""
    odometry = np.asarray(odometry, dtype=float)[:, :2]
    canon, centres, radii = _place_geometry(odometry, places, sensor)
    colours = colormaps["tab20"](np.linspace(0, 1, max(len(canon), 2)))
    if edges is not None:
        e = np.asarray(edges, dtype=float)
        for i in range(len(canon)):
            for j in range(i + 1, len(canon)):
                if e[i, j] > 1e-3:
                    ax.plot(*zip(centres[i], centres[j]), color="k", alpha=float(min(1.0, e[i, j])), lw=1.5, zorder=1)
    z = np.asarray(places)
    for i, k in enumerate(canon):
        pts = odometry[z == k]
        ax.scatter(pts[:, 0], pts[:, 1], marker="x", s=25, color=colours[i % len(colours)], zorder=3)
        ax.add_patch(Circle(centres[i], radii[i], fill=False, color=colours[i % len(colours)], lw=1.2, zorder=2))
    if truth_positions is not None:
        tp = np.asarray(truth_positions)
        ax.scatter(tp[:, 0], tp[:, 1], marker="o", s=12, color="grey", zorder=0)
    handles = map_legend_handles(edges is not None, truth_positions is not None)
    if legend == "outside":
        ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                  frameon=False)
    elif legend == "inside":
        ax.legend(handles=handles, fontsize=6, loc="best", framealpha=0.8)
    elif legend is not None:
        raise ValueError(f"legend must be 'inside', 'outside' or None, got {legend!r}")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def map_legend_handles(edges: bool = True, truth: bool = False) -> list:
    """Legend entries for :func:`draw_map`: what the crosses, circles, lines and dots mean."""
    handles = [Line2D([], [], marker="x", ls="", color="C0", label="odometry reading\n(colour: its place)"),
               Line2D([], [], marker="o", ls="", markersize=11, markerfacecolor="none", color="C0",
                      label="place (circle: 1 sd of\nits predicted odometry)")]
    if edges:
        handles.append(Line2D([], [], color="k", lw=1.5, label="connection\n(darker: more probable)"))
    if truth:
        handles.append(Line2D([], [], marker="o", ls="", markersize=4, color="grey", label="true position"))
    return handles


def save_map(path: str | Path, odometry: ArrayLike, places: Sequence[int] | np.ndarray,
             edges: ArrayLike | None = None,
             sensor: Sensor | None = None, title: str = "", truth_positions: ArrayLike | None = None) -> Path:
    fig, ax = new_figure(figsize=(7.5, 4))
    draw_map(ax, odometry, places, edges, sensor, title, truth_positions, legend="outside")
    return save_figure(fig, path)


def save_places_histogram(path: str | Path, histograms: dict[str, dict], truth: int | None = None, title: str = "") -> Path:
    """Bars of the number of samples with each number of places, one series per model."""
    fig, ax = new_figure(figsize=(6, 3.5))
    keys = sorted({int(k) for h in histograms.values() for k in h})
    width = 0.8 / max(len(histograms), 1)
    for i, (name, h) in enumerate(histograms.items()):
        counts = [h.get(k, h.get(str(k), 0)) for k in keys]
        ax.bar(np.array(keys) + (i - (len(histograms) - 1) / 2) * width, counts, width, label=name)
    if truth is not None:
        ax.axvline(truth, color="k", ls="--", lw=1, label=f"truth ({truth})")
    ax.set_xlabel("number of places")
    ax.set_ylabel("samples")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def save_traces(path: str | Path, traces: dict[str, Sequence[float]], ylabel: str = "log-likelihood", title: str = "") -> Path:
    fig, ax = new_figure(figsize=(6, 3.5))
    for name, tr in traces.items():
        ax.plot(np.asarray(tr), lw=0.6, label=name)
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
