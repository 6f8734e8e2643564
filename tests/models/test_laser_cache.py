"""The scan-match cache is checked before use (issue 11, items 7 and 8): a damaged, truncated or
wrong-shaped cache file is recomputed, not a traceback and not silently used."""

from __future__ import annotations

import numpy as np
import pytest

from ignota.models.laser import pairwise_match_errors
from ignota.models.scan_matching import transform_points


def _scans(k=3):
    rng = np.random.default_rng(0)
    t = np.linspace(-1.4, 1.4, 40)
    base = np.stack([4 + np.cos(3 * t), 3 * np.sin(t)], -1)
    out = []
    for _ in range(k):
        q = transform_points(base, rng.normal(0, [0.1, 0.1, 0.03])) + rng.normal(0, 0.01, base.shape)
        out.append(q[np.argsort(np.arctan2(q[:, 1], q[:, 0]))])
    return out


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "wrong-shape", "nan", "missing-array"])
def test_a_damaged_cache_entry_is_recomputed(tmp_path, damage):
    scans = _scans()
    first = pairwise_match_errors(scans, "idc", batch=5, cache_dir=tmp_path)
    (path,) = tmp_path.glob("match-idc-*.npz")
    data = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(b"PK\x03\x04 not really a zip file")
    elif damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "wrong-shape":
        np.savez(path, errors=np.zeros((2, 2)), transforms=np.zeros((2, 2, 3)), matched_fraction=np.ones((2, 2)))
    elif damage == "nan":
        np.savez(path, errors=np.full((3, 3), np.nan), transforms=first.transforms, matched_fraction=first.matched_fraction)
    else:
        np.savez(path, errors=first.errors)
    again = pairwise_match_errors(scans, "idc", batch=5, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.errors, first.errors)
    np.testing.assert_array_equal(again.transforms, first.transforms)
    with np.load(path) as z:  # and the entry is rewritten whole
        np.testing.assert_array_equal(z["errors"], first.errors)
