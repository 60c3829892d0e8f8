# BC on expert rollouts, then PPO fine-tuning, on the unprotected-left-turn scenario.
# Sized for the goal of issue 4, BC in <= 30 CPU-minutes: a CPU-sized model (d_model 32, 1 layer, 5 s /
# 20-frame hierarchical memory with 74 tokens), ~0.75 CPU-s per BC step. Results: docs/training.md.
name: unprotected_left
env: memdrive/UnprotectedLeft-v0
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  levels: [[4, 4], [5, 2], [11, 1]]   # 5 s / 20 frames; 74 memory tokens (the default small config has 190)
dataset:
  policy: expert
  episodes: 300
  seed: 0
  workers: 2
bc:
  steps: 2000
  batch: 16
  lr: 1.0e-3
  weight_decay: 0.01
  warmup: 100
  lambda_kl: 0.1
  lambda_commit: 0.25
  T: 20
  H: 8
  grad_clip: 1.0
  eval_every: 500
  eval_episodes: 50
ppo:
  frames: 20480
  frames_per_batch: 1024
  epochs: 4
  minibatch: 256
  slice_len: 16
  clip: 0.2
  gamma: 0.99
  lmbda: 0.95
  entropy: 0.005
  critic_warmup_iters: 3
  kl_to_bc: 0.05
  lr: 3.0e-5
  critic_lr: 3.0e-4
eval:
  episodes: 500
  seed: 100000
  workers: 2
  baselines: [rule-history, rule-memoryless]
seed: 0
checkpoint_every: 250
threads: 1  # the second core runs the env workers; see recipes/quickstart.yaml
