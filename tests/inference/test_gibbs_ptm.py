"""The PTM collapsed Gibbs kernel (thesis 7.4) against the exact CRP posterior."""

from __future__ import annotations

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
