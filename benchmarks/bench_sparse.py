"""Sparse models end to end (issue 14, part 1): ours and SARSOP side by side, at the same time.

For each problem, ``ignota solve FILE --method hsvi --time-limit T --json --quiet`` and SARSOP's
``pomdpsol --timeout T`` are started together (so both see the same machine load); the table
gives each one's lower and upper bound at ``V*(b0)``, wall seconds, CPU seconds and peak memory
(``os.wait4``'s rusage of each process). SARSOP's ``--timeout`` counts its own CPU time, ours
counts wall time: on a loaded machine that favours SARSOP, so the CPU seconds are printed too.

Problems: RockSample[7,8] (``../shared/data/pomdp/RockSample_7_8.pomdpx``, read as a sparse model),
and ``tag``: a Tag game built here after Pineau, Gordon and Thrun (2003) -- 29 cells (a 10 x 2
corridor with a 3 x 3 room above columns 5-7), robot and opponent positions plus a tagged state
per robot cell (870 states), actions N S E W tag, observations the robot's cell or "same cell"
(30), reward -1 a move, +10 / -10 for a tag that hits / misses, the opponent moving away from the
robot with probability 0.8 (0.4 along each axis, blocked moves stay) and staying otherwise;
discount 0.95. Written as a ``.POMDP`` file (for SARSOP), which our reader keeps sparse.

Run: ``.venv/bin/python benchmarks/bench_sparse.py [--seconds 20] [--sarsop /tmp/peers/sarsop/src/pomdpsol]
[--problems rocksample tag]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "pomdp"


def tag_pomdp():
    """The 870-state Tag game described in the module docstring (a dense build, then sparse)."""
    from ignota.models import TabularPOMDP

    cells = [(x, y) for y in range(2) for x in range(10)] + [(x, y) for y in range(2, 5) for x in range(5, 8)]
    where = {c: i for i, c in enumerate(cells)}
    n_c = len(cells)  # 29
    moves = [(0, 1), (0, -1), (1, 0), (-1, 0)]  # N S E W

    def step(c, d):
        nxt = (cells[c][0] + d[0], cells[c][1] + d[1])
        return where.get(nxt, c)

    n_s = n_c * n_c + n_c  # (robot, opponent) and (robot, tagged)
    tagged = lambda r: n_c * n_c + r  # noqa: E731
    n_a, n_o = 5, n_c + 1
    t = np.zeros((n_a, n_s, n_s))
    z = np.zeros((n_a, n_s, n_o))
    r = np.zeros((n_a, n_s))
    for rob in range(n_c):
        for a in range(n_a):
            t[a, tagged(rob), tagged(rob)] = 1.0
            z[a, tagged(rob), rob] = 1.0
        for opp in range(n_c):
            s = rob * n_c + opp
            (rx, ry), (ox, oy) = cells[rob], cells[opp]
            # the opponent's move: away along x (0.4) and along y (0.4), else stay
            away = np.zeros(n_c)
            away[opp] += 0.2
            for axis, (mine, theirs) in enumerate(((rx, ox), (ry, oy))):
                dirs = [d for d in moves if d[axis] != 0 and (theirs - mine) * d[axis] >= 0]
                for d in dirs:
                    away[step(opp, d)] += 0.4 / len(dirs)
            for a in range(4):
                nr = step(rob, moves[a])
                t[a, s, nr * n_c:(nr + 1) * n_c] = away
                r[a, s] = -1.0
            if rob == opp:
                t[4, s, tagged(rob)] = 1.0
                r[4, s] = 10.0
            else:
                t[4, s, rob * n_c:(rob + 1) * n_c] = away
                r[4, s] = -10.0
            for a in range(n_a):
                z[a, s, n_c if rob == opp else rob] = 1.0
    b0 = np.zeros(n_s)
    b0[:n_c * n_c] = 1.0 / (n_c * n_c)
    return TabularPOMDP.from_arrays(t, z, r, b0, discount=0.95, name="tag").to_sparse()


def _bounds_from_sarsop(text: str) -> tuple[float, float]:
    rows = [line.split() for line in text.splitlines() if re.match(r"^\s*\d+(\.\d+)?\s+\d+\s+\d+\s+-?\d", line)]
    if not rows:
        return float("nan"), float("nan")
    return float(rows[-1][3]), float(rows[-1][4])


def side_by_side(path: Path, seconds: float, sarsop: str | None, out: Path) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    ours_cmd = [str(ROOT / ".venv" / "bin" / "ignota"), "solve", str(path), "--method", "hsvi",
                "--time-limit", str(seconds), "--json", "--quiet"]
    procs = {}
    start = time.perf_counter()
    with open(out / "ours.json", "w") as f_ours, open(out / "sarsop.txt", "w") as f_sar:
        procs["ours"] = subprocess.Popen(ours_cmd, stdout=f_ours, stderr=subprocess.STDOUT, env=env)
        if sarsop:
            procs["sarsop"] = subprocess.Popen([sarsop, "--timeout", str(seconds), "--precision", "0.001",
                                                "-o", str(out / "sarsop.policy"), str(path)],
                                               stdout=f_sar, stderr=subprocess.STDOUT, cwd=out)
        usage = {}
        while len(usage) < len(procs):
            pid, _, ru = os.wait4(-1, 0)
            name = next(k for k, p in procs.items() if p.pid == pid)
            usage[name] = (time.perf_counter() - start, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024)
    row = {"problem": path.name}
    data = json.loads((out / "ours.json").read_text())
    row["ours"] = {"lower": data["lower"], "upper": data["upper"], "solver_seconds": data["seconds"],
                   "trials": data["trials"], "wall": usage["ours"][0], "cpu": usage["ours"][1],
                   "peak_mb": usage["ours"][2]}
    if sarsop:
        lo, up = _bounds_from_sarsop((out / "sarsop.txt").read_text())
        row["sarsop"] = {"lower": lo, "upper": up, "wall": usage["sarsop"][0], "cpu": usage["sarsop"][1],
                         "peak_mb": usage["sarsop"][2]}
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--sarsop", default="/tmp/peers/sarsop/src/pomdpsol")
    parser.add_argument("--problems", nargs="+", default=["rocksample", "tag"])
    parser.add_argument("--out", default=None, help="folder for the runs' outputs (default: a temporary one)")
    args = parser.parse_args(argv)
    sarsop = args.sarsop if args.sarsop and Path(args.sarsop).exists() else None
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_sparse_"))
    for name in args.problems:
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        if name == "rocksample":
            path = DATA / "RockSample_7_8.pomdpx"
        elif name == "tag":
            from ignota.models.pomdp_file import write_pomdp

            path = folder / "tag.POMDP"
            write_pomdp(tag_pomdp().to_dense(), path)
        else:
            path = Path(name)
        row = side_by_side(path, args.seconds, sarsop, folder)
        print(json.dumps(row), flush=True)
        o, s = row["ours"], row.get("sarsop")
        line = (f"{row['problem']}: ours [{o['lower']:.4f}, {o['upper']:.4f}] {o['trials']} trials, wall {o['wall']:.1f} s, "
                f"cpu {o['cpu']:.1f} s, peak {o['peak_mb']:.0f} MB")
        if s:
            line += (f" | SARSOP [{s['lower']:.4f}, {s['upper']:.4f}] wall {s['wall']:.1f} s, cpu {s['cpu']:.1f} s, "
                     f"peak {s['peak_mb']:.0f} MB | our lower vs SARSOP {100 * (o['lower'] - s['lower']) / abs(s['lower']):+.1f}%")
        print(line, file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
