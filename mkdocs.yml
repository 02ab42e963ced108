site_name: valvejax
site_description: A differentiable hydraulic proportional valve with LuGre friction, in JAX.
repo_name: valvejax
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - toc.integrate
  palette:
    scheme: default
  font: false  # no Google Fonts fetch: the site builds and reads offline

markdown_extensions:
  - admonition
  - toc:
      permalink: "¤"
      toc_depth: 3
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

hooks:
  - docs/_hooks/notebooks.py  # renders ../notebooks/*.ipynb without copying them into docs/

exclude_docs: |
  _hooks/

plugins:
  - search
  - autorefs
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      execute: false
      include_source: true
      ignore_h1_titles: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null  # docstrings are Markdown in the **Arguments:** style, as diffrax/equinox
            show_root_heading: true
            show_root_full_path: true
            show_root_toc_entry: true
            show_symbol_type_heading: false
            show_if_no_docstring: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: false
            show_source: false
            show_bases: true
            members_order: source
            inherited_members: false
            filters: ["!^_", "^__init__$", "^__call__$"]
            heading_level: 3

nav:
  - Home: index.md
  - API:
      - api/model.md
      - api/signals_drives.md
      - api/solve.md
      - api/metrics.md
      - api/data.md
      - api/fit.md
      - api/diagnose.md
      - api/optimise.md
      - api/closed_loop.md
      - api/cli.md
  - Notebooks:
      - notebooks/01_thesis_valve.ipynb
      - notebooks/02_identify.ipynb
      - notebooks/03_diagnose.ipynb
      - notebooks/04_optimise.ipynb
      - notebooks/05_emps_real_data.ipynb
