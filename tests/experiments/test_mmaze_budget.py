"""Table 6.2 gives HSVI a budget in trials, not seconds (issue 11, item 9): the same seed gives
the same numbers however slow the machine."""

from __future__ import annotations

import time
import types

from ignota.experiments import bayesian_pomdp as bp


class _SlowClock(types.SimpleNamespace):
    """``time`` as HSVI sees it on a machine so slow that every reading is a second later."""

    def __init__(self):
        super().__init__(**{k: getattr(time, k) for k in dir(time) if not k.startswith("_")})
        self.now = time.perf_counter()

    def perf_counter(self):
        self.now += 1.0
        return self.now


def test_the_same_seed_gives_the_same_numbers_on_a_slow_machine(monkeypatch):
    import ignota.policies.hsvi as hsvi_module

    for scale in ("quick", "paper"):
        cfg = bp.MMazeConfig.for_scale(scale)
        assert cfg.hsvi_time_limit is None and cfg.hsvi_trials, scale
    unit = [u for u in bp._mmaze_units("quick", bp.MMazeConfig.quick()) if u.key == "weak-exploring-rep00"][0]
    normal = unit.fn(**unit.kwargs)
    monkeypatch.setattr(hsvi_module, "time", _SlowClock())
    slow = unit.fn(**unit.kwargs)
    for key in ("return", "hsvi_lower", "hsvi_upper", "hsvi_trials", "hsvi_stopped"):
        assert slow[key] == normal[key], key
    assert normal["hsvi_stopped"] in ("gap", "trials")


def test_table_6_2_results_of_the_time_limited_revision_are_recomputed():
    from ignota.experiments.registry import experiments

    assert experiments()["table-6.2"].revision >= 1
