"""Map figures explain their marks: a legend for the crosses, circles, lines and dots."""

import numpy as np
import pytest

from ignota.experiments.map_plots import draw_map, save_map
from ignota.experiments.plotting import new_figure


def _map():
    rng = np.random.default_rng(0)
    odometry = rng.normal(size=(12, 2))
    places = np.arange(12) % 4
    edges = np.full((4, 4), 0.5)
    return odometry, places, edges


@pytest.mark.parametrize("legend", ["inside", "outside"])
def test_map_legend_names_every_mark(legend):
    odometry, places, edges = _map()
    fig, ax = new_figure()
    draw_map(ax, odometry, places, edges, truth_positions=odometry[:3], legend=legend)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert [label.split()[0] for label in labels] == ["odometry", "place", "connection", "true"]
    fig, ax = new_figure()
    draw_map(ax, odometry, places)  # no edges, no truth: only what is drawn is explained
    assert [t.get_text().split()[0] for t in ax.get_legend().get_texts()] == ["odometry", "place"]


def test_no_legend_on_request_and_a_bad_option_is_named(tmp_path):
    odometry, places, edges = _map()
    fig, ax = new_figure()
    draw_map(ax, odometry, places, edges, legend=None)
    assert ax.get_legend() is None
    with pytest.raises(ValueError, match="legend must be"):
        draw_map(ax, odometry, places, edges, legend="top")
    assert save_map(tmp_path / "m.png", odometry, places, edges).exists()
