"""Atomic writes: a failed write leaves the old file and no temporary behind."""

import pytest

from ignota.models.atomic import atomic_path, write_text_atomic


def test_write_replaces_and_leaves_nothing_else(tmp_path):
    p = write_text_atomic(tmp_path / "a.txt", "one")
    write_text_atomic(p, "two")
    assert p.read_text() == "two"
    assert [q.name for q in tmp_path.iterdir()] == ["a.txt"]


def test_failed_write_keeps_the_old_file(tmp_path):
    p = write_text_atomic(tmp_path / "a.txt", "old")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["a.txt"]


def test_missing_folder_is_an_error_unless_asked(tmp_path):
    with pytest.raises(OSError):
        write_text_atomic(tmp_path / "missing" / "a.txt", "x")
    assert write_text_atomic(tmp_path / "made" / "a.txt", "x", make_parents=True).read_text() == "x"


def test_suffix_ends_the_temporary_name(tmp_path):
    with atomic_path(tmp_path / "f.png", suffix=".png") as tmp:
        assert tmp.name.endswith(".png") and tmp.parent == tmp_path
        tmp.write_bytes(b"x")
    assert (tmp_path / "f.png").read_bytes() == b"x"
