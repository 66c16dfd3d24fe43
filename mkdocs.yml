# The docs site: `.venv/bin/mkdocs serve` while editing docs/, `mkdocs build --strict` in CI (.ci/run).
site_name: bench
site_description: A harness for improving large offline-trained robot policies through online interaction
docs_dir: docs
# the griffe extension below is build code, not a page
exclude_docs: |
  _griffe/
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
            # bench's option dataclasses open their docstrings with an unindented `Args:` list;
            # this reads each field as a row of the parameter table (docs/_griffe/)
            extensions:
              - docs/_griffe/options_docstrings.py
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
      - Methods:
          - Overview: methods.md
          - Policy Decorator and Residual RL: methods/policy_decorator.md
          - Jump-Start RL: methods/jsrl.md
          - The base alone: methods/base.md
          - SAC from scratch: methods/sac.md
          - RLPD: methods/rlpd.md
          - Cal-QL: methods/calql.md
          - ROT: methods/rot.md
          - FISH: methods/fish.md
          - RL fine-tuning (SAC): methods/sac_finetune.md
          - RL fine-tuning (PPO): methods/ppo_finetune.md
          - DIPO: methods/dipo.md
          - ResFiT: methods/resfit.md
          - DSRL and DSRL-NA: methods/dsrl.md
      - Writing a method: writing-a-method.md
      - Sweeps, SLURM and resuming: sweeps.md
      - Results, tables and plots: results.md
      - Performance and devices: performance.md
      - Troubleshooting: troubleshooting.md
  - Reproducing the paper:
      - Studies: studies.md
      - The study protocol: protocol.md
  - API reference: reference.md
