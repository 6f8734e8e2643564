# Two commands on a fresh machine from a clean clone:
#   make reproduce  runs the main job: every thesis table and figure at quick scale
#   make test   runs the test suite
#   make notebooks  re-executes the notebooks in place (installs the [notebooks] extra)
# Each creates the virtual environment .venv and installs what it needs.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: reproduce reproduce-paper demo test test-slow notebooks docs venv clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first, pinned to the release that pip finds on this machine's disk (CPU build)
	$(PY) -m pip install --quiet "torch==2.13.0" || $(PY) -m pip install --quiet "torch>=2.1"
	$(PY) -m pip install --quiet -e ".[test,ray,docs]"
	touch $(STAMP)

venv: $(STAMP)

reproduce: $(STAMP)
	$(VENV)/bin/ignota reproduce all --scale quick --out results

reproduce-paper: $(STAMP)
	$(VENV)/bin/ignota reproduce all --scale paper --out results-paper

demo: $(STAMP)
	$(VENV)/bin/ignota worlds
	$(VENV)/bin/ignota info tiger
	$(VENV)/bin/ignota simulate tiger --episodes 3 --max-steps 10 --seed 1 --out demo-episodes.jsonl
	@head -n 3 demo-episodes.jsonl

# re-execute every notebook in place at its default (quick) scale, so the committed outputs are current
notebooks: $(STAMP)
	$(PY) -m pip install --quiet -e ".[notebooks]"
	cd notebooks && for nb in *.ipynb; do \
		echo "$$nb"; MPLBACKEND=Agg ../$(PY) -m jupyter nbconvert --to notebook --execute --inplace \
			--ExecutePreprocessor.timeout=3600 "$$nb" || exit 1; done

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# the reference site into site/ (mkdocs build --strict: a broken reference fails)
docs: $(STAMP)
	$(VENV)/bin/mkdocs build --strict -d site

clean:
	rm -rf $(VENV) build *.egg-info
