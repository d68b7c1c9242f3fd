site_name: dtdata
site_description: robomimic demonstrations as a Parquet store; rewards relabelled in MuJoCo; %BC, DT and BC trained and evaluated in robosuite
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
    - search.highlight
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            show_source: false
            docstring_style: google
            show_root_heading: true
            members_order: source
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guide:
      - Converting robomimic files: guide/convert.md
      - Rewards and relabelling: guide/rewards.md
      - Observations from states: guide/observations.md
      - Quality and %BC: guide/quality.md
      - Training and evaluation: guide/training.md
      - Data for other learners: guide/learners.md
      - Inspecting in rerun: guide/inspect.md
      - Exporting: guide/export.md
      - Scale: guide/scale.md
      - "Scale: relabelling all of robomimic": guide/scale-estimate.md
  - Reference:
      - The store: reference/store.md
      - Files from robomimic and robosuite: reference/files.md
      - Command line: reference/cli.md
      - Python API: reference/api.md
      - Dependencies: reference/dependencies.md
      - Layout of the code: reference/layout.md
  - Measured:
      - Results: results.md
      - Benchmarks: benchmarks.md
      - Testing: testing.md
      - Experiments: experiments/README.md
      - "Experiment: n-step returns": experiments/nstep-lift.md
      - "Experiment: prompts": experiments/prompts-lift.md
      - "Experiment: mixing (Lift)": experiments/mixing-lift.md
      - "Experiment: mixing (Can)": experiments/mixing-can.md
