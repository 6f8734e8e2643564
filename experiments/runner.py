"""Run registered experiments: a resumable result store, a local process pool or Ray, and the report.

Layout of an output folder ``DIR``::

    DIR/manifest.json                         what was asked (targets, scale) and the ignota version
    DIR/results/<scale>/<experiment>/<key>.json   one file per finished unit (written atomically)
    DIR/<experiment>/section.md, data.json, *.png  each experiment's tables, data and figures
    DIR/report.md                             every section plus a summary table, thesis beside ours

A unit's file holds its keyword arguments, the ignota version and the experiment's ``revision``
that wrote it, its result and its wall time. On a restart, units whose file exists with the same
keyword arguments, version and revision (and a result that is a JSON object) are skipped, so an
interrupted run loses no finished work, and a change that alters results (a new version, or a
bumped :attr:`Experiment.revision`) recomputes them.

Interrupts: SIGINT (Ctrl-C) and SIGTERM cancel the units that have not started, store every unit
that finished, stop the worker processes and re-raise (:class:`Interrupted`, a
``KeyboardInterrupt``). Workers ignore SIGINT (the parent decides) and die with their parent, even
when it is killed with SIGKILL (``PR_SET_PDEATHSIG`` on Linux, and a watchdog thread).
"""

from __future__ import annotations

import json
import os
import platform
import signal
import sys
import tempfile
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from ignota.models.atomic import dumps_strict, finite_or_null, write_text_atomic

from .registry import Experiment, Section, Unit, check_scale, select

__all__ = ["Interrupted", "ResultStore", "run_units", "reproduce", "write_json_atomic", "write_text_atomic"]


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal (``signum``: SIGINT or SIGTERM) after storing what finished."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = int(signum)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Strict JSON (numpy and torch values converted): a non-finite number is written as null,
    with one warning on stderr naming the file and where it was."""
    text = dumps_strict(obj, str(path), default=_json_default, indent=1, sort_keys=False)
    write_text_atomic(path, text + "\n", make_parents=True)


def _json_default(obj):
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    try:
        import torch

        if isinstance(obj, torch.Tensor):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def _safe_key(key: str) -> str:
    bad = [c for c in key if not (c.isalnum() or c in "-_=.,")]
    if bad or not key:
        raise ValueError(f"unit key {key!r} must be non-empty and use only letters, digits and -_=.,")
    return key


class ResultStore:
    """Finished units of one scale, one JSON file each."""

    def __init__(self, root: Path, scale: str, revisions: dict[str, int] | None = None):
        self.root = Path(root) / "results" / scale
        self.revisions = dict(revisions or {})
        self.version = _version()

    def path(self, experiment: str, key: str) -> Path:
        return self.root / experiment / f"{_safe_key(key)}.json"

    def load(self, experiment: str, unit: Unit) -> dict | None:
        """The stored record of ``unit``, or None when it must be (re)computed: no file, a damaged
        one, or one written for other arguments, another ignota version or another revision."""
        p = self.path(experiment, unit.key)
        if not p.exists():
            return None
        try:
            stored = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError):
            return None  # a damaged file is recomputed
        if not isinstance(stored, dict) or not isinstance(stored.get("result"), dict):
            return None
        if stored.get("kwargs") != json.loads(json.dumps(finite_or_null(unit.kwargs, default=_json_default))):
            return None  # arguments changed: recompute
        if stored.get("ignota") != self.version or stored.get("revision", 0) != self.revisions.get(experiment, 0):
            return None  # written by another version or revision of the code: recompute
        return stored

    def save(self, experiment: str, unit: Unit, result: dict, seconds: float) -> None:
        write_json_atomic(
            self.path(experiment, unit.key),
            {"experiment": experiment, "key": unit.key, "kwargs": unit.kwargs, "ignota": self.version,
             "revision": self.revisions.get(experiment, 0), "seconds": seconds, "result": result},
        )


def _call(fn, kwargs):
    start = time.perf_counter()
    result = fn(**kwargs)
    return result, time.perf_counter() - start


def _init_worker(parent: int | None = None) -> None:
    """In each worker: one torch thread; SIGINT ignored (the parent stops the pool); die with the
    parent (``parent``: its pid)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent is not None:
        _die_with_parent(parent)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


def _die_with_parent(parent: int) -> None:
    """Exit when process ``parent`` ends: the kernel's parent-death signal on Linux, and a daemon
    thread that polls the parent id (for other systems)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover
            pass
    if os.getppid() != parent:  # the parent died before we were ready
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="ignota-parent-watchdog", daemon=True).start()


@contextmanager
def _signals_interrupt():
    """Within the block, SIGTERM (like SIGINT) raises :class:`Interrupted` in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(signum)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop the workers now (terminate, then kill what is left) and drop the queued units."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for p in processes:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + 2.0
    for p in processes:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)
    pool.shutdown(wait=False, cancel_futures=True)


def _run_pool(todo: list["_Job"], n: int, finish) -> None:
    """Run ``todo`` on ``n`` spawned workers, calling ``finish`` as each unit finishes. On an
    interrupt (or an error) the units not started are cancelled, those finished are stored, the
    workers are stopped, and the exception propagates."""
    import multiprocessing as mp

    pool = ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                               initargs=(os.getpid(),))
    pending: dict = {}
    clean = False
    try:
        pending = {pool.submit(_call, j.unit.fn, j.unit.kwargs): j for j in todo}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                finish(pending.pop(future), *future.result())
        clean = True
    finally:
        if not clean:
            with _signals_blocked():
                # (no future.cancel() here: the pool's own thread would then fail to mark them broken;
                # stopping the workers is what keeps the queued units from starting)
                for future, job in list(pending.items()):  # finished while we were stopping: keep them
                    if future.done() and not future.cancelled() and future.exception() is None:
                        finish(job, *future.result())
                _stop_pool(pool)
        else:
            pool.shutdown(wait=True)


@contextmanager
def _signals_blocked():
    """Defer SIGINT and SIGTERM while finished units are stored and the workers stopped."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: received.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@dataclass
class _Job:
    experiment: str
    unit: Unit


def run_units(
    jobs: list[tuple[str, Unit]],
    store: ResultStore,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
    estimated_seconds: float | None = None,
) -> dict[str, dict[str, dict]]:
    """Run the units not yet in ``store``; return ``{experiment: {key: result}}`` for all units.

    ``workers=1`` runs in this process (no pool); ``ray_address`` ("auto" or an address) runs the
    units as Ray tasks. Each finished unit is stored as soon as it finishes."""
    from tqdm.auto import tqdm

    results: dict[str, dict[str, dict]] = {}
    todo: list[_Job] = []
    for name, unit in jobs:
        results.setdefault(name, {})
        stored = store.load(name, unit)
        if stored is not None:
            results[name][unit.key] = stored["result"]
        else:
            todo.append(_Job(name, unit))
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="units", unit="run",
               disable=not progress, file=sys.stderr, dynamic_ncols=True)
    if estimated_seconds and progress and todo:
        bar.write(f"ignota: {len(todo)} of {len(jobs)} runs to do, roughly {estimated_seconds / 60:.1f} min of work")

    def finish(job: _Job, result: dict, seconds: float) -> None:
        store.save(job.experiment, job.unit, result, seconds)
        results[job.experiment][job.unit.key] = result
        bar.set_postfix_str(f"{job.experiment}:{job.unit.key}"[-40:])
        bar.update(1)

    try:
        with _signals_interrupt():
            if not todo:
                pass
            elif ray_address is not None:
                _run_ray(todo, ray_address, finish)
            elif (workers or os.cpu_count() or 1) <= 1 or len(todo) == 1:
                for job in todo:
                    finish(job, *_call(job.unit.fn, job.unit.kwargs))
            else:
                _run_pool(todo, min(workers or os.cpu_count() or 1, len(todo)), finish)
    finally:
        bar.close()
    return results


def _run_ray(todo: list[_Job], address: str, finish) -> None:
    try:
        import ray
    except ImportError:
        raise ValueError("--ray needs the optional extra: pip install 'ignota[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        if address == "local":
            ray.init(include_dashboard=False, log_to_driver=False, num_cpus=os.cpu_count())
        else:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(_call)
        refs = {remote.remote(j.unit.fn, j.unit.kwargs): j for j in todo}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                finish(refs.pop(ref), *ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()


def _check_out_dir(out: Path) -> Path:
    out = Path(out)
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"cannot write into {out}: {probe} is not a directory")
    if not os.access(probe, os.W_OK):
        raise ValueError(f"cannot write into {out}: {probe} is not writable")
    try:  # access() says yes to root everywhere; a real probe file settles it
        fd, name = tempfile.mkstemp(prefix=".ignota-probe-", dir=probe)
        os.close(fd)
        os.unlink(name)
    except OSError as error:
        raise ValueError(f"cannot write into {out}: {probe}: {error.strerror}") from None
    return out


def reproduce(
    target: str = "all",
    scale: str = "quick",
    out: Path | str = "results",
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
) -> Path:
    """Run the experiments ``target`` selects at ``scale`` into ``out`` and write ``report.md``.

    All checks (target, scale, output folder) happen before any work starts. Returns the path of
    the report."""
    check_scale(scale)
    chosen = select(target)
    out = _check_out_dir(Path(out))
    if not chosen:
        raise ValueError(f"no experiments registered for {target!r}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(f"cannot write into {out}: {error.strerror}") from None
    write_json_atomic(out / "manifest.json", {
        "target": target, "scale": scale, "experiments": [e.name for e in chosen],
        "ignota": _version(), "python": platform.python_version(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
    })
    store = ResultStore(out, scale, {e.name: getattr(e, "revision", 0) for e in chosen})
    jobs = [(e.name, u) for e in chosen for u in e.units(scale)]
    estimate = sum(e.estimated_seconds(scale) for e in chosen)
    results = run_units(jobs, store, workers=workers, ray_address=ray_address, progress=progress,
                        estimated_seconds=estimate)
    sections: list[tuple[Experiment, Section]] = []
    for e in chosen:
        folder = out / e.name
        folder.mkdir(parents=True, exist_ok=True)
        section = e.summarise(scale, results.get(e.name, {}), folder)
        write_text_atomic(folder / "section.md", section.markdown, make_parents=True)
        write_json_atomic(folder / "data.json", {"experiment": e.name, "scale": scale, "data": section.data})
        sections.append((e, section))
    report = out / "report.md"
    write_text_atomic(report, render_report(sections, scale, out), make_parents=True)
    return report


def _version() -> str:
    from ignota import __version__

    return __version__


def render_report(sections: Iterable[tuple[Experiment, Section]], scale: str, out: Path) -> str:
    from .verdicts import RULES, from_flag, paper_figure

    sections = list(sections)
    lines = [
        "# ignota: reproduction of *Learning and acting in unknown and uncertain worlds*",
        "",
        f"Scale: **{scale}**. Each section sets our numbers beside the thesis' and says where they agree.",
        "",
        "## Summary",
        "",
        RULES + " Beside each row: the same claim at the thesis' scale, from the document that records "
        "that run (`experiments/paper_results.json`), with the command that made it.",
        "",
        f"| experiment | claim | ours ({scale}) | thesis | verdict ({scale}) | p | paper scale: ours | "
        "paper scale: verdict | paper command |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for e, s in sections:
        for row in s.summary_rows:
            name = row.get("experiment", e.name)
            quantity = row.get("quantity", "")
            v = row if "verdict" in row else from_flag(row.get("agrees"), row.get("n"))
            paper = paper_figure(name, row.get("key", quantity))
            if paper is None:
                paper_cells = ["not recorded", "not recorded", f"`ignota reproduce {name} --scale paper`"]
            else:
                pv = paper["verdict"] + _runs_p(paper.get("n"), paper.get("p"))
                paper_cells = [_fmt(paper.get("ours")), pv, f"`{paper['command']}`"]
            lines.append(f"| {name} | {quantity} | {_fmt(row.get('ours'))} | {_fmt(row.get('thesis'))} | "
                         f"{v['verdict']} | {_fmt_p(v.get('p'))} | " + " | ".join(paper_cells) + " |")
    for chapter in ("ch2", "ch5", "ch6", "ch7"):
        chosen = [(e, s) for e, s in sections if e.chapter == chapter]
        if not chosen:
            continue
        lines += ["", f"## Chapter {chapter[2:]}", ""]
        for e, s in chosen:
            lines += [f"### {e.title} (`{e.name}`)", "", s.markdown.strip(), ""]
            for fig in s.figures:
                rel = os.path.relpath(fig, out)
                lines += [f"![{Path(fig).stem}]({rel})", ""]
    return "\n".join(lines).rstrip() + "\n"


def _fmt_p(p) -> str:
    return "—" if p is None else f"{p:.2g}"


def _runs_p(n, p) -> str:
    parts = ([f"n = {n}"] if n else []) + ([f"p = {p:.2g}"] if p is not None else [])
    return f" ({', '.join(parts)})" if parts else ""


def _fmt(value) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)
