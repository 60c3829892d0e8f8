site_name: compact-agent
docs_dir: docs
nav:
  - Home: index.md
  - Contracts: contracts.md
  - Scenarios: scenarios.md
  - Metrics: metrics.md
  - Data: data.md
  - Model: model.md
  - Training: training.md
  - Benchmarks: benchmarks.md
  - Suite benchmark: benchmarks_suite.md
  - Reliability: reliability.md
