"""The reference site (mkdocs.yml, docs/): every page the navigation names exists, every module
has an API page, and ``mkdocs build --strict`` succeeds (default tier, so CI builds the site), so a broken link or
reference, or a docstring mkdocstrings cannot parse, fails."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys

import pytest

from .conftest import REPO


def _hooks():
    spec = importlib.util.spec_from_file_location("ignota_docs_hooks", REPO / "docs" / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_page_in_the_navigation_exists():
    text = (REPO / "mkdocs.yml").read_text()
    pages = re.findall(r":\s+([\w./-]+\.md)\s*$", text, flags=re.M)
    assert "index.md" in pages and "cli.md" in pages and "deviations.md" in pages
    for page in pages:
        if not page.startswith("api/"):
            assert (REPO / "docs" / page).exists(), page


def test_every_module_gets_an_api_page():
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]')")
    rows = {installed for group in _hooks().modules().values() for _, installed in group}
    for folder, package in (("models", "ignota.models"), ("inference", "ignota.inference"),
                            ("policies", "ignota.policies"), ("experiments", "ignota.experiments")):
        for path in (REPO / folder).glob("*.py"):
            if not path.name.startswith("_"):
                assert f"{package}.{path.stem}" in rows, path
    assert "ignota.models.worlds.tiger" in rows and "ignota.cli" in rows


def test_chapter_pages_link_to_modules_that_exist():
    for page in sorted((REPO / "docs").glob("chapter[0-9].md")):
        for target in re.findall(r"\]\(api/(ignota[\w.]*)\.md\)", page.read_text()):
            parts = target.split(".")[1:]
            folder = {"models": "models", "inference": "inference", "policies": "policies",
                      "experiments": "experiments"}.get(parts[0], "ignota")
            rest = parts[1:] if folder != "ignota" else parts
            path = REPO / folder / "/".join(rest)
            assert path.with_suffix(".py").exists() or (path / "__init__.py").exists(), (page.name, target)


def test_the_site_builds_strictly(tmp_path):
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]')")
    pytest.importorskip("mkdocstrings", reason="mkdocstrings is not installed (pip install -e '.[docs]')")
    result = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(REPO / "mkdocs.yml"),
                             "-d", str(tmp_path / "site")], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-4000:]
    assert (tmp_path / "site" / "api" / "ignota.policies.sarsop_policy" / "index.html").exists()
    home = (tmp_path / "site" / "index.html").read_text()
    assert "A short tour" in home  # the README, included
