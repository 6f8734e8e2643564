"""Cassandra .POMDP reader and writer: every form of the format checked against tensors built by
hand, every shared file, the built-in Tiger, round trips (hypothesis), error positions, speed."""

from __future__ import annotations

import pickle
import time

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ignota.models import TabularPOMDP
from ignota.models.pomdp_file import (
    FILE_TOLERANCE,
    POMDPParseError,
    format_pomdp,
    parse_pomdp,
    read_pomdp,
    write_pomdp,
)
from ignota.models.worlds import tiger

from ..conftest import POMDP_DIR

SHARED_FILES = sorted(p.name for p in POMDP_DIR.glob("*") if p.suffix.lower() == ".pomdp") if POMDP_DIR.exists() else []

# Files of the collection that are wrong as published: the expected error (line, message part).
KNOWN_INVALID = {
    # O: 1 gives the row "0.4 0.7" for state 1 (ejs6 has "0.4 0.6").
    "ejs7.POMDP": (20, "O[a=1, next_s=1, :] sums to 1.1"),
}

# (states, actions, observations, discount) for files whose sizes are published (pomdp.org).
KNOWN_SIZES = {
    "tiger.95.POMDP": (2, 3, 2, 0.95),
    "4x3.95.POMDP": (11, 4, 6, 0.95),
    "cheese.95.POMDP": (11, 4, 7, 0.95),
    "hallway.pomdp": (60, 5, 21, 0.95),
    "hallway2.pomdp": (92, 5, 17, 0.95),
    "tiger-grid.pomdp": (36, 5, 17, 0.95),
    "machine.pomdp": (256, 4, 16, 0.999),
    "aloha-10max.POMDP": (30, 9, 3, 0.999),
    "shuttle.95.POMDP": (8, 3, 5, 0.95),
    "4x4.95.pomdp": (16, 4, 2, 0.95),
}


def assert_same_model(p: TabularPOMDP, q: TabularPOMDP, names: bool = True) -> None:
    assert torch.equal(p.transition, q.transition)
    assert torch.equal(p.observation, q.observation)
    assert torch.equal(p.full_reward, q.full_reward)
    assert torch.equal(p.initial_belief, q.initial_belief)
    assert p.discount == q.discount
    if names:
        assert (p.state_names, p.action_names, p.observation_names) == (
            q.state_names, q.action_names, q.observation_names)


# ----------------------------------------------------------------------------- shared files
@pytest.mark.parametrize("filename", SHARED_FILES or ["<none>"])
def test_every_shared_file_parses_and_validates(pomdp_dir, filename):
    path = pomdp_dir / filename
    if filename in KNOWN_INVALID:
        line, part = KNOWN_INVALID[filename]
        with pytest.raises(POMDPParseError) as info:
            read_pomdp(path)
        assert info.value.filename == str(path) and info.value.line == line
        assert part in str(info.value) and str(info.value).startswith(f"{path}:{line}:")
        return
    pomdp = read_pomdp(path)
    assert pomdp.name == path.stem
    # the constructor validated; check the invariants again independently, in numpy
    for table in (pomdp.transition, pomdp.observation):
        t = table.numpy()
        assert (t >= 0).all() and np.allclose(t.sum(-1), 1, rtol=0, atol=FILE_TOLERANCE)
    assert abs(pomdp.initial_belief.sum().item() - 1) <= FILE_TOLERANCE
    if filename in KNOWN_SIZES:
        S, A, O, discount = KNOWN_SIZES[filename]
        assert (pomdp.num_states, pomdp.num_actions, pomdp.num_observations) == (S, A, O)
        assert pomdp.discount == discount
    # what is written reads back as the same model
    assert_same_model(pomdp, parse_pomdp(format_pomdp(pomdp)))


def test_tiger_95_equals_the_built_in_tiger(pomdp_dir):
    parsed = read_pomdp(pomdp_dir / "tiger.95.POMDP")
    built = tiger(discount=0.95, accuracy=0.85)
    assert (parsed.num_states, parsed.num_actions, parsed.num_observations) == (2, 3, 2)
    assert parsed.discount == 0.95
    assert parsed.state_names == built.state_names and parsed.action_names == built.action_names
    # the built-in computes 1 - 0.85 = 0.15000000000000002, the file says 0.15: one ulp apart
    for a, b in [(parsed.transition, built.transition), (parsed.observation, built.observation),
                 (parsed.full_reward, built.full_reward), (parsed.initial_belief, built.initial_belief)]:
        torch.testing.assert_close(a, b, rtol=0, atol=1e-15)
    assert parsed.reward.shape == (3, 2, 1, 1)


def test_tiger_numeric_and_symbolic_are_the_same_model(pomdp_dir):
    numeric = read_pomdp(pomdp_dir / "tiger.numeric.pomdp")
    symbolic = read_pomdp(pomdp_dir / "tiger.symbolic.pomdp")
    assert_same_model(numeric, symbolic, names=False)
    assert symbolic.state_names == ("tiger-left", "tiger-right")
    assert numeric.state_names == ("s0", "s1")


def test_hallway_sizes_and_outcome_dependent_reward(pomdp_dir):
    hallway = read_pomdp(pomdp_dir / "hallway.pomdp")
    assert (hallway.num_states, hallway.num_actions, hallway.num_observations) == (60, 5, 21)
    # "R: * : * : 56 : * 1.0" ... 59: the reward is for reaching the goal (four headings),
    # so it depends on s'
    assert hallway.reward.shape == (5, 60, 60, 1) and hallway.reward_depends_on_outcome
    expected = torch.zeros(5, 60, 60, 1)
    expected[:, :, 56:60] = 1.0
    assert torch.equal(hallway.reward, expected)
    assert torch.equal(read_pomdp(pomdp_dir / "Hallway.sarsop.pomdp").transition, hallway.transition)


def test_large_files_keep_the_compact_reward(pomdp_dir):
    machine = read_pomdp(pomdp_dir / "machine.pomdp")
    assert machine.reward.shape == (4, 256, 1, 1)
    aloha = read_pomdp(pomdp_dir / "aloha-10max.POMDP")
    assert aloha.reward.shape[2:] == (1, 1)


def test_cost_files_negate(pomdp_dir):
    bridge = read_pomdp(pomdp_dir / "bridge-repair.POMDP")
    text = (pomdp_dir / "bridge-repair.POMDP").read_text()
    as_reward = parse_pomdp(text.replace("values: cost", "values: reward"))
    assert torch.equal(bridge.full_reward, -as_reward.full_reward)
    assert bridge.discount == 1.0


# ----------------------------------------------------------------------------- every form
PREAMBLE = """\
# a comment line
discount: 0.9   # trailing comment
values: reward
states: s-a s_b sc
actions: 2
observations: yes no
"""


def test_every_entry_form_against_hand_built_tensors():
    text = PREAMBLE + """
start include: s-a 2
T: 0 identity
T: 1 uniform
T: 1 : sc
.25 .25 5e-1
T: 1 : s_b : * 0
T: 1 : s_b : s-a : 1.0     # colon before the value (POMDPFiles.jl style)
O: * uniform
O: 0
1 0
0 1
1. -0
O: 1 : * : no 1.0
O: 1 : * : yes 0.0
O: 1 : sc uniform
R: * : * : * : * -1
R: 0 : sc : * : * 1e1
R: 1 : s-a : s_b : no 2.5
R: 1 : s_b : sc
3 4
R: 1 : sc
1 2
3 4
5 6
"""
    p = parse_pomdp(text, "forms.POMDP")
    T = np.zeros((2, 3, 3))
    T[0] = np.eye(3)
    T[1] = 1 / 3
    T[1, 2] = [0.25, 0.25, 0.5]
    T[1, 1] = [1, 0, 0]
    O = np.zeros((2, 3, 2))
    O[0] = [[1, 0], [0, 1], [1, 0]]
    O[1] = [[0, 1], [0, 1], [0.5, 0.5]]
    R = np.full((2, 3, 3, 2), -1.0)
    R[0, 2] = 10
    R[1, 0, 1, 1] = 2.5
    R[1, 1, 2] = [3, 4]
    R[1, 2] = [[1, 2], [3, 4], [5, 6]]
    np.testing.assert_array_equal(p.transition.numpy(), T)
    np.testing.assert_array_equal(p.observation.numpy(), O)
    np.testing.assert_array_equal(p.full_reward.numpy(), R)
    np.testing.assert_array_equal(p.initial_belief.numpy(), [0.5, 0, 0.5])
    assert p.discount == 0.9
    assert p.state_names == ("s-a", "s_b", "sc") and p.action_names == ("a0", "a1")
    assert p.observation_names == ("yes", "no") and p.name == "forms"
    assert not p.terminal.any()
    np.testing.assert_array_equal(p.initial_observation.numpy(), np.full((3, 2), 0.5))


BODY = "T: * identity\nO: * uniform\nR: 0 : * : * : * 1\n"


@pytest.mark.parametrize("start, expected", [
    ("", [1 / 3] * 3),
    ("start: uniform\n", [1 / 3] * 3),
    ("start: 0.2 0.3 0.5\n", [0.2, 0.3, 0.5]),
    ("start: sc\n", [0, 0, 1]),
    ("start: 1\n", [0, 1, 0]),
    ("start include: 0 sc\n", [0.5, 0, 0.5]),
    ("start exclude: s-a\n", [0, 0.5, 0.5]),
    ("start exclude: 1 2\n", [1, 0, 0]),
])
def test_start_forms(start, expected):
    p = parse_pomdp(PREAMBLE + start + BODY)
    np.testing.assert_allclose(p.initial_belief.numpy(), expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("start", ["start: 0\n", "start: 1\n", "start: 1.0\n", "start include: 0\n", ""])
def test_start_with_one_state(start):
    p = parse_pomdp("states: 1\nactions: 1\nobservations: 1\n" + start + "T: 0 identity\nO: 0 uniform\n")
    assert p.initial_belief.tolist() == [1.0]


def test_counts_cost_defaults_and_later_entries_override():
    text = "values: cost\nstates: 2\nactions: 1\nobservations: 1\n" \
           "T: 0 : * : 0 1\nT: 0 : 1 : 0 0.5\nT: 0 : 1 : 1 0.5\nO: 0 : * : 0 1\nR: 0 : 1 : * : * 3\n"
    p = parse_pomdp(text)
    assert p.discount == 1.0  # no discount: given, as in ejs4-7
    np.testing.assert_array_equal(p.transition.numpy(), [[[1, 0], [0.5, 0.5]]])
    assert p.reward.shape == (1, 2, 1, 1)
    np.testing.assert_array_equal(p.expected_reward.numpy(), [[0, -3]])


# ----------------------------------------------------------------------------- errors
def error_of(text: str, filename: str = "bad.POMDP") -> POMDPParseError:
    with pytest.raises(POMDPParseError) as info:
        parse_pomdp(text, filename)
    err = info.value
    assert "\n" not in str(err) and isinstance(err, ValueError)
    return err


@pytest.mark.parametrize("body, line, column, part", [
    # unknown state name
    ("T: 0 : s-z : sc 1.0\n", 7, 8, "unknown state 's-z' in T:"),
    # wrong number of entries in a row (2 states given for 3)
    ("T: 0 : sc\n0.5 0.5\nO: * uniform\n", 9, 1, "expected 3 numbers for a T: row"),
    # too many
    ("T: 0 : sc\n0.5 0.5 0 0\n", 8, 11, "too many numbers for a T: row"),
    # bad numbers
    ("T: 0 : sc : sc 1.0.0\n", 7, 16, "'1.0.0' is not a number"),
    ("T: 0 : sc : sc nan\n", 7, 16, "expected a number for a T: entry"),
    ("T: 0 : sc : sc 1_0\n", 7, 16, "'1_0' is not a number"),
    # numbers that overflow float64 (they read as inf): at the token, not only in the validator
    ("R: * : * : * : * 1e999\n", 7, 18, "'1e999' is too large for a float64 (in an R: entry)"),
    ("T: 0\n1 0 0\n0 1 0\n0 0 -1e400\n", 10, 5, "'-1e400' is too large for a float64 (in the T: 0 matrix"),
    ("start: 0.5 0.5 1e309\n", 7, 16, "'1e309' is too large for a float64 (in start:"),
    # bad keyword
    ("X: 0 : sc : sc 1.0\n", 7, 1, "expected a preamble field"),
    ("T: 0 : sc sc 1.0\n", 7, 11, "expected 3 numbers for a T: row"),
    # index out of range, unknown action, missing colon
    ("T: 2 identity\n", 7, 4, "action 2 is out of range in T:"),
    ("O: go uniform\n", 7, 4, "unknown action 'go' in O:"),
    ("R: 0 1.0\n", 7, 6, "expected ':' after the action of an R: entry"),
    ("O: 0 : 0 : maybe 1\n", 7, 12, "unknown observation 'maybe'"),
    ("start: s-q\n", 7, 8, "unknown state 's-q' in start:"),
    ("start: 0.5 0.5\n", 7, 15, "expected 3 numbers for start:"),  # the end of the file
    ("discount: 0.5\n", 7, 1, "discount: given twice (first on line 2)"),
])
def test_errors_name_file_line_and_column(body, line, column, part):
    err = error_of(PREAMBLE + body)
    assert (err.filename, err.line, err.column) == ("bad.POMDP", line, column), str(err)
    assert part in err.message, str(err)
    assert str(err).startswith(f"bad.POMDP:{line}:{column}: ")


def test_missing_preamble_field():
    err = error_of("discount: 0.5\nstates: 2\nactions: 2\n\nT: * identity\n")
    assert (err.line, err.column) == (5, 1)
    assert "missing preamble field observations:" in str(err)
    err = error_of("states: 2\nactions: 2\n")  # nothing after the preamble
    assert "missing preamble field observations:" in str(err) and err.line == 2


def test_preamble_errors():
    assert "expected 'reward' or 'cost'" in str(error_of("values: profit\n"))
    assert "discount must lie in [0, 1]" in str(error_of("discount: 1.5\n"))
    err = error_of("states: a b a\n")
    assert (err.line, err.column) == (1, 13) and "listed twice" in str(err)
    assert "names cannot begin with a digit" in str(error_of("states: a 2b\nactions: 1\n"))
    err = error_of(PREAMBLE + "T: * identity\nactions: 3\n")
    assert err.line == 8 and "must come before" in str(err)


def test_unnormalised_rows_get_the_validator_message_and_the_entry():
    err = error_of(PREAMBLE + "T: * identity\nT: 1 : s_b\n0.5 0.4 0\nO: * uniform\n")
    assert (err.line, err.column) == (8, 1)
    assert "T[a=1, s=1, :] sums to 0.9, expected 1 within 1e-05" in str(err)
    err = error_of(PREAMBLE + "T: * identity\nO: 0 uniform\n")
    assert err.line is None and str(err).startswith("bad.POMDP: O[a=1, next_s=0, :] sums to 0")
    assert "no O: entry sets this row" in str(err)
    err = error_of(PREAMBLE + "start: 0.5 0.5 0.5\nT: * identity\nO: * uniform\n")
    assert err.line == 7 and "b0[:] sums to 1.5" in str(err)
    err = error_of(PREAMBLE + "T: * identity\nO: * uniform\nO: 0 : 0 : 0 -0.5\n")
    assert err.line == 9 and "is negative" in str(err)


def test_parse_error_pickles_and_reads_files(tmp_path):
    err = error_of(PREAMBLE + "T: 0 : sc : sc x\n")
    again = pickle.loads(pickle.dumps(err))
    assert str(again) == str(err) and again.line == err.line
    path = tmp_path / "broken.pomdp"
    path.write_text(PREAMBLE + "T: 0 : sc : sc x\n")
    with pytest.raises(POMDPParseError, match=r"broken\.pomdp:7:16: "):
        read_pomdp(path)
    with pytest.raises(TypeError):
        parse_pomdp(b"states: 2")


# ----------------------------------------------------------------------------- writer
NAME = st.from_regex(r"[A-Za-z][A-Za-z0-9_\-]{0,5}", fullmatch=True).filter(
    lambda n: n not in {"T", "O", "R", "start", "reward", "cost", "uniform", "identity", "reset",
                        "include", "exclude", "discount", "values", "states", "actions", "observations"})


def _stochastic(rng: np.random.Generator, shape, sparse: bool) -> np.ndarray:
    x = rng.random(shape)
    if sparse:
        x = np.where(rng.random(shape) < 0.7, 0.0, x)
        x[..., 0] += 1e-3  # keep every row non-empty
    return x / x.sum(-1, keepdims=True)


@st.composite
def models(draw):
    S, A, O = draw(st.integers(1, 4)), draw(st.integers(1, 3)), draw(st.integers(1, 3))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    sparse = draw(st.booleans())
    reward_shape = draw(st.sampled_from([(A, S, 1, 1), (A, S, S, 1), (A, S, 1, O), (A, S, S, O), (1, 1, 1, 1)]))
    reward = rng.normal(size=reward_shape) * draw(st.sampled_from([1.0, 1e-7, 1e9]))
    if draw(st.booleans()):
        reward[..., :1] = 0.0
    names = {}
    for key, n in (("state_names", S), ("action_names", A), ("observation_names", O)):
        if draw(st.booleans()):
            names[key] = draw(st.lists(NAME, min_size=n, max_size=n, unique=True))
    return TabularPOMDP(
        torch.as_tensor(_stochastic(rng, (A, S, S), sparse)),
        torch.as_tensor(_stochastic(rng, (A, S, O), sparse)),
        torch.as_tensor(reward),
        torch.as_tensor(_stochastic(rng, (S,), sparse)),
        discount=draw(st.floats(0, 1)),
        name="random",
        **names,
    )


def compact_shape(reward: torch.Tensor, S: int, O: int) -> tuple[int, ...]:
    full = reward.expand(reward.shape[0], reward.shape[1], S, O)
    s2 = 1 if (full == full[:, :, :1]).all() else S
    o = 1 if (full == full[..., :1]).all() else O
    return (s2, o)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(models())
def test_round_trip_is_exact(pomdp):
    text = format_pomdp(pomdp)
    again = parse_pomdp(text, "random.POMDP")
    assert_same_model(pomdp, again)
    assert tuple(again.reward.shape[2:]) == compact_shape(pomdp.reward, pomdp.num_states, pomdp.num_observations)
    assert format_pomdp(again) == text
    counts = parse_pomdp(format_pomdp(pomdp, names=False))
    assert_same_model(pomdp, counts, names=False)


def test_writer_refuses_what_the_format_cannot_say(tmp_path):
    episodic = tiger(episodic=True)
    with pytest.raises(ValueError, match="terminal states"):
        format_pomdp(episodic)
    text = format_pomdp(episodic, allow_lossy=True)
    assert "# not expressible in this format and dropped: terminal states ['done']" in text
    back = parse_pomdp(text)
    assert torch.equal(back.transition, episodic.transition) and not back.terminal.any()
    bad = tiger().replace(state_names=("tiger left", "tiger-right"))
    with pytest.raises(ValueError, match="state name 'tiger left' cannot be written"):
        format_pomdp(bad)
    assert "states: 2" in format_pomdp(bad, names=False)
    for name in ("uniform", "2nd", "a.b", "a:b"):
        with pytest.raises(ValueError, match="cannot be written"):
            format_pomdp(tiger().replace(action_names=(name, "open-left", "open-right")))


def test_write_pomdp_is_atomic_and_reads_back(tmp_path):
    model = tiger(discount=0.9, accuracy=0.7)
    path = write_pomdp(model, tmp_path / "t.POMDP")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.POMDP"]
    back = read_pomdp(path)
    assert_same_model(model, back)
    assert back.name == "t"
    with pytest.raises(OSError):
        write_pomdp(model, tmp_path / "missing-dir" / "t.POMDP")


def test_dtype_and_device_options():
    p = parse_pomdp(PREAMBLE + BODY, dtype=torch.float32, device="cpu")
    assert p.dtype == torch.float32 and p.reward.dtype == torch.float32


def test_parsing_three_megabytes_takes_seconds_at_most():
    """A dense 60-state model with an outcome-dependent reward, about 3 MB of text."""
    rng = np.random.default_rng(3)
    S, A, O = 60, 2, 21
    model = TabularPOMDP(
        torch.as_tensor(_stochastic(rng, (A, S, S), False)),
        torch.as_tensor(_stochastic(rng, (A, S, O), False)),
        torch.as_tensor(rng.normal(size=(A, S, S, O))),
        torch.as_tensor(_stochastic(rng, (S,), False)),
        discount=0.95,
    )
    text = format_pomdp(model)
    assert len(text) > 3_000_000
    start = time.perf_counter()
    back = parse_pomdp(text)
    elapsed = time.perf_counter() - start
    assert_same_model(model, back)
    assert elapsed < 5.0, f"parsing {len(text) / 1e6:.1f} MB took {elapsed:.2f} s"


def test_a_sparse_model_is_written_as_its_dense_tables(pomdp_dir):
    from ignota.models.pomdpx import parse_pomdpx
    from ignota.models.pomdpx_write import format_pomdpx

    p = read_pomdp(pomdp_dir / "tiger.95.POMDP")
    q = p.to_sparse()
    assert format_pomdp(q) == format_pomdp(p)
    back = parse_pomdpx(format_pomdpx(q))
    torch.testing.assert_close(back.transition, p.transition)


SPARSE_FILES = ["tiger.95.POMDP", "4x3.95.POMDP", "hallway.pomdp", "cheese.95.POMDP", "shuttle.95.POMDP",
                "1d.noisy.pomdp", "aloha-10max.POMDP"]


@pytest.mark.parametrize("name", SPARSE_FILES)
def test_sparse_parse_equals_the_dense_parse(name, pomdp_dir, monkeypatch):
    """Large tables are parsed into a sparse table (entries and overrides as the dense array):
    forced here on small files of the collection, the model is the dense parse's."""
    import ignota.models.pomdp as pomdp_module
    import ignota.models.pomdp_file as pomdp_file

    dense = read_pomdp(pomdp_dir / name)
    monkeypatch.setattr(pomdp_file, "SPARSE_MIN_ENTRIES", 0)
    monkeypatch.setattr(pomdp_module, "SPARSE_MIN_ENTRIES", 0)
    monkeypatch.setattr(pomdp_module, "SPARSE_MAX_DENSITY", 1.0)
    sparse = read_pomdp(pomdp_dir / name)
    assert sparse.is_sparse
    torch.testing.assert_close(sparse.transition.to_dense(), dense.transition, rtol=0, atol=0)
    torch.testing.assert_close(sparse.to_dense().observation, dense.observation, rtol=0, atol=0)
    torch.testing.assert_close(sparse.reward, dense.reward)


@pytest.mark.parametrize("body, message", [
    ("T: 0 : a : b 0.5\nT: 0 : b uniform\nO: * uniform\n", r"T\[a=0, s=0, :\] sums to 0.5"),
    ("T: * identity\nT: 0 : b : a 0.5\nO: * uniform\n", r"T\[a=0, s=1, :\] sums to 1.5"),
    ("T: * uniform\nO: 0 : a : x -0.5\nO: 0 : a : y 1.5\nO: 0 : b uniform\n", r"O\[a=0, next_s=0, o=0\] = -0.5"),
])
def test_sparse_parse_locates_invalid_rows_as_the_dense_one(body, message, monkeypatch):
    import ignota.models.pomdp_file as pomdp_file

    text = "discount: 0.9\nvalues: reward\nstates: a b\nactions: 1\nobservations: x y\n" + body
    with pytest.raises(POMDPParseError) as dense:
        parse_pomdp(text)
    monkeypatch.setattr(pomdp_file, "SPARSE_MIN_ENTRIES", 0)
    with pytest.raises(POMDPParseError, match=message) as sparse:
        parse_pomdp(text)
    assert str(sparse.value) == str(dense.value)


def test_uniform_on_a_huge_sparse_table_is_refused_before_expanding():
    from ignota.models.limits import MemoryLimitError

    text = "discount: 0.9\nvalues: reward\nstates: 200000\nactions: 2\nobservations: 2\nT: * uniform\n"
    with pytest.raises((MemoryLimitError, POMDPParseError), match="memory limit"):
        parse_pomdp(text)


def test_sparse_parse_overrides_as_the_dense_array(monkeypatch):
    """Later entries replace earlier ones, a row entry replacing the whole row and a point
    entry one value (also when it writes 0), with wildcards."""
    import ignota.models.pomdp as pomdp_module
    import ignota.models.pomdp_file as pomdp_file

    text = ("discount: 0.9\nvalues: reward\nstates: a b c\nactions: 2\nobservations: x y\n"
            "T: * : * : b 1.0\nT: 0 : a 1 0 0\nT: 1 identity\nT: 1 : c : a 0.5\nT: 1 : c : c 0.5\n"
            "T: 1 : b : b 0\nT: 1 : b : a 1\nT: 0 : c uniform\n"
            "O: * uniform\nO: 0 : b : x 1\nO: 0 : b : y 0\n")
    dense = parse_pomdp(text)
    monkeypatch.setattr(pomdp_file, "SPARSE_MIN_ENTRIES", 0)
    monkeypatch.setattr(pomdp_module, "SPARSE_MIN_ENTRIES", 0)
    monkeypatch.setattr(pomdp_module, "SPARSE_MAX_DENSITY", 1.0)
    sparse = parse_pomdp(text)
    assert sparse.is_sparse
    torch.testing.assert_close(sparse.transition.to_dense(), dense.transition, rtol=0, atol=0)
    torch.testing.assert_close(sparse.to_dense().observation, dense.observation, rtol=0, atol=0)
