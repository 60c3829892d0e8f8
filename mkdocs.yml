site_name: compact-agent
docs_dir: docs
nav:
  - Home: index.md
  - Scenarios: scenarios.md
  - Metrics: metrics.md
  - Data: data.md
  - Model: model.md
  - Training: training.md
  - Evaluation: evaluation.md
  - Ablation ladder: ladder.md
  - Benchmarks: benchmarks.md
  - Per-decision efficiency: efficiency.md
  - Suite benchmark: benchmarks_suite.md
  - torchrl loop: torchrl.md
  - stable-baselines3: sb3.md
  - Scaling on Ray: scaling.md
  - Reliability and security: reliability.md
  - Contracts: contracts.md
  - Findings: findings.md
# `make docs` builds with --strict: every warning below fails the build (a page left out of nav, a link to
# a missing page or anchor, a link mkdocs cannot check).
# Raw result files (JSON and their generated Markdown summaries) are data, not pages.
exclude_docs: |
  results/
validation:
  omitted_files: warn
  not_found: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
