"""One version: ``ignota.__version__``, read by pyproject.toml, printed by ``ignota --version`` and
named by the CHANGELOG's newest entry."""

from __future__ import annotations

import re

import pytest

import ignota

from .cli._run import in_process
from .conftest import REPO

tomllib = pytest.importorskip("tomllib", reason="tomllib is in the standard library from Python 3.11")


def test_pyproject_reads_the_version_from_the_package():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "ignota.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+", ignota.__version__)


def test_changelog_names_the_version_first():
    versions = re.findall(r"^## (\d+\.\d+\.\d+)", (REPO / "CHANGELOG.md").read_text(), flags=re.M)
    assert versions and versions[0] == ignota.__version__


def test_the_command_line_prints_it(capsys):
    with pytest.raises(SystemExit) as exit_:
        in_process(capsys, "--version")
    assert exit_.value.code == 0 and capsys.readouterr().out.strip() == f"ignota {ignota.__version__}"


def test_py_typed_is_shipped():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert (REPO / "ignota" / "py.typed").exists()
    assert "py.typed" in project["tool"]["setuptools"]["package-data"]["*"]
