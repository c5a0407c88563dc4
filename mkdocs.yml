site_name: ocbounce
site_description: Optimal control of hybrid rhythmic-discrete tasks - the bouncing ball of Ronsse, Wei & Sternad (2010)
repo_url: ""
theme:
  name: material
  features:
    - content.code.copy
nav:
  - Getting started: index.md
  - The model: model.md
  - Backends: backends.md
  - python-control: python_control.md
  - Extending (cost, plug-ins): extending.md
  - Other plants: plants.md
  - Reproducing the paper: reproduction.md
  - Fitting your own data: fitting.md
  - Sensory noise and delay: estimation.md
  - Perturbations and sensory delay (studies): studies.md
  - Tutorial: tutorial.md
  - Gallery (every figure): gallery.md
  - Architecture: architecture.md
  - API reference: api.md
# Formulas: pymdownx.arithmatex marks them, MathJax (shipped in docs/javascripts/mathjax/,
# no network needed to build or to read the site) typesets them.
extra_css:
  - stylesheets/tables.css
extra_javascript:
  - javascripts/mathjax-config.js
  - javascripts/mathjax/tex-svg-full.js
# The griffe extension that renders the docstrings' RST roles and math (not a page).
exclude_docs: |
  /_ext/
  /javascripts/mathjax/README.md
  /studies/**/*.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
hooks:
  - docs/_ext/mathjax_bundle.py
  - docs/_ext/notebook_page.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/_ext/rst_docstrings.py:RSTDocstrings
            docstring_style: numpy
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
validation:
  links:
    not_found: warn
    anchors: warn
