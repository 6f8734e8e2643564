"""Run the ``ignota`` command line in a subprocess (as a user would)."""

from __future__ import annotations

import subprocess
import sys


def ignota(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ignota", *map(str, args)], capture_output=True,
                          text=True, timeout=120, cwd=cwd)


def assert_user_error(result: subprocess.CompletedProcess, *parts: str) -> str:
    """Exit status 2, one line on stderr naming the problem, no traceback, nothing on stdout."""
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr and result.stdout == ""
    for part in parts:
        assert part in lines[0], lines[0]
    return lines[0]


def in_process(capsys, *args) -> subprocess.CompletedProcess:
    """The same command through :func:`ignota.cli.main` in this process (fast: no new
    interpreter), with the result shaped like :func:`ignota`'s."""
    from ignota.cli import main

    capsys.readouterr()
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return subprocess.CompletedProcess(list(args), code, captured.out, captured.err)
