"""Planning benchmarks (issue 3): HSVI, exact value iteration and lookahead against the reference
solvers of ../shared/reference/values.md.

    .venv/bin/python benchmarks/bench_planning.py [--quick] [--exact-limit SECONDS]
    .venv/bin/python benchmarks/bench_planning.py --side-by-side [--limit 20] [--small-limit 10]
        [--problems a.pomdp,b.POMDP] [--sarsop PATH] [--zmdp PATH] [--json FILE]

``--cpu-matched``: per problem, ours and SARSOP started together, each given ``--limit`` seconds
of CPU (SARSOP's ``--timeout`` counts its CPU time; ours runs :class:`HSVI` in a child process
until its CPU time since the model was read passes the limit, setup included, the fast informed
bound given a tenth and its policy iteration a third of the limit in wall-clock seconds, as
:func:`~ignota.policies.hsvi.hsvi` does). A loaded machine gives the two different shares of
the wall clock; this compares them per CPU second. Problems are file names in the shared data,
paths, or ``tag`` (the 870-state Tag game of benchmarks/bench_sparse.py, written to a
``.POMDP`` file for SARSOP); the default is RockSample[7,8], tag and the four medium problems.

    .venv/bin/python benchmarks/bench_planning.py --cpu-matched [--limit 20] [--problems ...] [--json FILE]

``--side-by-side``: per problem, ``ignota solve --method hsvi --gap 0.001 --time-limit T`` started
together with SARSOP's ``pomdpsol --timeout T --precision 0.001`` (one per core, the same load),
then again together with ZMDP's ``zmdp solve -s hsvi -p 0.001 -t T``; T is ``--limit`` on
hallway, hallway2, tiger-grid and machine and ``--small-limit`` on the small problems (where the
question is which solver reaches gap 0.001 within T). Peers built outside the tree; each is
skipped when its binary is absent. Our ``seconds`` are ignota's own (setup included, the
process start and imports not).

Prints, per problem, our figures beside SARSOP's and ZMDP's (C++; measured on this kind of
machine, not in this run) as ratios:

- HSVI on tiger.95 and 4x3.95: seconds to gap 0.01 (reference: SARSOP 0.01 / 0.09 s, ZMDP
  0.03 / 0.03 s; goal: within 1 s);
- HSVI on hallway, hallway2, tiger-grid: bounds at 10, 30 and 60 s (goal: lower bound within 5 %
  of SARSOP's at 60 s, gap no wider);
- exact value iteration (incremental pruning) on tiger.95: seconds to converge (pomdp-solve
  about 1.8 s), V(b0) and the number of vectors;
- depth-7 lookahead per decision on the chapter 6 4x3 (``grid-4x3``, discount 0.75), and on
  4x3.95 for comparison, against depth 3 in the same run (the baseline).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("IGNOTA_SHARED", ROOT.parent / "shared")) / "data" / "pomdp"

SARSOP_SMALL = {"tiger.95.POMDP": 0.01, "4x3.95.POMDP": 0.09}
ZMDP_SMALL = {"tiger.95.POMDP": 0.03, "4x3.95.POMDP": 0.03}
# lower, upper at 10, 30, 60 s
SARSOP_LARGE = {
    "hallway.pomdp": {10: (0.972, 1.219), 30: (0.988, 1.209), 60: (0.9941, 1.2064)},
    "hallway2.pomdp": {10: (0.297, 0.924), 30: (0.339, 0.908), 60: (0.3569, 0.9035)},
    "tiger-grid.pomdp": {10: (2.158, 2.541), 30: (2.239, 2.534), 60: (2.2553, 2.5315)},
}
ZMDP_LARGE = {
    "hallway.pomdp": {10: (0.862, 1.208), 30: (0.913, 1.203), 60: (0.9259, 1.1995)},
    "hallway2.pomdp": {10: (0.298, 0.907), 30: (0.314, 0.899), 60: (0.3302, 0.8941)},
    "tiger-grid.pomdp": {10: (1.845, 2.538), 30: (1.970, 2.535), 60: (2.0472, 2.5294)},
}


def _bounds_at(trace: list[dict], t: float) -> tuple[float, float]:
    last = trace[0]
    for row in trace:
        if row["seconds"] > t:
            break
        last = row
    return last["lower"], last["upper"]


def bench_small(results: dict) -> None:
    from ignota.models import read_pomdp
    from ignota.policies.hsvi import hsvi

    print("\nHSVI, time to gap 0.01 at b0 (SARSOP, ZMDP: C++, from values.md)")
    print(f"{'problem':16s} {'ours s':>8s} {'bounds':>24s} {'trials':>7s} {'vs SARSOP':>10s} {'vs ZMDP':>9s} goal 1 s")
    for name in SARSOP_SMALL:
        p = read_pomdp(DATA / name)
        start = time.perf_counter()
        r = hsvi(p, gap=0.01, time_limit=120)
        total = time.perf_counter() - start  # includes the FIB/MDP initial bounds
        ratio_s, ratio_z = total / SARSOP_SMALL[name], total / ZMDP_SMALL[name]
        print(f"{name:16s} {total:8.2f} [{r.lower:10.5f}, {r.upper:10.5f}] {r.trials:7d} {ratio_s:9.0f}x {ratio_z:8.0f}x "
              f"{'met' if total <= 1 and r.converged else 'missed'}")
        results[name] = {"seconds": total, "run_seconds": r.seconds, "lower": r.lower, "upper": r.upper,
                         "trials": r.trials, "converged": r.converged}


def bench_large(results: dict, limit: float) -> None:
    from ignota.models import read_pomdp
    from ignota.policies.hsvi import hsvi

    print(f"\nHSVI anytime bounds (limit {limit:g} s), beside SARSOP and ZMDP HSVI2")
    for name, ref in SARSOP_LARGE.items():
        p = read_pomdp(DATA / name)
        r = hsvi(p, gap=1e-3, time_limit=limit)
        rows = {}
        for t in (10, 30, 60):
            if t > limit + 1e-9:
                continue
            lo, up = _bounds_at(r.trace, t)
            s_lo, s_up = ref[t]
            z_lo, z_up = ZMDP_LARGE[name][t]
            rows[t] = {"lower": lo, "upper": up}
            print(f"{name:16s} {t:3d} s  ours [{lo:.4f}, {up:.4f}] gap {up - lo:.4f} | SARSOP [{s_lo:.4f}, {s_up:.4f}] "
                  f"gap {s_up - s_lo:.4f} | ZMDP [{z_lo:.4f}, {z_up:.4f}] | lower/SARSOP {lo / s_lo:.3f}, "
                  f"gap/SARSOP {(up - lo) / (s_up - s_lo):.2f}")
        results[name] = {"bounds": rows, "trials": r.trials, "alpha_vectors": len(r.alpha),
                         "upper_points": r.upper_points}
        if limit >= 60:
            lo, up = rows[60]["lower"], rows[60]["upper"]
            s_lo, s_up = ref[60]
            print(f"{'':16s} goal at 60 s: lower within 5 % of SARSOP: {'met' if lo >= 0.95 * s_lo else 'missed'}"
                  f" ({100 * (1 - lo / s_lo):.1f} % below); gap no wider: {'met' if up - lo <= s_up - s_lo else 'missed'}")


def bench_exact(results: dict, limit: float) -> None:
    from ignota.models import read_pomdp
    from ignota.policies.exact_value_iteration import exact_value_iteration

    p = read_pomdp(DATA / "tiger.95.POMDP")
    r = exact_value_iteration(p, epsilon=1e-6, time_limit=limit)
    v = float(r.alpha.values(p.initial_belief))
    print(f"\nexact VI (incremental pruning) on tiger.95: {r.seconds:.1f} s, {r.epochs} epochs, "
          f"{len(r.alpha)} vectors (peak {max(r.sizes)}), V(b0) = {v:.6f} (pomdp-solve 19.371368, 9 vectors, 1.8 s): "
          f"{r.seconds / 1.8:.0f}x pomdp-solve's time, converged {r.converged}")
    results["exact tiger.95"] = {"seconds": r.seconds, "epochs": r.epochs, "vectors": len(r.alpha),
                                 "peak": max(r.sizes), "value": v, "converged": r.converged}


def bench_lookahead(results: dict, repeats: int) -> None:
    from ignota.models import read_pomdp
    from ignota.models.worlds import make_world
    from ignota.policies.lookahead import LookaheadPolicy

    print("\nlookahead per decision at b0 (median of repeats; baseline depth 3 in the same run)")
    for label, p in [("grid-4x3 (ch. 6, 0.75)", make_world("grid-4x3")),
                     ("4x3.95 at 0.75", read_pomdp(DATA / "4x3.95.POMDP").replace(discount=0.75))]:
        times = {}
        for depth in (3, 7):
            policy = LookaheadPolicy(p, depth)
            runs = []
            for _ in range(repeats):
                start = time.perf_counter()
                policy.action(p.initial_belief)
                runs.append(time.perf_counter() - start)
            times[depth] = sorted(runs)[len(runs) // 2]
        print(f"{label:24s} depth 3 {1000 * times[3]:8.1f} ms, depth 7 {1000 * times[7]:8.1f} ms "
              f"({times[7] / times[3]:.0f}x depth 3); goal well under 1 s: {'met' if times[7] < 0.5 else 'missed'}")
        results[f"lookahead {label}"] = {"depth3": times[3], "depth7": times[7]}


# --------------------------------------------------------------------------- side by side
SIDE_LARGE = ["hallway.pomdp", "hallway2.pomdp", "tiger-grid.pomdp", "machine.pomdp"]
SIDE_SMALL = ["tiger.95.POMDP", "4x3.95.POMDP", "cheese.95.POMDP", "4x4.95.pomdp", "shuttle.95.POMDP",
              "parr95.95.POMDP", "stand-tiger.95.pomdp", "tiger.aaai.POMDP", "1d.POMDP", "1d.noisy.pomdp",
              "aloha-10max.POMDP", "uav-search.raissa-bravo.orig.POMDP"]


def _ours_command(path: Path, limit: float, gap: float) -> list[str]:
    return [sys.executable, "-m", "ignota", "solve", str(path), "--method", "hsvi", "--time-limit", f"{limit:g}",
            "--gap", f"{gap:g}", "--json", "--quiet"]


def _parse_ours(text: str) -> dict:
    r = json.loads(text)
    return {"lower": r["lower"], "upper": r["upper"], "seconds": r["seconds"], "converged": r["converged"],
            "trials": r["trials"]}


def _parse_sarsop(text: str) -> dict:
    """The last row of pomdpsol's progress table (time, trials, backups, lower, upper, ...)."""
    rows = [line.split() for line in text.splitlines() if line.strip()[:1].isdigit()]
    rows = [r for r in rows if len(r) >= 5]
    t, _, _, lo, up = rows[-1][:5]
    return {"lower": float(lo), "upper": float(up), "seconds": float(t),
            "converged": "precision reached" in text.lower() or float(up) - float(lo) <= 1.0001e-3}


def _parse_zmdp(text: str) -> dict:
    """The last ``bounds [L .. U]`` line of ``zmdp solve`` (its first column is seconds)."""
    import re

    hits = re.findall(r"^(\d+)\s.*bounds \[\s*(\S+)\s*\.\.\s*(\S+)\]", text, re.M)
    t, lo, up = hits[-1]
    return {"lower": float(lo), "upper": float(up), "seconds": float(t), "converged": float(up) - float(lo) <= 1.0001e-3}


def _pair(ours: list[str], peer: list[str], cwd: str, wall: float) -> tuple[str, str, dict]:
    """Run our command and the peer's at the same time (one per core, so that both see the same
    load); returns their standard outputs (stderr appended for the peer) and each one's wall and
    CPU seconds. SARSOP's ``--timeout`` counts CPU time, which on a loaded machine runs past the
    wall clock: the peer is stopped at ``wall`` seconds (SIGINT, then SIGKILL 2 s later) and its
    last progress row read (line-buffered through ``stdbuf``, so nothing is lost)."""
    import shutil
    import signal
    import subprocess
    import threading

    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    if shutil.which("stdbuf"):
        peer = ["stdbuf", "-oL", "-eL", *peer]
    times: dict = {}
    outputs: dict = {}

    def run(label: str, command: list[str], workdir, limit: float | None) -> None:
        start = time.perf_counter()
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT if label == "peer"
                                else subprocess.DEVNULL, text=True, env=env, cwd=workdir)
        timer = None
        if limit is not None:
            def stop() -> None:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
                    threading.Timer(2.0, lambda: proc.poll() is None and proc.kill()).start()
            timer = threading.Timer(limit, stop)
            timer.start()
        outputs[label] = proc.stdout.read()
        _, _, usage = os.wait4(proc.pid, 0)
        proc.returncode = 0
        if timer is not None:
            timer.cancel()
        times[label] = {"wall": time.perf_counter() - start, "cpu": usage.ru_utime + usage.ru_stime}

    threads = [threading.Thread(target=run, args=("ours", ours, ROOT, None)),
               threading.Thread(target=run, args=("peer", peer, cwd, wall))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return outputs["ours"], outputs["peer"], times


def bench_side_by_side(results: dict, names: list[str], limit: float, gap: float, sarsop: str | None,
                       zmdp: str | None) -> None:
    """Ours beside SARSOP and ZMDP HSVI2, each pair started together, one problem at a time.
    Our figures come twice (once beside each peer), each from its own process (setup and the
    first call's compilation included in ``seconds``)."""
    import tempfile

    work = tempfile.mkdtemp(prefix="bench_planning_")
    print(f"\nside by side, {limit:g} s, gap {gap:g} (ours | SARSOP | ZMDP HSVI2; lower, upper, seconds)")
    for name in names:
        path = DATA / name
        row: dict = {}
        for label, exe in (("sarsop", sarsop), ("zmdp", zmdp)):
            if not exe or not Path(exe).exists():
                continue
            if label == "sarsop":
                peer = [exe, "--timeout", f"{limit:g}", "--precision", f"{gap:g}", "-o", f"{work}/out.policy", str(path)]
            else:  # zmdp infers the format from a lower-case ".pomdp" ending
                link = Path(work) / (path.stem + ".pomdp")
                if not link.exists():
                    link.symlink_to(path)
                peer = [exe, "solve", "-s", "hsvi", "-p", f"{gap:g}", "-t", f"{limit:g}", "-o", f"{work}/out.zpolicy",
                        str(link)]
            out_ours, out_peer, times = _pair(_ours_command(path, limit, gap), peer, work, limit + 1.0)
            try:
                row[f"ours_{label}"] = {**_parse_ours(out_ours), "process": times["ours"]}
            except (ValueError, KeyError):
                row[f"ours_{label}"] = {"error": out_ours.strip()[-200:]}
            try:
                row[label] = {**(_parse_sarsop if label == "sarsop" else _parse_zmdp)(out_peer), "process": times["peer"]}
            except (ValueError, IndexError):
                row[label] = {"error": out_peer.strip()[-200:]}
        results[f"side {name}"] = row

        def cell(r: dict | None) -> str:
            if not r:
                return "-"
            if "error" in r:
                return "error"
            mark = " *" if r["converged"] else ""
            return f"[{r['lower']:.4f}, {r['upper']:.4f}] {r['seconds']:.1f} s (cpu {r['process']['cpu']:.0f}){mark}"

        ours = [row.get(k) for k in ("ours_sarsop", "ours_zmdp")]
        ratio = ""
        if row.get("sarsop") and "error" not in row["sarsop"] and ours[0] and "error" not in ours[0]:
            s_lo = row["sarsop"]["lower"]
            ratio = f"  lower vs SARSOP {100 * (ours[0]['lower'] - s_lo) / abs(s_lo):+.1f} %" if s_lo else ""
        print(f"{name:36s} ours {cell(ours[0])} / {cell(ours[1])} | SARSOP {cell(row.get('sarsop'))} | "
              f"ZMDP {cell(row.get('zmdp'))}{ratio}", flush=True)
    print("(* converged to the gap)")


CPU_MATCHED = ["RockSample_7_8.pomdpx", "tag", "hallway.pomdp", "hallway2.pomdp", "tiger-grid.pomdp", "machine.pomdp"]


def _problem_path(name: str, work: str) -> Path:
    """A shared-data file name, a path, or ``tag`` (written once to ``work``)."""
    if name == "tag":
        path = Path(work) / "tag.POMDP"
        if not path.exists():
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from bench_sparse import tag_pomdp

            from ignota.models import write_pomdp

            write_pomdp(tag_pomdp().to_dense(), path)
        return path
    return Path(name) if Path(name).exists() else DATA / name


def ours_cpu(path: Path, limit: float, gap: float = 1e-3) -> dict:
    """HSVI on ``path`` until ``limit`` seconds of this process's CPU time since the model was read
    (setup included), in :meth:`HSVI.run` calls of the CPU seconds left (a run is wall-clock
    limited, and uses at most that much CPU)."""
    from ignota.models import read_pomdp, read_pomdpx
    from ignota.policies.hsvi import HSVI

    pomdp = read_pomdpx(path) if path.suffix.lower() == ".pomdpx" else read_pomdp(path)
    cpu, wall = time.process_time(), time.perf_counter()
    solver = HSVI(pomdp, deadline=wall + limit / 10, mdp_deadline=wall + limit / 3)
    while True:
        result = solver.run(gap=gap, time_limit=max(0.3, limit - (time.process_time() - cpu)))
        if result.converged or time.process_time() - cpu >= limit:
            break
    return {"lower": result.lower, "upper": result.upper, "converged": result.converged, "trials": result.trials,
            "cpu": time.process_time() - cpu, "wall": time.perf_counter() - wall, "vectors": len(result.alpha),
            "points": result.upper_points, "sparse_beliefs": solver.sparse_beliefs}


def bench_cpu_matched(results: dict, names: list[str], limit: float, gap: float, sarsop: str | None) -> None:
    """Ours and SARSOP, each ``limit`` CPU seconds, started together per problem (see the module
    docstring); the ratio of the lower bounds is from the same run."""
    import subprocess
    import tempfile

    work = tempfile.mkdtemp(prefix="bench_planning_cpu_")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    print(f"\nCPU-matched, {limit:g} s of CPU each, gap {gap:g} (ours | SARSOP; lower, upper, CPU and wall seconds)")
    for name in names:
        path = _problem_path(name, work)
        ours = subprocess.Popen([sys.executable, __file__, "--ours-cpu", str(path), "--limit", f"{limit:g}"],
                                stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        row: dict = {}
        if sarsop and Path(sarsop).exists():
            start = time.perf_counter()
            peer = subprocess.Popen([sarsop, "--timeout", f"{limit:g}", "--precision", f"{gap:g}", "-o",
                                     f"{work}/out.policy", str(path)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True, cwd=work)
            text = peer.stdout.read()
            _, _, usage = os.wait4(peer.pid, 0)
            try:
                row["sarsop"] = {**_parse_sarsop(text), "cpu": usage.ru_utime + usage.ru_stime,
                                 "wall": time.perf_counter() - start}
            except (ValueError, IndexError):
                row["sarsop"] = {"error": text.strip()[-200:]}
        out, _ = ours.communicate()
        try:
            row["ours"] = json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            row["ours"] = {"error": out.strip()[-200:]}
        results[f"cpu {name}"] = row
        o, r = row["ours"], row.get("sarsop")
        ours_cell = "error" if "error" in o else (f"[{o['lower']:.4f}, {o['upper']:.4f}] cpu {o['cpu']:.1f} wall "
                                                  f"{o['wall']:.0f} trials {o['trials']}{' *' if o['converged'] else ''}")
        peer_cell = "-" if not r else "error" if "error" in r else (f"[{r['lower']:.4f}, {r['upper']:.4f}] cpu {r['cpu']:.1f} "
                                                                     f"wall {r['wall']:.0f}")
        ratio = ""
        if r and "error" not in r and "error" not in o and r["lower"]:
            ratio = f"  lower vs SARSOP {100 * (o['lower'] - r['lower']) / abs(r['lower']):+.2f} %"
        print(f"{name:24s} ours {ours_cell} | SARSOP {peer_cell}{ratio}", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="10 s HSVI runs, exact VI for 30 s")
    parser.add_argument("--exact-limit", type=float, default=1200.0, help="time limit of exact VI (s)")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    parser.add_argument("--cpu-matched", action="store_true",
                        help="ours and SARSOP, each --limit seconds of CPU, started together, per problem")
    parser.add_argument("--ours-cpu", default=None, help=argparse.SUPPRESS)  # the child process of --cpu-matched
    parser.add_argument("--side-by-side", action="store_true",
                        help="only the side-by-side runs: ours beside SARSOP and ZMDP, started together, per problem")
    parser.add_argument("--limit", type=float, default=20.0, help="side by side: seconds per run (large problems)")
    parser.add_argument("--small-limit", type=float, default=10.0, help="side by side: seconds per run (small problems)")
    parser.add_argument("--problems", default=None, help="side by side: comma-separated file names (default: all)")
    parser.add_argument("--sarsop", default="/tmp/peers/sarsop/src/pomdpsol", help="SARSOP's pomdpsol (skipped when absent)")
    parser.add_argument("--zmdp", default="/tmp/peers/zmdp/bin/linux6/zmdp", help="ZMDP's zmdp (skipped when absent)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    if not DATA.exists():
        print(f"shared data not found at {DATA}", file=sys.stderr)
        return 1
    print(f"one torch thread; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at start")
    results: dict = {}
    if args.ours_cpu:
        print(json.dumps(ours_cpu(Path(args.ours_cpu), args.limit)), flush=True)
        return 0
    if args.cpu_matched:
        chosen = args.problems.split(",") if args.problems else CPU_MATCHED
        bench_cpu_matched(results, chosen, args.limit, 1e-3, args.sarsop)
        _write_json(args.json, results)
        return 0
    if args.side_by_side:
        chosen = args.problems.split(",") if args.problems else SIDE_LARGE + SIDE_SMALL
        for name in chosen:
            limit = args.limit if name in SIDE_LARGE else args.small_limit
            bench_side_by_side(results, [name], limit, 1e-3, args.sarsop, args.zmdp)
        _write_json(args.json, results)
        return 0
    bench_lookahead(results, 3 if args.quick else 7)
    bench_small(results)
    bench_large(results, 10.0 if args.quick else 60.0)
    bench_exact(results, 30.0 if args.quick else args.exact_limit)
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end")
    _write_json(args.json, results)
    return 0


def _write_json(name: str | None, results: dict) -> None:
    if name:
        tmp = Path(name).with_suffix(".tmp")
        tmp.write_text(json.dumps(results, indent=1))
        os.replace(tmp, name)


if __name__ == "__main__":
    raise SystemExit(main())
