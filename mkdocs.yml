site_name: maic-jax
site_description: Multisensory active-inference torque control of a simulated Franka Panda in JAX/MJX
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  griffe_rst.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - Free energy: concepts/free-energy.md
      - Controller protocol: concepts/controllers.md
      - Plant and FCI: plant.md
      - Scenarios: concepts/scenarios.md
      - Metrics: concepts/metrics.md
  - Tutorials:
      - Run and plot: tutorials/run-and-plot.md
      - A new sense: tutorials/new-sense.md
      - Gain search, then learned precisions: tutorials/gain-search.md
      - Monte Carlo: tutorials/monte-carlo.md
      - Export and a 1 kHz loop: tutorials/export-and-loop.md
  - Reproduction: reproduction.md
  - Benchmarks: benchmarks.md
  - Performance: performance.md
  - Export and real-time loop: export.md
  - Running on a Franka: robot.md
  - Sweeps: sweeps.md
  - Learned precisions: learned_precisions.md
  - GP: gp.md
  - VAE: vae.md
  - MPAIF: mpaif.md
  - Architecture: architecture.md
  - API reference:
      - api/index.md
      - Free energy: api/free_energy.md
      - Types: api/types.md
      - Controllers:
          - Registry: api/controllers/index.md
          - AIC: api/controllers/aic.md
          - uAIC: api/controllers/uaic.md
          - Impedance: api/controllers/impedance.md
          - MAIC-GP: api/controllers/maic_gp.md
          - MAIC-VAE: api/controllers/maic_vae.md
          - MPC: api/controllers/mpc.md
          - MPAIF: api/controllers/mpaif.md
          - Validation: api/controllers/validation.md
          - Online precisions: api/controllers/online_precision.md
      - Plant: api/plant.md
      - Scenarios: api/scenarios.md
      - Rollout: api/rollout.md
      - Metrics: api/metrics.md
      - Sweep:
          - Package: api/sweep/index.md
          - Problem: api/sweep/problem.md
          - Batch: api/sweep/batch.md
          - Sharding: api/sweep/sharding.md
          - Tables: api/sweep/tables.md
          - Monte Carlo: api/sweep/monte_carlo.md
          - Chunked CSV: api/sweep/chunked_csv.md
          - Params files: api/sweep/params_files.md
          - Gradients: api/sweep/gradients.md
          - Learned precisions: api/sweep/learned_precisions.md
      - Export: api/export.md
      - Export loader: api/export_loader.md
      - Robot: api/robot.md
      - Senses:
          - GP: api/senses/gp.md
          - MVAE: api/senses/mvae.md
          - Camera: api/senses/camera.md
      - Reproduce:
          - Package: api/reproduce/index.md
          - Run: api/reproduce/run.md
          - Draws: api/reproduce/draws.md
          - Report: api/reproduce/report.md
          - Paper: api/reproduce/paper.md
          - Statistics: api/reproduce/statistics.md
          - Verdicts: api/reproduce/verdicts.md
      - Cache: api/cache.md
  - Changelog: changelog.md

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

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/griffe_rst.py:RstRoles
            docstring_style: google
            show_if_no_docstring: true
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 1
            merge_init_into_class: true
            docstring_options:
              returns_multiple_items: false
              warn_missing_types: false
