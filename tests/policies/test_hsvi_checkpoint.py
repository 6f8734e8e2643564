"""HSVI's checkpoint: the state round-trips, and a run stopped at a trial budget and resumed
reaches the bounds of an uninterrupted run with the same budget, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ignota.models.worlds import tiger
from ignota.policies.hsvi import HSVI, hsvi
from ignota.policies.hsvi_checkpoint import hsvi_state, load_hsvi_state, resumable_hsvi

from .test_hsvi import random_pomdp as _random_pomdp

pytestmark = pytest.mark.usefixtures("one_thread")


def random_pomdp(seed, s=4, a=3, o=2, discount=0.9):
    """test_hsvi's random POMDP, at this file's sizes."""
    return _random_pomdp(seed, s, a, o, discount)


def _same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], np.ndarray):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        else:
            assert a[key] == b[key], key


def test_state_round_trips_through_the_file(tmp_path):
    p = tiger().to(dtype=torch.float64)
    path = tmp_path / "h.npz"
    first = resumable_hsvi(p, path, gap=1e-6, max_trials=7, every=3)
    solver = HSVI(p)
    from ignota.models.serialize import load_tree

    load_hsvi_state(solver, load_tree(path, "hsvi-checkpoint")["state"])
    state = hsvi_state(solver)
    assert state["trials"] == 7 and state["upper_size"] > 0 and len(state["vectors"]) > 2
    again = HSVI(p)
    load_hsvi_state(again, state)
    _same_state(state, hsvi_state(again))
    assert solver.bounds() == (first.lower, first.upper)


@pytest.mark.parametrize("make", [lambda: tiger().to(dtype=torch.float64), lambda: random_pomdp(3)],
                         ids=["tiger", "random"])
def test_interrupted_then_resumed_equals_uninterrupted(tmp_path, make):
    p = make()
    whole = hsvi(p, gap=1e-9, max_trials=30)
    path = tmp_path / "h.npz"
    part = resumable_hsvi(p, path, gap=1e-9, max_trials=13, every=4)
    assert part.trials == 13
    resumed = resumable_hsvi(p, path, gap=1e-9, max_trials=30, every=4)
    assert resumed.trials == whole.trials == 30
    assert (resumed.lower, resumed.upper) == (whole.lower, whole.upper)
    assert (part.lower, part.upper) != (whole.lower, whole.upper)  # the second run did work
    assert torch.equal(resumed.alpha.vectors, whole.alpha.vectors)
    assert resumed.upper_points == whole.upper_points
    # the same state as the uninterrupted solver's, rerunning nothing past the budget
    solver = HSVI(p)
    solver.run(gap=1e-9, max_trials=30)
    from ignota.models.serialize import load_tree

    saved = load_tree(path, "hsvi-checkpoint")["state"]
    mine = hsvi_state(solver)
    for key in ("vectors", "actions", "visited", "upper_points", "upper_delta", "fib"):
        np.testing.assert_array_equal(saved[key], mine[key], err_msg=key)
    again = resumable_hsvi(p, path, gap=1e-9, max_trials=30)  # budget spent: nothing more
    assert (again.lower, again.upper, again.trials) == (whole.lower, whole.upper, 30)


def test_another_model_or_gap_is_refused(tmp_path):
    path = tmp_path / "h.npz"
    resumable_hsvi(tiger().to(dtype=torch.float64), path, gap=0.01, max_trials=3)
    with pytest.raises(ValueError, match="another model"):
        resumable_hsvi(random_pomdp(1), path, gap=0.01, max_trials=3)
    with pytest.raises(ValueError, match="other settings"):
        resumable_hsvi(tiger().to(dtype=torch.float64), path, gap=0.02, max_trials=3)


def test_a_run_killed_mid_chunk_resumes_from_the_last_checkpoint(tmp_path, monkeypatch):
    p = tiger().to(dtype=torch.float64)
    whole = hsvi(p, gap=1e-9, max_trials=25)
    path = tmp_path / "h.npz"
    trial = HSVI.trial
    calls = []

    def dying(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 14:  # mid-chunk: the checkpoint holds 12 trials
            raise KeyboardInterrupt
        return trial(self, *args, **kwargs)

    monkeypatch.setattr(HSVI, "trial", dying)
    with pytest.raises(KeyboardInterrupt):
        resumable_hsvi(p, path, gap=1e-9, max_trials=25, every=4)
    monkeypatch.setattr(HSVI, "trial", trial)
    from ignota.models.serialize import load_tree

    assert load_tree(path, "hsvi-checkpoint")["state"]["trials"] == 12
    resumed = resumable_hsvi(p, path, gap=1e-9, max_trials=25, every=4)
    assert (resumed.lower, resumed.upper, resumed.trials) == (whole.lower, whole.upper, 25)


def test_sparse_beliefs_resume_as_uninterrupted(tmp_path):
    """A solver with sparse beliefs (visited beliefs and sawtooth lists saved as sparse rows)
    resumes to the uninterrupted run's bounds, bit for bit; a state of the other kind is refused."""
    p = tiger().to(dtype=torch.float64)
    whole = hsvi(p, gap=1e-9, max_trials=25, sparse_beliefs=True)
    path = tmp_path / "h.npz"
    part = resumable_hsvi(p, path, gap=1e-9, max_trials=11, every=4, sparse_beliefs=True)
    resumed = resumable_hsvi(p, path, gap=1e-9, max_trials=25, every=4, sparse_beliefs=True)
    assert (part.lower, part.upper) != (whole.lower, whole.upper)
    assert (resumed.lower, resumed.upper, resumed.trials) == (whole.lower, whole.upper, 25)
    assert torch.equal(resumed.alpha.vectors, whole.alpha.vectors)
    solver = HSVI(p, sparse_beliefs=True)
    from ignota.models.serialize import load_tree

    state = load_tree(path, "hsvi-checkpoint")["state"]
    load_hsvi_state(solver, state)
    _same_state(hsvi_state(solver), {**state, "trace": hsvi_state(solver)["trace"]})
    assert solver.bounds() == (resumed.lower, resumed.upper)
    with pytest.raises(ValueError, match="sparse beliefs"):
        load_hsvi_state(HSVI(p), state)
