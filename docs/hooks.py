"""MkDocs hook: one API reference page per module, generated at build time (so a new module is
documented without editing the site), and an index of them.

The packages are read from their folders (``models/``, ``inference/``, ``policies/``,
``experiments/``, ``ignota/``), statically by mkdocstrings' griffe: nothing is imported. They
install as ``ignota.models`` etc.; griffe sees them under their folder names, and each page's
heading gives the installed name.
"""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]

#: folder -> installed name, in the order imports flow
PACKAGES = {"models": "ignota.models", "inference": "ignota.inference", "policies": "ignota.policies",
            "experiments": "ignota.experiments", "ignota": "ignota"}


def modules() -> dict[str, list[tuple[str, str]]]:
    """``{folder: [(griffe path, installed name), ...]}``: every package and public module under
    each folder (subpackages included), each package before its modules."""
    out: dict[str, list[tuple[str, str]]] = {}
    for folder, installed in PACKAGES.items():
        rows = []
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            if any(p.startswith("_") for p in parts[:-1]) or "__pycache__" in parts:
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            elif parts[-1].startswith("_"):
                continue
            if not (path.parent / "__init__.py").exists():
                continue
            rows.append((".".join((folder, *parts)), ".".join((installed, *parts))))
        out[folder] = sorted(rows, key=lambda row: row[1].split("."))
    return out


def _page(griffe_path: str, installed: str) -> str:
    return (f"# {installed}\n\n::: {griffe_path}\n    options:\n      heading: {installed}\n"
            f"      show_root_heading: false\n")


def on_files(files, config):
    index = ["# API reference", "",
             "Generated from the docstrings (numpydoc style; shapes and the thesis' equations are named in "
             "each). The packages in the order imports flow: `models` <- `inference` <- `policies` <- "
             "`experiments`; `ignota` holds the version and the command line.", ""]
    for folder, rows in modules().items():
        index += [f"## {PACKAGES[folder]}", ""]
        for griffe_path, installed in rows:
            uri = f"api/{installed}.md"
            files.append(File.generated(config, uri, content=_page(griffe_path, installed)))
            index.append(f"- [`{installed}`]({installed}.md)")
        index.append("")
    files.append(File.generated(config, "api/index.md", content="\n".join(index)))
    return files
