"""Real SIGINT, SIGTERM and SIGKILL sent to a pooled ``ignota reproduce`` (issue 11, item 6):
nothing finished is lost, nothing queued starts, no worker outlives its parent, no traceback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")


def _children(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (from /proc)."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2:].split()
            if fields[0] != "Z":
                parents[int(entry)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def _wait_for(condition, seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _launch(tmp_path):
    out, marks = tmp_path / "out", tmp_path / "marks"
    marks.mkdir(parents=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "tests.experiments._signal_experiment", str(out), str(marks)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    return proc, out / "results" / "quick" / "signal-test", marks


def _ready(proc, store, marks):
    """Wait until both quick units are stored and both slow ones running; the workers' pids."""
    try:
        _wait_for(lambda: all((store / f"u={i}.json").exists() for i in (0, 1))
                  and all((marks / f"started-{i}").exists() for i in (2, 3)), 120, "the first units")
    except AssertionError:
        proc.kill()
        raise AssertionError(proc.communicate()[1]) from None
    time.sleep(0.3)
    workers = _children(proc.pid)
    assert {int((marks / f"started-{i}").read_text()) for i in (2, 3)} <= workers
    return workers


def _send(proc, sig, group):
    if sig == signal.SIGKILL:
        proc.kill()
    else:  # group: Ctrl-C in a terminal reaches the workers too
        (os.killpg if group else os.kill)(proc.pid, sig)


def _check(proc, store, marks, workers, sig, code, sent):
    _, stderr = proc.communicate(timeout=30)
    if sig != signal.SIGKILL:
        assert time.monotonic() - sent < 10, "the run waited for the queued units"
        assert proc.returncode == code, stderr
        assert "Traceback" not in stderr, stderr
    assert sorted(p.name for p in store.iterdir()) == ["u=0.json", "u=1.json"]  # nothing finished lost
    assert not (marks / "started-4").exists() and not (marks / "started-5").exists()  # nothing queued started
    _wait_for(lambda: not any(_alive(p) for p in workers), 5, "the workers to exit")  # no process left


CASES = [(signal.SIGINT, True, 130), (signal.SIGTERM, False, 143), (signal.SIGKILL, False, -9)]


def test_sigint_sigterm_and_sigkill_to_pooled_runs(tmp_path):
    """The three signals, each to its own run, the runs side by side (one start-up's wall time)."""
    runs = [_launch(tmp_path / f"run{k}") for k in range(len(CASES))]
    workers = [_ready(*run) for run in runs]
    sent = []
    for (proc, _, _), (sig, group, _) in zip(runs, CASES):
        _send(proc, sig, group)
        sent.append(time.monotonic())
    for run, w, (sig, _, code), t in zip(runs, workers, CASES, sent):
        _check(*run, w, sig, code, t)


@pytest.mark.slow
@pytest.mark.parametrize("sig, group, code", [(signal.SIGINT, False, 130), (signal.SIGTERM, True, 143)])
def test_each_signal_alone(tmp_path, sig, group, code):
    run = _launch(tmp_path)
    workers = _ready(*run)
    _send(run[0], sig, group)
    _check(*run, workers, sig, code, time.monotonic())
