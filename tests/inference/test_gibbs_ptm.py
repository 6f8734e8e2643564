"""The PTM collapsed Gibbs kernel (thesis 7.4) against the exact CRP posterior."""

from __future__ import annotations

import pytest

from ignota.inference.gibbs_ptm import PTMGibbs
from ignota.inference.map_gibbs import make_data
from ignota.models.itm import ITMPrior

from .map_exact import exact_partition_posterior, sampled_within_bound, tv
from .test_gibbs_itm import OBS, _sensor


def test_samples_match_exact_posterior():
    # 8000 thinned samples; failure rate 1e-3 (map_exact.tv_bound)
    sensor = _sensor()
    kernel = PTMGibbs(sensor, OBS, alpha=1.5, seed=3)
    exact = exact_partition_posterior(kernel.data, 5, labelled=False)
    n = 8000
    emp, bound = sampled_within_bound(kernel, exact, n)
    wrong = exact_partition_posterior(make_data(sensor, OBS, ITMPrior(0.5, 3, "exact")), 3)
    assert tv(emp, wrong) > bound


def test_generic_sweep_costs_observations_times_places():
    """A user-written sensor (no conjugate_form: the generic sweep) is asked for predictives over
    the labels in use plus room to grow, not over the PTM's capacity T: 400 observations of 3
    well-separated places, started from a single place (so the working labels must grow), and
    every predictive of a sweep has a width of at most twice the places in use plus one. The
    draws are those of the compiled sweep."""
    import numpy as np
    import torch

    from ignota.inference.map_gibbs import step
    from ignota.models.sensors import OdometrySensor

    class Counting(OdometrySensor):
        def __init__(self):
            super().__init__((0.0, 0.0), 100.0, 1.0)
            self.widths = []

        def conjugate_form(self, data):
            return None

        def log_predictive(self, stats, data, t):
            out = super().log_predictive(stats, data, t)
            self.widths.append(len(out))
            return out

    gen = torch.Generator().manual_seed(0)
    centres = torch.tensor([[-20.0, 0.0], [0.0, 20.0], [20.0, 0.0]])
    x = centres[torch.arange(400) % 3] + torch.randn(400, 2, generator=gen)
    sensor = Counting()
    kernel = PTMGibbs(sensor, x, alpha=1.0, init="one")
    kernel.setup(0)
    state = step(kernel.state, kernel.data, torch.Generator().manual_seed(1))
    most = 0
    for i in range(3):
        most = max(most, int(state.active.sum()))
        sensor.widths.clear()
        state = step(state, kernel.data, torch.Generator().manual_seed(2 + i))
        assert max(sensor.widths) <= 2 * (most + 1), (most, max(sensor.widths))
    assert most < 400 // 4
    fast = PTMGibbs(OdometrySensor((0.0, 0.0), 100.0, 1.0), x, alpha=1.0, init="one")
    fast.setup(0)
    a = step(fast.state, fast.data, torch.Generator().manual_seed(1))
    b = step(kernel.state, kernel.data, torch.Generator().manual_seed(1))
    assert np.array_equal(a.assignment.numpy(), b.assignment.numpy())


@pytest.mark.slow
def test_split_merge_moves_alone_match_exact_posterior():
    """Split-merge moves with no Gibbs sweep (an irreducible chain on partitions by itself): the
    PTM's samples against the exact CRP posterior; a chain whose merge ratio drops the
    proposal term is rejected by the same bound (negative control)."""
    import math

    import torch

    import ignota.inference.map_gibbs as mg
    from ignota.inference.map_gibbs import step

    sensor = _sensor()
    kernel = PTMGibbs(sensor, OBS, alpha=1.5, seed=4)
    exact = exact_partition_posterior(kernel.data, 5, labelled=False)

    def draws(n, thin=3, compiled=True):
        g = torch.Generator().manual_seed(11)
        kernel.setup(0)
        state, out = kernel.state, []
        for i in range(n * thin + 60):
            state = step(state, kernel.data, g, split_merge_moves=2, gibbs=False, compiled=compiled)
            if i >= 60 and (i - 60) % thin == 0:
                out.append(tuple(int(v) for v in state.assignment))
        return out

    from .map_exact import empirical, tv_bound

    n = 6000
    emp = empirical(torch.tensor(draws(n)))
    bound = tv_bound(exact, n)
    assert tv(emp, exact) < bound, (tv(emp, exact), bound)
    real_log = math.log
    # the generic path (the patch below reaches only Python code, not the compiled moves); the
    # compiled moves draw what it draws (test_map_scale, test_gibbs_itm)
    assert tv(empirical(torch.tensor(draws(n, compiled=False))), exact) < bound
    try:  # drop the 2^(|S|-2) proposal factor: the chain then over-splits
        mg.math = type("m", (), {"log": staticmethod(lambda x: 0.0 if x == 2.0 else real_log(x)),
                                 "inf": math.inf, "exp": math.exp})
        wrong = empirical(torch.tensor(draws(n, compiled=False)))
    finally:
        mg.math = math
    assert tv(wrong, exact) > bound


@pytest.mark.slow
@pytest.mark.parametrize("length", [2, 4])
def test_blocked_moves_alone_match_exact_posterior(length):
    """The blocked FFBS move alone (runs of ``length``; a place only inside the run renamed to
    the proposal's new label) against the exact CRP posterior."""
    from .map_exact import empirical, move_samples, tv_bound

    kernel = PTMGibbs(_sensor(), OBS, alpha=1.5, seed=4)
    exact = exact_partition_posterior(kernel.data, 5, labelled=False)
    n = 4000
    emp = empirical(move_samples(kernel, n, blocked_sweeps=1, block_length=length))
    assert tv(emp, exact) < tv_bound(exact, n), (tv(emp, exact), tv_bound(exact, n))
