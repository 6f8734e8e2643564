"""A test-only experiment for the runner's signal tests: units that mark when they start, two
that finish at once and the rest that sleep, run through ``ignota.cli.main`` as a user would.

Run as ``python -m tests.experiments._signal_experiment OUT MARKS`` from the repository root."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path


def sleepy_unit(index: int, seconds: float, marks: str) -> dict:
    Path(marks, f"started-{index}").write_text(str(os.getpid()))
    time.sleep(seconds)
    return {"index": index}


def register(marks: str) -> None:
    from ignota.experiments import registry
    from ignota.experiments.registry import Experiment, Section, Unit

    def units(scale):
        # units 0 and 1 finish at once; 2 and 3 then hold both workers; 4 and 5 wait in the queue
        return [Unit(f"u={i}", sleepy_unit, {"index": i, "seconds": 0.0 if i < 2 else 60.0, "marks": marks})
                for i in range(6)]

    registry.register(Experiment(name="signal-test", chapter="ch2", title="signal test", units=units,
                                 summarise=lambda scale, results, out: Section(markdown=f"{len(results)} units")))


if __name__ == "__main__":
    out, marks = sys.argv[1], sys.argv[2]
    from ignota.experiments import registry

    registry.experiments()  # import the real experiments first, then add ours
    register(marks)
    from ignota.cli import main

    raise SystemExit(main(["reproduce", "signal-test", "--workers", "2", "--out", out, "--quiet"]))
