# The reference site: `mkdocs build --strict` (tests/test_docs_site.py builds it into a temporary
# folder; no network is needed). Install with `pip install -e ".[docs]"`.
site_name: ignota
site_description: Learning and acting in unknown, partially observable worlds (PyTorch + Pyro)
docs_dir: docs
strict: true
theme:
  name: mkdocs
exclude_docs: |
  hooks.py
  *.py
hooks:
  - docs/hooks.py
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
validation:
  omitted_files: info  # the API pages are reached from api/index.md
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Thesis chapters:
      - "Ch. 2: planning in known POMDPs": chapter2.md
      - "Ch. 4-5: policy search with finite-state controllers": chapter5.md
      - "Ch. 6: Bayesian POMDP learning": chapter6.md
      - "Ch. 7: topological maps": chapter7.md
  - Results at the thesis' scale:
      - "Chapter 5 tables": chapter5_paper_tables.md
      - "Chapter 6 results": chapter6_paper_results.md
      - "Chapter 6: how honest is each posterior": posteriors.md
      - "Chapter 7 maps": chapter7_maps/README.md
  - Command line: cli.md
  - File formats: formats.md
  - Deviations from the thesis: deviations.md
  - API reference: api/index.md
