"""Ours beside SARSOP and ZMDP on a folder of problem files this project was not tuned on.

Usage::

    python benchmarks/bench_unseen.py FOLDER [--limit 20] [--gap 0.001] [--json FILE]
        [--sarsop PATH] [--zmdp PATH] [--exact-states 30] [--only a.POMDP,b.pomdpx]

For every ``.POMDP`` / ``.pomdp`` / ``.pomdpx`` file in FOLDER (sorted by name):

- ``ignota info FILE --json`` (states, actions, observations, discount), or its one-line refusal;
- ``ignota solve FILE --method hsvi --time-limit T --gap G --json --quiet``;
- on files with at most ``--exact-states`` states, also ``--method exact`` and
  ``--method value-iteration`` under the same limit;
- SARSOP's ``pomdpsol --timeout T --precision G`` and ZMDP's ``zmdp solve -s hsvi -p G -t T``
  (ZMDP reads only Cassandra's format, and infers it from a lower-case ``.pomdp`` ending, so the
  file is linked under that name); a peer whose program is absent is skipped.

The runs are one after the other, not together: on a shared machine each then sees the same
kind of load, and each process's CPU seconds are recorded (``os.wait4``) beside its wall seconds.
SARSOP's ``--timeout`` counts CPU time, so it is also stopped at 3 T of wall clock
(``--peer-wall``), and the row also gives SARSOP's bounds at its progress row nearest below the
CPU seconds our process used (imports and setup included: the CPU-matched comparison). "to gap" is
the solver's own time when it stopped with ``upper - lower <= G`` (ours: ``seconds``, setup
included; SARSOP: its last progress row, CPU seconds; ZMDP: its last bounds line, seconds), and
``-`` when it did not get there.

Every row also checks the brackets against each other: every solver's ``[lower, upper]`` must
contain V*(b0), so any two must overlap (to 1e-5 relative, the peers' printed precision); a
row where ours does not overlap a peer's is marked ``FALSE BRACKET`` (recomputed from the
stored figures on a rerun). ``--json`` keeps every figure and is read back on a rerun
(finished files are skipped), so an interrupted sweep resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SUFFIXES = (".pomdp", ".pomdpx")


def _run(command: list[str], cwd: str | None = None, wall: float | None = None) -> dict:
    """Run ``command``; its stdout, stderr, exit code, wall and CPU seconds. Stopped (SIGINT,
    then SIGKILL 2 s later) after ``wall`` seconds when given."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    if shutil.which("stdbuf") and not command[0].endswith("python") and "-m" not in command[:3]:
        command = ["stdbuf", "-oL", "-eL", *command]  # a peer's last progress row survives a stop
    start = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(command, stdout=out, stderr=err, text=True, env=env, cwd=cwd)
        timer = None
        if wall is not None:
            def stop() -> None:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
                    threading.Timer(2.0, lambda: proc.poll() is None and proc.kill()).start()
            timer = threading.Timer(wall, stop)
            timer.start()
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        if timer is not None:
            timer.cancel()
        out.seek(0)
        err.seek(0)
        return {"rc": proc.returncode, "stdout": out.read(), "stderr": err.read(),
                "wall": time.perf_counter() - start, "cpu": usage.ru_utime + usage.ru_stime}


def _ignota(*args: str) -> list[str]:
    return [sys.executable, "-m", "ignota", *args]


def info(path: Path) -> dict:
    r = _run(_ignota("info", str(path), "--json"))
    if r["rc"] != 0:
        return {"error": _last_line(r["stderr"]), "rc": r["rc"], "traceback": "Traceback" in r["stderr"]}
    d = json.loads(r["stdout"])
    return {k: d.get(k) for k in ("states", "actions", "observations", "discount", "sparse")} | {"wall": r["wall"]}


def _last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1][:300] if lines else ""


def ours(path: Path, method: str, limit: float, gap: float) -> dict:
    command = _ignota("solve", str(path), "--method", method, "--time-limit", f"{limit:g}", "--json", "--quiet")
    if method == "hsvi":
        command += ["--gap", f"{gap:g}"]
    r = _run(command, wall=3 * limit + 60)
    row = {"rc": r["rc"], "wall": r["wall"], "cpu": r["cpu"], "traceback": "Traceback" in r["stderr"]}
    if r["rc"] != 0:
        return row | {"error": _last_line(r["stderr"])}
    d = json.loads(r["stdout"])
    row |= {"lower": d["lower"], "upper": d["upper"], "seconds": d["seconds"]}
    row["converged"] = (row["lower"] is not None and row["upper"] is not None
                        and row["upper"] - row["lower"] <= gap * (1 + 1e-9))
    return row


def parse_sarsop(text: str) -> dict:
    """The last row of pomdpsol's progress table (time, trials, backups, lower, upper, ...)."""
    rows = [line.split() for line in text.splitlines() if line.strip()[:1].isdigit()]
    rows = [r for r in rows if len(r) >= 5 and _floats(r[:5])]
    if not rows:
        raise ValueError("no progress row")
    t, _, _, lo, up = rows[-1][:5]
    return {"lower": float(lo), "upper": float(up), "seconds": float(t),
            "converged": "precision reached" in text.lower(),
            "rows": [[float(r[0]), float(r[3]), float(r[4])] for r in rows]}


def at_cpu(rows: list, seconds: float) -> tuple[float, float] | None:
    """SARSOP's bounds at its last progress row no later than ``seconds`` of its CPU time
    (its table's time column), or None before its first row."""
    before = [r for r in rows if r[0] <= seconds]
    return (before[-1][1], before[-1][2]) if before else None


def parse_zmdp(text: str) -> dict:
    """The last ``bounds [L .. U]`` line of ``zmdp solve`` (its first column is seconds)."""
    hits = re.findall(r"^(\d+)\s.*bounds \[\s*(\S+)\s*\.\.\s*(\S+)\]", text, re.M)
    if not hits:
        raise ValueError("no bounds line")
    t, lo, up = hits[-1]
    return {"lower": float(lo), "upper": float(up), "seconds": float(t),
            "converged": "reached target" in text}


def _floats(tokens: list[str]) -> bool:
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return True


def peer(label: str, exe: str, path: Path, limit: float, gap: float, work: str, wall_factor: float = 3.0) -> dict:
    """One run of SARSOP (``label`` "sarsop") or ZMDP ("zmdp"), stopped after ``wall_factor * limit``
    seconds of wall clock; its last bounds (and SARSOP's progress rows)."""
    if label == "sarsop":
        command = [exe, "--timeout", f"{limit:g}", "--precision", f"{gap:g}", "-o", f"{work}/out.policy", str(path)]
    else:
        if path.suffix.lower() != ".pomdp":
            return {"error": "skipped (ZMDP reads only .pomdp)"}
        link = Path(work) / (path.stem + ".pomdp")
        if link.exists() or link.is_symlink():
            link.unlink()
        link.symlink_to(path.resolve())
        command = [exe, "solve", "-s", "hsvi", "-p", f"{gap:g}", "-t", f"{limit:g}", "-o", f"{work}/out.zpolicy",
                   str(link)]
    r = _run(command, cwd=work, wall=wall_factor * limit)
    text = r["stdout"] + "\n" + r["stderr"]
    try:
        parsed = (parse_sarsop if label == "sarsop" else parse_zmdp)(text)
    except ValueError:
        return {"error": _last_line(text), "rc": r["rc"], "wall": r["wall"], "cpu": r["cpu"]}
    return parsed | {"rc": r["rc"], "wall": r["wall"], "cpu": r["cpu"]}


def overlaps(a: dict, b: dict) -> bool:
    """Whether two brackets overlap (both contain V*(b0) when both are true), to 1e-5 relative:
    SARSOP prints six significant digits (on test04.pomdp its lower = upper = 51.6905 where
    V*(b0) = 51.690560 by exact value iteration over the whole horizon), ZMDP four decimals."""
    if not a or not b or a.get("lower") is None or b.get("lower") is None:
        return True
    if a.get("upper") is None or b.get("upper") is None:
        return True
    scale = 1e-5 * max(1.0, abs(a["lower"]), abs(b["lower"]))
    return a["lower"] <= b["upper"] + scale and b["lower"] <= a["upper"] + scale


def bench_file(path: Path, args, work: str) -> dict:
    row: dict = {"file": path.name, "info": info(path)}
    n_states = row["info"].get("states")
    row["hsvi"] = ours(path, "hsvi", args.limit, args.gap)
    if n_states is not None and n_states <= args.exact_states:
        row["exact"] = ours(path, "exact", args.limit, args.gap)
        row["value-iteration"] = ours(path, "value-iteration", args.limit, args.gap)
    for label, exe in (("sarsop", args.sarsop), ("zmdp", args.zmdp)):
        if exe and Path(exe).exists():
            row[label] = peer(label, exe, path, args.limit, args.gap, work, args.peer_wall)
    row["false_brackets"] = _false_brackets(row)
    return row


def _false_brackets(row: dict) -> list[str]:
    """The pairs (ours, another solver) whose brackets do not overlap."""
    solvers = [k for k in ("hsvi", "exact", "value-iteration", "sarsop", "zmdp") if k in row]
    return [f"{a} vs {b}" for i, a in enumerate(solvers) for b in solvers[i + 1:]
            if a in ("hsvi", "exact", "value-iteration") and not overlaps(row[a], row[b])]


def cell(r: dict | None) -> str:
    if not r:
        return "-"
    if "error" in r:
        return ("TRACEBACK " if r.get("traceback") else "") + "refused: " + r["error"][:70]
    to_gap = f"{r['seconds']:.1f} s" if r.get("converged") else "-"
    lo, up = r.get("lower"), r.get("upper")
    return f"[{lo:.4f}, {up:.4f}] gap@{to_gap} cpu {r['cpu']:.0f}" if lo is not None else "null bounds"


def print_row(row: dict) -> None:
    i = row["info"]
    size = f"{i['states']}/{i['actions']}/{i['observations']} g={i['discount']}" if "states" in i else i["error"][:60]
    extra = "".join(f" | {k} {cell(row[k])}" for k in ("exact", "value-iteration") if k in row)
    s = row.get("sarsop") or {}
    matched = at_cpu(s["rows"], row["hsvi"]["cpu"]) if s.get("rows") and "cpu" in row["hsvi"] else None
    extra += f" | SARSOP at ours' cpu [{matched[0]:.4f}, {matched[1]:.4f}]" if matched else ""
    flag = f"  FALSE BRACKET: {', '.join(row['false_brackets'])}" if row["false_brackets"] else ""
    print(f"{row['file']:26s} {size:28s} | ours {cell(row['hsvi'])}{extra} | SARSOP {cell(row.get('sarsop'))} | "
          f"ZMDP {cell(row.get('zmdp'))}{flag}", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", help="folder of .POMDP / .pomdp / .pomdpx files")
    parser.add_argument("--limit", type=float, default=20.0, help="seconds per run (default 20)")
    parser.add_argument("--gap", type=float, default=1e-3, help="target gap at b0 (default 0.001)")
    parser.add_argument("--exact-states", type=int, default=30,
                        help="also run exact and value iteration on files with at most this many states")
    parser.add_argument("--only", default=None, help="comma-separated file names, run in this order (default: every file, by name)")
    parser.add_argument("--json", default=None, help="write every figure here; finished files are skipped on a rerun")
    parser.add_argument("--sarsop", default="/tmp/peers/sarsop/src/pomdpsol", help="SARSOP's pomdpsol (skipped when absent)")
    parser.add_argument("--zmdp", default="/tmp/peers/zmdp/bin/linux6/zmdp", help="ZMDP's zmdp (skipped when absent)")
    parser.add_argument("--peer-wall", type=float, default=3.0,
                        help="stop a peer after this many times --limit of wall clock (default 3)")
    args = parser.parse_args(argv)
    folder = Path(args.folder)
    if not folder.is_dir():
        print(f"bench_unseen: {folder} is not a folder", file=sys.stderr)
        return 2
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in SUFFIXES)
    if args.only:  # in the order given
        by_name = {p.name: p for p in files}
        files = [by_name[n] for n in args.only.split(",") if n in by_name]
    done: dict = {}
    if args.json and Path(args.json).exists():
        done = json.loads(Path(args.json).read_text())
    work = tempfile.mkdtemp(prefix="bench_unseen_")
    print(f"{len(files)} files in {folder}; limit {args.limit:g} s, gap {args.gap:g}; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; peers: "
          f"{', '.join(k for k, v in (('SARSOP', args.sarsop), ('ZMDP', args.zmdp)) if v and Path(v).exists()) or 'none'}")
    print("cells: [lower, upper] gap@<seconds to the target gap, '-' if not reached> cpu <CPU seconds of the process>")
    for path in files:
        row = done.get(path.name) or bench_file(path, args, work)
        row["false_brackets"] = _false_brackets(row)
        done[path.name] = row
        print_row(row)
        if args.json:
            tmp = Path(args.json).with_suffix(".tmp")
            tmp.write_text(json.dumps(done, indent=1))
            os.replace(tmp, args.json)
    bad = [n for n, r in done.items() if _false_brackets(r)]
    tracebacks = [n for n, r in done.items() for k in ("hsvi", "exact", "value-iteration") if r.get(k, {}).get("traceback")]
    print(f"false brackets: {bad or 'none'}; tracebacks: {tracebacks or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
