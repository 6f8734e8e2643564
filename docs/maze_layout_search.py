"""How the Small Maze and Tunnels layouts in ``models/worlds/layouts/`` were designed.

The thesis (5.4, Table 5.2) gives only statistics and oracle figures for these mazes; their
figures (5.4, 5.5) are not in the text. This script searches, by simulated annealing over which
cells are barriers, for a layout whose free cells, 8-neighbour observation classes and start-goal
distances give exactly the stated numbers (see the world docstrings in
``models/worlds/grid_maze.py`` for why the distances determine the oracle figures). It is kept
for reproducibility; the worlds load the text files, not this script.

    .venv/bin/python docs/maze_layout_search.py small --seed 2 --max-blocks 2 --steps 400000
    .venv/bin/python docs/maze_layout_search.py tunnels --seed 1 --max-blocks 0 --steps 400000

printed the first reconstructions (a few seconds each). They met every count of Table 5.2 and the
oracle figures but missed the thesis' random-controller figures (5.4: "1000 randomly initialised
policies with between one and five internal states") by about 10 standard errors: stochastic
Small Maze -599.2 +- 8.1 against -681.3, Tunnels -948.4 +- 3.0 against -917.8. ``--refine`` goes
on from a layout meeting every count: a seeded local search over layouts that keep every count
(swaps of a free square and a barrier, kept only when the free squares, the observation classes,
the start-goal distances, connectivity and the 2x2-block limit still hold), scored by the
random-controller mean of :func:`random_controller_mean` (the controllers of
``experiments/policy_search.py``'s ``bounds_run``, the same seed for every candidate, so that
candidates differ by the layout only), for a budget of ``--candidates`` scored layouts. The
result is then checked on ``--check-controllers`` controllers from another seed:

    .venv/bin/python docs/maze_layout_search.py small --seed 2 --max-blocks 2 --refine --candidates 300
    .venv/bin/python docs/maze_layout_search.py tunnels --seed 1 --max-blocks 0 --refine --candidates 300

(see ``docs/deviations.md``, issue 13, for the commands that printed the shipped layouts and the
figures they give).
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


def random_controller_mean(free, goal, starts, success, seed, controllers, episodes=10, max_steps=1000):
    """(mean, standard error) of the return of ``controllers`` random 1-5-state controllers,
    ``episodes`` episodes each, on the layout ``free``: the draws of
    ``experiments/policy_search.py``'s ``bounds_run`` (sizes uniform on 1..5, weights U[0.1, 2]),
    so the shipped layout with ``bounds_run``'s seed gives the figure in the paper tables."""
    from ignota.experiments.policy_search import random_controller_returns
    from ignota.models.worlds.barrier_maze import barrier_maze, parse_layout

    pomdp = barrier_maze(parse_layout(render(free, goal, starts)), success=success)
    per = random_controller_returns(pomdp, seed, controllers, episodes, max_steps)
    return float(per.mean()), float(per.std() / math.sqrt(controllers))


def refine(free, args, fixed_free, target, success, seed, candidates, controllers, score_seed, log=print):
    """Seeded local search from ``free`` (a layout with cost 0) towards a random-controller mean of
    ``target``: each candidate swaps one or two free squares with barriers (fixed squares stay
    free), is drawn again until it keeps cost 0 (every count of Table 5.2, the distances, the
    block limit), and is scored on the same ``controllers`` controllers (``score_seed``); it
    replaces the incumbent when it is at least as close to ``target``. ``candidates`` scored
    layouts in all. Returns the closest layout, its score, and the trajectory of scores."""
    rng = np.random.default_rng(seed)
    height, width = free.shape
    interior = [(r, c) for r in range(1, height - 1) for c in range(1, width - 1)]
    movable = [cell for cell in interior if cell not in fixed_free]
    current = free.copy()
    score, _ = random_controller_mean(current, *args[:2], success, score_seed, controllers)
    trajectory = [score]
    log(f"start: random-controller mean {score:.1f} (target {target})")
    for k in range(candidates):
        for _ in range(10_000):
            proposal = current.copy()
            for _ in range(1 + int(rng.random() < 0.5)):
                on = [cell for cell in movable if proposal[cell]]
                off = [cell for cell in movable if not proposal[cell]]
                proposal[on[rng.integers(len(on))]] = False
                proposal[off[rng.integers(len(off))]] = True
            if cost(proposal, *args) == 0:
                break
        else:
            raise RuntimeError("no valid neighbour in 10000 draws")
        new, _ = random_controller_mean(proposal, *args[:2], success, score_seed, controllers)
        if abs(new - target) <= abs(score - target):
            current, score = proposal, new
        trajectory.append(score)
        if k % 10 == 9:
            log(f"candidate {k + 1}: incumbent {score:.1f}")
    return current, score, trajectory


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
    parser.add_argument("--refine", action="store_true",
                        help="then search towards the thesis' random-controller mean (module docstring)")
    parser.add_argument("--start", default=None, help="refine this layout file instead of the one found")
    parser.add_argument("--refine-seed", type=int, default=0)
    parser.add_argument("--candidates", type=int, default=300, help="budget: scored layouts")
    parser.add_argument("--controllers", type=int, default=2000, help="controllers scoring each candidate")
    parser.add_argument("--check-controllers", type=int, default=20_000)
    args = parser.parse_args()
    if args.maze == "small":
        size = args.size or 10
        fixed = {(r, 1) for r in range(1, size - 1)} | {(size - 2, size - 2)}
        spec = (44, 38, (7, 14), False)
        target = -681.3
    else:
        size = args.size or 20
        fixed = {(1, 1), (size - 2, 1), (size - 2, size - 2)}
        spec = (165, 44, (30, 31), True)
        target = -917.8
    goal, starts = (1, 1), [(size - 2, 1), (size - 2, size - 2)]
    if args.start:
        rows = [line for line in open(args.start).read().splitlines() if line.strip()]
        free = np.array([[ch != "#" for ch in line] for line in rows])
    else:
        free, step = search(size, size, *spec, fixed, args.seed, args.steps, args.max_blocks)
        if free is None:
            print("no layout found")
            return
        print(f"found after {step} steps; {open_blocks(free)} open 2x2 blocks")
        print(render(free, goal, starts))
    if not args.refine:
        return
    cost_args = (goal, starts, *spec, args.max_blocks)
    if cost(free, *cost_args) != 0:
        print("the start layout does not meet every count")
        return
    free, score, _ = refine(free, cost_args, fixed, target, 0.875, args.refine_seed, args.candidates,
                            args.controllers, score_seed=args.refine_seed + 1000)
    check, se = random_controller_mean(free, goal, starts, 0.875, args.refine_seed + 2000, args.check_controllers)
    print(f"refined: {score:.1f} on the scoring controllers; check on {args.check_controllers} others: "
          f"{check:.1f} +- {se:.1f} (target {target}, {100 * (check - target) / abs(target):+.1f}%)")
    print(render(free, goal, starts))


if __name__ == "__main__":
    main()
