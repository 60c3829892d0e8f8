# The README's `make quickstart`: the occluded_crossing recipe cut to minutes: 800 BC steps, one DAgger round, no
# PPO; `compact` and `short` train at once, one core each (under 10 minutes on 2 cores, docs/training.md). Its
# compact policy is below the full recipe's (96-98% success) but beats `short` and rule-memoryless, which
# forget the car that went behind the wall, by >= 15 points on 100 report episodes. The full recipes are the
# per-scenario ones.
name: quickstart
env: memdrive/OccludedCrossing-v1
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels: [[8, 2], [8, 2], [24, 1]]   # 10 s / 40 frames; 112 memory tokens
  lambda_kl: 0.1
  lambda_commit: 0.25
  horizon: 8
dataset:
  policy: expert
  episodes: 2000     # ~1.5 minutes on 2 workers
  seed: 0
  workers: 2
bc:
  steps: 800         # the full recipe: 1,100 (500 steps: 66% success on 100 test seeds, 800: 92%)
  batch: 16
  lr: 1.0e-3
  weight_decay: 0.01
  warmup: 50
  T: 40
  grad_clip: 1.0
  eval_every: 0
  eval_episodes: 0
  action_weight: 1.0
  change_weight: 3.0
  start_frac: 0.5
dagger:              # one round driven by the student alone: it is what gets the policy to leave the line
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
  seed: 300000       # the report range: no choice was made on it (the settings were chosen on test seeds)
  workers: 1
  batch: 32
  baselines: [rule-memoryless]
seed: 0
checkpoint_every: 250
# One torch thread per process: the two variants train at once on the two cores.
threads: 1
