"""Figure helpers: maze walls land on the squares' edges."""

import numpy as np

from ignota.experiments.plotting import draw_walls, new_figure
from ignota.models.worlds.mouse_maze import SIZE, mouse_maze_walls


def _segments(ax):
    return [tuple(map(tuple, np.round(s, 6))) for s in ax.collections[-1].get_segments()]


def test_walls_are_drawn_on_the_edges_of_their_squares():
    fig, ax = new_figure()
    draw_walls(ax, {5: (True, False, False, True)}, 3)  # the centre square of 3x3: walls N and W
    assert sorted(_segments(ax)) == sorted([((0.5, 0.5), (1.5, 0.5)), ((0.5, 0.5), (0.5, 1.5))])
    fig, ax = new_figure()
    draw_walls(ax, {3: (False, True, True, False)}, 3)  # top right: E and S
    assert sorted(_segments(ax)) == sorted([((1.5, 0.5), (2.5, 0.5)), ((2.5, -0.5), (2.5, 0.5))])


def test_the_mouse_maze_draws_every_wall_of_its_layout():
    walls = mouse_maze_walls()
    fig, ax = new_figure()
    assert draw_walls(ax, walls, SIZE) == sum(sum(w) for w in walls.values())
    # square 4 (the cheese) is walled east and west, open to the south (square 11)
    segs = set(_segments(ax))
    assert ((2.5, -0.5), (2.5, 0.5)) in segs and ((3.5, -0.5), (3.5, 0.5)) in segs
    assert ((2.5, 0.5), (3.5, 0.5)) not in segs
