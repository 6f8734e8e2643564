"""How the Small Maze and Tunnels layouts in ``models/worlds/layouts/`` were designed.

The thesis (5.4, Table 5.2) gives only statistics and oracle figures for these mazes; their
figures (5.4, 5.5) are not in the text. This script searches, by simulated annealing over which
cells are barriers, for a layout whose free cells, 8-neighbour observation classes and start-goal
distances give exactly the stated numbers (see the world docstrings in
``models/worlds/grid_maze.py`` for why the distances determine the oracle figures). It is kept
for reproducibility; the worlds load the text files, not this script.

    .venv/bin/python docs/maze_layout_search.py small --seed 2 --max-blocks 2 --steps 400000
    .venv/bin/python docs/maze_layout_search.py tunnels --seed 1 --max-blocks 0 --steps 400000

print the shipped ``small_maze.txt`` and ``tunnels.txt`` (a few seconds each).
"""

from __future__ import annotations

import argparse
import math
from collections import deque

import numpy as np

NEIGHBOURS8 = [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)]


def observation_classes(free: np.ndarray) -> int:
    h, w = free.shape
    codes = set()
    for r in range(h):
        for c in range(w):
            if free[r, c]:
                code = 0
                for bit, (dr, dc) in enumerate(NEIGHBOURS8):
                    rr, cc = r + dr, c + dc
                    barrier = not (0 <= rr < h and 0 <= cc < w) or not free[rr, cc]
                    code |= int(barrier) << bit
                codes.add(code)
    return len(codes)


def distances(free: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    h, w = free.shape
    d = np.full((h, w), -1)
    d[source] = 0
    queue = deque([source])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and free[rr, cc] and d[rr, cc] < 0:
                d[rr, cc] = d[r, c] + 1
                queue.append((rr, cc))
    return d


def open_blocks(free: np.ndarray) -> int:
    """Number of 2x2 squares of free cells (rooms rather than tunnels)."""
    return int((free[1:, 1:] & free[:-1, 1:] & free[1:, :-1] & free[:-1, :-1]).sum())


def cost(free, goal, starts, target_free, target_obs, target_dist, dist_sum, max_blocks):
    d = distances(free, goal)
    unreachable = int((free & (d < 0)).sum())
    ds = [d[s] if d[s] >= 0 else 10_000 for s in starts]
    if dist_sum:
        dist_term = abs(sum(ds) - sum(target_dist))
    else:
        dist_term = sum(abs(a - b) for a, b in zip(ds, target_dist))
    return (abs(int(free.sum()) - target_free) + abs(observation_classes(free) - target_obs)
            + 3 * dist_term + 5 * unreachable + max(0, open_blocks(free) - max_blocks))


def search(height, width, target_free, target_obs, target_dist, dist_sum, fixed_free, seed, steps,
           max_blocks=10_000):
    rng = np.random.default_rng(seed)
    free = np.zeros((height, width), dtype=bool)
    interior = [(r, c) for r in range(1, height - 1) for c in range(1, width - 1)]
    order = rng.permutation(len(interior))
    for i in order[:target_free]:
        free[interior[i]] = True
    for cell in fixed_free:
        free[cell] = True
    goal, starts = (1, 1), [(height - 2, 1), (height - 2, width - 2)]
    args = (goal, starts, target_free, target_obs, target_dist, dist_sum, max_blocks)
    current = cost(free, *args)
    temperature = 2.0
    for step in range(steps):
        r, c = interior[rng.integers(len(interior))]
        if (r, c) in fixed_free:
            continue
        free[r, c] = not free[r, c]
        new = cost(free, *args)
        if new <= current or rng.random() < math.exp((current - new) / temperature):
            current = new
        else:
            free[r, c] = not free[r, c]
        temperature = max(0.05, temperature * 0.9997)
        if current == 0:
            return free, step
    return None, steps


def render(free, goal, starts):
    rows = []
    for r in range(free.shape[0]):
        line = ""
        for c in range(free.shape[1]):
            if (r, c) == goal:
                line += "G"
            elif (r, c) in starts:
                line += "S"
            else:
                line += "." if free[r, c] else "#"
        rows.append(line)
    return "\n".join(rows)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("maze", choices=["small", "tunnels"])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--size", type=int, default=None)
    parser.add_argument("--max-blocks", type=int, default=10_000,
                        help="at most this many 2x2 squares of free cells")
    args = parser.parse_args()
    if args.maze == "small":
        size = args.size or 10
        fixed = {(r, 1) for r in range(1, size - 1)} | {(size - 2, size - 2)}
        free, step = search(size, size, 44, 38, (7, 14), False, fixed, args.seed, args.steps, args.max_blocks)
    else:
        size = args.size or 20
        fixed = {(1, 1), (size - 2, 1), (size - 2, size - 2)}
        free, step = search(size, size, 165, 44, (30, 31), True, fixed, args.seed, args.steps, args.max_blocks)
    if free is None:
        print("no layout found")
        return
    print(f"found after {step} steps; {open_blocks(free)} open 2x2 blocks")
    print(render(free, (1, 1), [(size - 2, 1), (size - 2, size - 2)]))


if __name__ == "__main__":
    main()
