"""``ignota map --checkpoint``: a run interrupted (SIGINT once its first checkpoint is written) and
run again prints what an uninterrupted run prints (subprocess, as a user would)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from ._run import assert_user_error, ignota, in_process

KEYS = ("best_places", "distinct_samples", "log_likelihood_variance", "places_histogram", "best_log_joint",
        "mean_adjusted_rand_index", "r_hat")


@pytest.mark.slow  # three sampler subprocesses
def test_interrupted_and_resumed_prints_the_uninterrupted_run(tmp_path):
    base = ("map", "two-squares", "--model", "itm", "--iterations", "3000", "--seed", "2", "--json")
    whole = ignota(*base)
    assert whole.returncode == 0, whole.stderr
    path = tmp_path / "c.npz"
    run = subprocess.Popen([sys.executable, "-m", "ignota", *base, "--checkpoint", str(path)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not path.exists() and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=120)
    assert run.returncode == 130, err  # it was interrupted, not finished
    again = ignota(*base, "--checkpoint", path)
    assert again.returncode == 0, again.stderr
    a, b = json.loads(whole.stdout), json.loads(again.stdout)
    assert {k: b[k] for k in KEYS} == {k: a[k] for k in KEYS}


def test_a_checkpoint_of_other_arguments_is_a_user_error(tmp_path, capsys):
    base = ("map", "two-squares", "--model", "ptm", "--iterations", "3", "--checkpoint", tmp_path / "c.npz")
    assert in_process(capsys, *base, "--seed", "1").returncode == 0
    assert_user_error(in_process(capsys, *base, "--seed", "2"), "other data or arguments")
