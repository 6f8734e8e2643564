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


# --------------------------------------------------------------------------- untrusted destinations (issue 11, item 2)
import os  # noqa: E402

from ignota.models.atomic import resolve_target, write_output  # noqa: E402


def test_a_planted_link_at_the_old_fixed_temporary_name_is_not_followed(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    (tmp_path / "ep.jsonl.tmp").symlink_to(victim)
    write_text_atomic(tmp_path / "ep.jsonl", "data")
    assert victim.read_text() == "keep"
    assert (tmp_path / "ep.jsonl").read_text() == "data"


def test_a_link_the_user_named_is_written_through(tmp_path):
    (tmp_path / "real").mkdir()
    target = tmp_path / "real" / "model.txt"
    target.write_text("old")
    os.chmod(target, 0o600)
    link = tmp_path / "link.txt"
    link.symlink_to(target)
    write_text_atomic(link, "new")
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_text() == "new"
    assert oct(os.stat(target).st_mode & 0o777) == oct(0o600)  # the replaced file keeps its mode


def test_a_dangling_link_creates_its_target(tmp_path):
    link = tmp_path / "link.txt"
    link.symlink_to(tmp_path / "made.txt")
    write_text_atomic(link, "x")
    assert link.is_symlink() and (tmp_path / "made.txt").read_text() == "x"


def test_devices_are_refused_without_writing_to_them():
    # read-only checks: a regression must not be able to replace a real device (tests may run as root)
    for path in ("/dev/null", "/dev/zero"):
        with pytest.raises(ValueError, match="it is a device, not a regular file"):
            resolve_target(path)


@pytest.mark.parametrize("kind", ["fifo", "link-to-fifo"])
def test_fifos_are_refused(tmp_path, kind):
    fifo = tmp_path / "f"
    os.mkfifo(fifo)
    path = fifo if kind == "fifo" else tmp_path / "out"
    if kind == "link-to-fifo":
        path.symlink_to(fifo)
    with pytest.raises(ValueError, match="it is a FIFO, not a regular file"):
        write_text_atomic(path, "x")
    assert fifo.is_fifo() and (kind == "fifo" or path.is_symlink())


def test_dash_is_standard_output(capsys, tmp_path):
    assert write_output("-", "hello\n") is None
    assert capsys.readouterr().out == "hello\n"
    assert write_output(tmp_path / "a", "x").read_text() == "x"
