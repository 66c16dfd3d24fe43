# The docs site: `.venv/bin/mkdocs serve` while editing docs/, `mkdocs build --strict` in CI (.ci/run).
site_name: bench
site_description: A harness for improving large offline-trained robot policies through online interaction
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
    - search.highlight
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              # the docstrings document grouped arguments ("num_envs / eval_envs") and leave
              # types to the annotations
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            members_order: source
            heading_level: 3
            show_signature_annotations: true
            separate_signature: true
validation:
  links:
    absolute_links: warn
    unrecognized_links: warn
    anchors: warn
nav:
  - Home: index.md
  - Getting started:
      - Install: install.md
      - Quickstart: quickstart.md
  - User guide:
      - Tasks and demonstrations: tasks.md
      - Base policies: base-policies.md
      - Online training: online-training.md
      - Methods: methods.md
      - Writing a method: writing-a-method.md
      - Sweeps, SLURM and resuming: sweeps.md
      - Results, tables and plots: results.md
      - Performance and devices: performance.md
      - Troubleshooting: troubleshooting.md
  - Reproducing the paper:
      - Studies: studies.md
      - The study protocol: protocol.md
  - API reference: reference.md
