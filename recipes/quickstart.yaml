# The README's `make quickstart`: a small expert dataset, BC, one DAgger round, a short PPO phase, evaluation.
# Its training is sized for <= 10 minutes on 2 CPU cores (7 min 22 s measured in docs/training.md, before
# `make quickstart` also evaluated the shipped pretrained policies; --pretrained-episodes 0 skips those): a CPU-sized model with 6 s of
# history (24 frames) and a few minutes of training, far too little for good driving (it reaches about the
# memoryless rule's success). The full recipes are the per-scenario ones.
name: quickstart
env: memdrive/OccludedCrossing-v0
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 24                        # 6 s: long enough for most seen-then-hidden cars (docs/training.md)
  levels: [[2, 4], [4, 2], [18, 1]]  # 68 memory tokens
  ego_history: 4
  horizon: 8
dataset:
  policy: expert
  episodes: 60
  seed: 0
  workers: 2
bc:
  steps: 220
  batch: 16
  lr: 1.0e-3
  warmup: 20
  T: 24
  eval_every: 0
  eval_episodes: 0
  log_every: 10
  action_weight: 1.0
  change_weight: 3.0
  start_frac: 0.5
dagger:            # one round driven by the student alone: it is what gets the policy to leave the line
  rounds: 1
  beta: 0.0
  episodes: 12
  steps: 80
  seed: 50000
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
