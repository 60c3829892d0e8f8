# The README's `make quickstart`: a small expert dataset, BC, a short PPO phase, evaluation.
# Sized for <= 10 minutes on 2 CPU cores (measured in docs/training.md); far too small for good driving.
name: quickstart
env: memdrive/OccludedCrossing-v0
variant: compact
dataset:
  policy: expert
  episodes: 16
  seed: 0
  workers: 2
bc:
  steps: 300
  batch: 16
  lr: 1.0e-3
  warmup: 20
  T: 20
  H: 8
  eval_every: 0
  eval_episodes: 0
ppo:
  frames: 512
  frames_per_batch: 256
  epochs: 2
  minibatch: 64
  slice_len: 16
  critic_warmup_iters: 1
  kl_to_bc: 0.1
  lr: 5.0e-5
eval:
  episodes: 20
  seed: 100000
  workers: 2
  baselines: [rule-memoryless]
seed: 0
checkpoint_every: 100
