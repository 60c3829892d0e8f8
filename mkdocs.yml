site_name: compact-agent
docs_dir: docs
nav:
  - Home: index.md
  - Contracts: contracts.md
  - Scenarios: scenarios.md
  - Metrics: metrics.md
  - Data: data.md
  - Model: model.md
  - torchrl loop: torchrl.md
  - Ablation ladder: ladder.md
  - Training: training.md
  - Benchmarks: benchmarks.md
  - Suite benchmark: benchmarks_suite.md
  - Reliability: reliability.md
  - Scaling on Ray: scaling.md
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
