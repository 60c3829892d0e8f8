# The README's `make quickstart`: a small expert dataset, BC, a short PPO phase, evaluation.
# Sized for <= 10 minutes on 2 CPU cores (measured in docs/training.md): a CPU-sized model with 2 s of
# history (8 frames), far too little training for good driving. The full recipes are the per-scenario ones.
name: quickstart
env: memdrive/OccludedCrossing-v0
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 8
  levels: [[2, 16], [2, 4], [4, 1]]
  ego_history: 4
dataset:
  policy: expert
  episodes: 24
  seed: 0
  workers: 2
bc:
  steps: 300
  batch: 16
  lr: 1.0e-3
  warmup: 20
  T: 8
  H: 8
  eval_every: 0
  eval_episodes: 0
  log_every: 10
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
# One torch thread: the other core runs the collection/evaluation workers, and on a busy machine two
# threads per process spin-wait (measured: ~6x the CPU time per BC step under load).
threads: 1
