"""A round trip through SARSOP's own tools (pomdpsol, pomdpeval from AdaCompNUS/sarsop), where
they are built: ignota writes POMDPX, pomdpsol solves it, ignota reads the .policy and evaluates
it within pomdpsol's reported bounds; ignota's HSVI vectors written as .policy are evaluated by
pomdpeval. Set IGNOTA_SARSOP to the folder holding the binaries (or put them on PATH); skipped,
saying so, where they are not found."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from ignota.models.pomdp import TabularPOMDP
from ignota.models.pomdpx_write import write_pomdpx
from ignota.models.worlds import make_world
from ignota.policies.hsvi import hsvi
from ignota.policies.sarsop_policy import policy_value, read_policy, write_policy


def _tool(name: str) -> str:
    folder = os.environ.get("IGNOTA_SARSOP")
    path = str(Path(folder) / name) if folder else shutil.which(name)
    if not path or not Path(path).is_file():
        pytest.skip(f"SARSOP's {name} not found (build github.com/AdaCompNUS/sarsop and set IGNOTA_SARSOP to its src "
                    f"folder, or put {name} on PATH)")
    return path


def _pomdpsol(model: Path, policy: Path, precision: float) -> tuple[float, float]:
    out = subprocess.run([_tool("pomdpsol"), str(model), "--precision", str(precision), "--timeout", "30", "-o",
                          str(policy)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    rows = re.findall(r"^\s*[\d.]+\s+\d+\s+\d+\s+(-?[\d.e+-]+)\s+(-?[\d.e+-]+)\s+", out.stdout, flags=re.M)
    assert rows, out.stdout[-2000:]
    return float(rows[-1][0]), float(rows[-1][1])


def _random_model() -> TabularPOMDP:
    g = torch.Generator().manual_seed(11)
    A, S, O = 3, 4, 3
    T = torch.rand(A, S, S, generator=g, dtype=torch.float64)
    Z = torch.rand(A, S, O, generator=g, dtype=torch.float64)
    R = torch.randn(A, S, S, O, generator=g, dtype=torch.float64)  # the reward's every parent
    return TabularPOMDP(T / T.sum(-1, keepdim=True), Z / Z.sum(-1, keepdim=True), R,
                        torch.full((S,), 0.25, dtype=torch.float64), 0.9, name="rnd")


@pytest.mark.parametrize("name", ["tiger", "random"])
def test_pomdpsol_on_our_pomdpx_and_its_policy_in_ignota(tmp_path, name):
    pomdp = make_world("tiger").to(dtype=torch.float64) if name == "tiger" else _random_model()
    low, high = _pomdpsol(write_pomdpx(pomdp, tmp_path / "m.pomdpx"), tmp_path / "m.policy", 1e-3)
    ours = hsvi(pomdp, gap=1e-3, time_limit=30)
    assert max(low, ours.lower) <= min(high, ours.upper) + 1e-3  # both solvers bracket the same V*(b0)
    alpha = read_policy(tmp_path / "m.policy", pomdp)
    at_b0 = float(alpha.values(pomdp.initial_belief))  # pomdpsol's lower bound, as it wrote it (6 digits)
    assert at_b0 == pytest.approx(low, abs=1e-4 * max(1.0, abs(low)))
    assert ours.lower - 1e-3 <= at_b0 <= ours.upper + 1e-3  # our states and actions are its
    if name == "tiger":  # few reachable beliefs: the greedy controller's value exactly
        horizon = 400
        tail = pomdp.discount ** horizon * float(pomdp.reward.abs().max()) / (1 - pomdp.discount)
        value = policy_value(pomdp, alpha, horizon)
        assert low - 1e-3 - tail <= value <= high + 1e-3 + tail, (value, low, high)


def test_pomdpeval_evaluates_ignotas_policy(tmp_path):
    tiger = make_world("tiger").to(dtype=torch.float64)
    model = write_pomdpx(tiger, tmp_path / "tiger.pomdpx")
    ours = hsvi(tiger, gap=0.01, time_limit=30)
    policy = write_policy(ours.alpha, tmp_path / "ours.policy", model="tiger")
    out = subprocess.run([_tool("pomdpeval"), str(model), "--policy-file", str(policy), "--simLen", "100",
                          "--simNum", "2000"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    mean, lo, hi = map(float, re.findall(r"^\s*2000\s+(-?[\d.]+)\s+\((-?[\d.]+),\s*(-?[\d.]+)\)", out.stdout,
                                         flags=re.M)[-1])
    exact = policy_value(tiger, ours.alpha, 100)  # pomdpeval's episodes are 100 steps too
    half = (hi - lo) / 2
    assert abs(mean - exact) <= 2 * half, (mean, lo, hi, exact)
    assert ours.lower - 2 * half - 0.6 <= mean  # 0.6 >= 0.95^100 * 100 / 0.05, the steps after 100
