"""Every notebook runs, top to bottom, at a tiny scale (IGNOTA_NOTEBOOK_SCALE=tiny), so that
they cannot rot; and every notebook in notebooks/ is in this list (add new ones here)."""

import os
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = [
    "ch2_planning.ipynb",
    "ch5_policy_search.ipynb",
    "ch6_bayesian_pomdp.ipynb",
    "ch7_topological_maps.ipynb",
    "modifying_a_generative_model.ipynb",
    "swapping_the_inference_method.ipynb",
]


def test_every_notebook_is_listed():
    present = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
    assert present == sorted(NOTEBOOKS), "notebooks/ and NOTEBOOKS differ: keep the list in step"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs(name, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("IGNOTA_NOTEBOOK_SCALE", "tiny")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONWARNINGS", "ignore")
    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    client.execute()
