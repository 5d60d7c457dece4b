site_name: hocbf
site_description: Learning high-order control barrier functions for safety-critical control
repo_url: https://github.com/hocbf/hocbf
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - admonition
  - tables
  - toc: {permalink: true}
  - pymdownx.superfences
  - pymdownx.arithmatex: {generic: true}
extra_javascript:
  - javascripts/mathjax-config.js
  - assets/mathjax/tex-mml-chtml.js   # copied from the django-static-mathjax package by docs/hooks/mathjax.py
extra_css:
  - stylesheets/extra.css
hooks:
  - docs/hooks/mathjax.py
exclude_docs: |
  hooks/
  *.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [., plugins]
          options: {show_source: false, docstring_style: google, show_root_heading: true, members_order: source}
nav:
  - Home: index.md
  - Install: install.md
  - Quick start: quickstart.md
  - Writing a plugin: plugins.md
  - The math: math.md
  - Learning the remainder: learning.md
  - Reinforcement learning: rl.md
  - Differentiable filter: differentiable.md
  - Study files: studies.md
  - Results: results.md
  - Real plants: plants.md
  - Performance: performance.md
  - The fast path: fastpath.md
  - Scaling out: scaling.md
  - Security: security.md
  - API: api.md
