# The manual: `make docs` builds it into site/ with `mkdocs build --strict` (a broken link,
# a missing page or reference, or a docstring the API reference cannot render fails).
site_name: scenerep
site_description: RL decision-making for urban autonomous driving with the Scene-Rep Transformer
docs_dir: docs
site_dir: site
strict: true
# the page generators are build scripts, not pages
exclude_docs: |
  *.py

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
        - docs/gen_config_reference.py
        - docs/gen_results_page.py
        - docs/gen_cli_reference.py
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
  - Getting started: guide/getting-started.md
  - User guide:
      - Scenarios and backends: guide/scenarios.md
      - SMARTS backend: guide/smarts.md
      - Scene state, action, reward, outcomes: guide/state.md
      - Training: guide/training.md
      - Evaluation: guide/evaluation.md
      - Sweeps on a cluster: guide/sweeps.md
      - Reports and analyses: guide/reports.md
      - Analysis figures: guide/analysis.md
      - Stable-Baselines3: guide/sb3.md
      - Package layout: guide/layout.md
  - Configuration reference: reference/config.md
  - Command-line reference: reference/cli.md
  - API reference:
      - scenerep.envs: reference/api/envs.md
      - scenerep.agents: reference/api/agents.md
      - scenerep.models: reference/api/models.md
      - scenerep.training: reference/api/training.md
      - scenerep.evaluation, runs, collect: reference/api/evaluation.md
      - scenerep.registry, config: reference/api/registry.md
      - scenerep.sweep (scenerep sweep): reference/api/sweep.md
      - scenerep.analysis.report (scenerep report): reference/api/report.md
      - scenerep.scene: reference/api/scene.md
      - scenerep.backends: reference/api/backends.md
      - scenerep.analysis: reference/api/analysis.md
      - scenerep.sb3: reference/api/sb3.md
  - Design notes: design.md
  - Experiments:
      - experiments/index.md
      - The entropy temperature: experiments/temperature.md
      - Full runs on left_turn: experiments/left-turn.md
      - The SLT setting: experiments/slt.md
      - Full runs on roundabout_a: experiments/roundabout-a.md
      - Full runs on roundabout_b: experiments/roundabout-b.md
      - Full runs on roundabout_c: experiments/roundabout-c.md
      - Full runs on double_merge: experiments/double-merge.md
      - The ablation presets (Table V): experiments/ablations.md
      - Calibration (rule-based drivers): experiments/calibration.md
      - A longer SMARTS training run: experiments/smarts-training.md
      - SMARTS traffic that does not yield: experiments/smarts-traffic.md
      - Learning happens (the small task): experiments/learning-test.md
      - Speed: experiments/speed.md
  - Reproducing the paper:
      - reproducing.md
      - Current results: results.md
