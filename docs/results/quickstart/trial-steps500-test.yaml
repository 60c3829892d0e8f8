name: qs-trial
env: memdrive/OccludedCrossing-v1
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels:
  - - 8
    - 2
  - - 8
    - 2
  - - 24
    - 1
  lambda_kl: 0.1
  lambda_commit: 0.25
  horizon: 8
dataset:
  policy: expert
  episodes: 2000
  seed: 0
  workers: 2
  root: /work/sw/runs/v1/data
bc:
  steps: 500
  batch: 16
  lr: 0.001
  weight_decay: 0.01
  warmup: 50
  T: 40
  grad_clip: 1.0
  eval_every: 0
  eval_episodes: 0
  action_weight: 1.0
  change_weight: 3.0
  start_frac: 0.5
dagger:
  rounds: 1
  episodes: 30
  beta: 0.0
  beta_decay: 0.5
  steps: 150
  seed: 50000
ppo:
  frames: 0
eval:
  episodes: 100
  seed: 150000
  workers: 1
  batch: 32
  baselines:
  - rule-memoryless
seed: 0
checkpoint_every: 250
threads: 1
