site_name: rl_cli
site_description: Hydra-configured DDPG, TD3, SAC and TD7 experiments on gymnasium/MuJoCo
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [benchmarks/mujoco/results]
      check_paths: true
validation:
  nav:
    omitted_files: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Configuration: configuration.md
  - The algorithms: algorithms.md
  - Outputs: outputs.md
  - Sweeps and clusters: sweeps.md
  - Trackers: trackers.md
  - Evaluate and export: evaluate-export.md
  - Reports over seeds: reports.md
  - Resume and failures: resume-failures.md
  - Performance: performance.md
  - The MuJoCo benchmark: benchmark.md
  - Contributing:
      - Architecture: contributing/architecture.md
      - Adding an algorithm: contributing/adding-an-algorithm.md
      - Reproducibility: contributing/reproducibility.md
      - Testing: contributing/testing.md
