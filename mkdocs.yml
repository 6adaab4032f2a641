# The documentation site: `mkdocs build --strict` (the `docs` extra), served locally with `mkdocs serve`.
site_name: kcpmpc
site_description: Safe robot navigation with Koopman models, conformal prediction and model predictive control
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  *.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks.py
plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_pages.py
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      execute: false
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_submodules: false
            members_order: source
            show_if_no_docstring: false
            heading_level: 2
validation:
  links:
    not_found: warn
    anchors: warn
markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Your own robot and recorded data: guide/robots.md
      - IR-SIM: guide/irsim.md
      - PyBullet and other plants: guide/physics.md
      - Sensing: guide/sensing.md
      - Other agents: guide/prediction.md
      - Calibration and guarantees: guide/calibration.md
      - Solvers, timing and failures: guide/safety.md
      - Cluster sweeps: cluster.md
      - The command line: guide/cli.md
      - Untrusted files: guide/files.md
  - File formats:
      - Scenario files: scenario-format.md
      - Model files: model-format.md
  - Design:
      - Architecture: architecture.md
      - How it works: how-it-works.md
      - Modules: reference/modules.md
  - Results:
      - results/index.md
      - QP back-ends and the NLP: results/timing.md
      - Many obstacles: results/scale.md
      - Lifts: results/lifts.md
      - Confidence: results/confidence.md
      - Reference generator against soft-only: results/rg_vs_soft.md
      - CBF-QP: results/cbf.md
      - Coverage: results/coverage.md
      - Horizon-wise scores: results/horizon.md
      - Dense worlds: results/dense.md
      - Noisy cars: results/noisy_cars.md
      - IR-SIM peers: results/irsim.md
      - Perception: results/perception.md
      - Maps: results/maps.md
      - Prediction: results/prediction.md
      - PyBullet: results/physics.md
      - Hostile files and fuzzing: results/files.md
      - Processes: results/jobs.md
      - Calibration under a shift: results/shift.md
      - Cold start: results/coldstart.md
      - Plugin robots: results/plugin_robots.md
      - Reference generators: results/reference.md
  - Notebooks:
      - notebooks.md
      - notebooks/01_learning_the_lift.ipynb
      - notebooks/02_conformal_calibration.ipynb
      - notebooks/03_safe_navigation.ipynb
      - notebooks/04_timing.ipynb
      - notebooks/05_your_own_robot.ipynb
      - notebooks/06_from_scan_to_action.ipynb
  - API reference:
      - reference/api/core.md
      - reference/api/world.md
      - reference/api/perception.md
      - reference/api/loop.md
      - reference/api/models.md
      - reference/api/safety.md
      - reference/api/prediction.md
      - reference/api/planning.md
      - reference/api/control.md
      - reference/api/pipeline.md
      - reference/api/integrations.md
      - reference/api/app.md
  - Development: development.md
  - Changelog: changelog.md
