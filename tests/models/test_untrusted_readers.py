"""Readers given damaged or hostile files (issue 11, items 7 and 8): a truncated or corrupt
``.gz`` CARMEN log, map JSON with fields of the wrong type, and reserved words and a byte-order
mark in ``.POMDP`` files. Each is one ``ValueError`` naming the file (and line where there is one)."""

from __future__ import annotations

import gzip
import json

import pytest

from ignota.models.carmen import CarmenFormatError, read_carmen
from ignota.models.pomdp_file import POMDPParseError, parse_pomdp, read_pomdp

FLASER = "FLASER 4 1.0 2.0 50.0 3.0 0.5 0.25 0.1 0.4 0.2 0.05 12.5 host 12.5\n"
ODOM = "ODOM 1.0 2.0 0.3 0.1 0.0 0.0 12.0 host 12.0\n"


def test_a_truncated_gzip_log_is_a_located_error(tmp_path):
    path = tmp_path / "log.gz"
    data = gzip.compress(((ODOM + FLASER) * 2000).encode())
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CarmenFormatError, match=r"log\.gz:\d+: the compressed log ends early"):
        read_carmen(path)


def test_a_corrupt_gzip_log_is_a_located_error(tmp_path):
    path = tmp_path / "log.gz"
    path.write_bytes(b"\x1f\x8b" + b"\x00" * 40)
    with pytest.raises(CarmenFormatError, match=r"log\.gz:1: the compressed log is corrupt"):
        read_carmen(path)


MAP_CASES = [
    ({"odometry": [[0, 0], [1, 1]], "places": 5}, "'places' must be a list"),
    ({"odometry": [[0, 0], [1, 1]], "places": [0, True]}, "'places' must be a list"),
    ({"odometry": [[0, 0], [1, 1]], "prior": 5}, "'prior' must be an object"),
    ({"odometry": [[0, 0], [1, 1]], "prior": {"odometry_mean": "x"}}, "odometry_mean"),
    ({"odometry": [[0, 0], [1, 1]], "prior": {"odometry_variance": [1, 2, 3]}}, "odometry_variance"),
    ({"odometry": [[0, 0], [1, 1]], "prior": {"odometry_prior_variance": -1}}, "odometry_prior_variance"),
    ({"odometry": [[0, 0], [1, 1]], "prior": {"typo": 1}}, "unknown 'prior' field"),
    ({"obstacle": [[0, 1], [1, 0]], "prior": {"obstacle": [1]}}, "prior.obstacle"),
    ({"obstacle": [[0, 1], [1, 0]], "prior": {"obstacle": 5}}, "prior.obstacle"),
    ({"obstacle": [[0, 1], [1, 0.5]]}, "expected 0 or 1"),
    ({"obstacle": [[0, 1], [1]]}, "equal-length"),
    ({"obstacle": 5}, "'obstacle' must be"),
    ({"odometry": [[0, 0], [1, "a"]]}, "expected a finite number"),
    ({"odometry": [[0, 0], [1, 1, 1]]}, "'odometry' must be"),
    ({"odometry": []}, "'odometry' must be"),
]


@pytest.mark.parametrize("obj, needle", MAP_CASES)
def test_map_json_is_checked_field_by_field(tmp_path, obj, needle):
    from ignota.experiments.topological_maps import json_problem

    path = tmp_path / "data.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(ValueError, match=needle) as info:
        json_problem(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("text, needle", [("[" * 100000 + "]" * 100000, "nested too deeply"),
                                          ('{"odometry": [[0, 0]\n, }', r"data\.json:2:3: not valid JSON")])
def test_map_json_that_does_not_parse(tmp_path, text, needle):
    from ignota.experiments.topological_maps import json_problem

    path = tmp_path / "data.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=needle):
        json_problem(path)


def test_a_valid_map_json_still_reads(tmp_path):
    from ignota.experiments.topological_maps import json_problem

    path = tmp_path / "data.json"
    path.write_text(json.dumps({"obstacle": [[0, 1], [1, 0]], "odometry": [[0, 0], [1, 1]], "places": ["a", "b"],
                                "prior": {"obstacle": [2, 2], "odometry_variance": [1, 2]}}))
    problem = json_problem(path)
    assert problem.truth == ["a", "b"] and len(problem.observations) == 2


PREAMBLE = "discount: 0.9\nvalues: reward\nstates: {states}\nactions: {actions}\nobservations: 1\n"


@pytest.mark.parametrize("states, actions, word", [("start b", "1", "start"), ("2", "O x", "O"),
                                                   ("a uniform", "1", "uniform"), ("2", "go T", "T")])
def test_reserved_words_are_refused_as_names(states, actions, word):
    with pytest.raises(POMDPParseError, match=f"'{word}' is a reserved word") as info:
        parse_pomdp(PREAMBLE.format(states=states, actions=actions), "f.POMDP")
    assert info.value.line in (3, 4)


def test_a_byte_order_mark_is_accepted(tmp_path):
    text = PREAMBLE.format(states=2, actions=1) + "T: 0 identity\nO: 0 uniform\n"
    path = tmp_path / "bom.POMDP"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert read_pomdp(path).num_states == 2
    assert parse_pomdp("\ufeff" + text).num_states == 2
