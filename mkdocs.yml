# The manual: `make docs` builds it into site/ with `mkdocs build --strict` (a broken link,
# a missing page or reference, or a docstring the API reference cannot render fails).
site_name: scenerep
site_description: RL decision-making for urban autonomous driving with the Scene-Rep Transformer
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_pages.py
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            # Our docstrings are plain prose with `code` spans, not Google / NumPy sections.
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2

nav:
  - Home: index.md
  - guide/analysis.md
  - guide/sb3.md
  - guide/smarts.md
  - API reference:
      - reference/api/envs.md
      - reference/api/agents.md
      - reference/api/models.md
      - reference/api/training.md
      - reference/api/evaluation.md
      - reference/api/registry.md
      - reference/api/sweep.md
      - reference/api/report.md
      - reference/api/scene.md
      - reference/api/backends.md
      - reference/api/analysis.md
      - reference/api/sb3.md
