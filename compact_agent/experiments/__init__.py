"""Experiment runners that train and compare many policies: the ablation ladder, behavioural suites, SB3
baselines and the reward probe (`compact-agent bench ladder|suite|reward`, `compact-agent train-sb3`)."""
