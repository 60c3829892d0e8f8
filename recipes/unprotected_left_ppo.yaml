# PPO fine-tuning of the shipped rule-history-taught policy on UnprotectedLeft, on the -v1 reward (no dataset
# needed). Starts from `pretrained:ul-rh-compact-s0` (change `init` and `seed` for another compact policy of the
# same model, e.g. pretrained:ul-rh-compact-s1 with seed 1). BC fails where the first oncoming car keeps its
# speed (80-82% success there, ~100% where it yields), so PPO trains on envs where three of four oncoming cars
# keep theirs (`env_kwargs`); validation and evaluation keep the default half. No wait charge (the policy must
# wait for yielders to stop), no entropy bonus, rollouts at temperature 0.5. Session 8 measured 94.2% and 93.8%
# from the two shipped seeds (BC 91.2, 90.0; pretrained:ul-rh-compact-ppo-s0/-s1); at temperature 1 seed 0 reached
# 97.6%. Results: docs/training.md ("Session 8").
name: unprotected_left_ppo
env: memdrive/UnprotectedLeft-v1
variant: compact
init: pretrained:ul-rh-compact-s0
model:               # must equal the init checkpoint's model (checked before any work)
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels: [[4, 4], [6, 2], [30, 1]]
bc:
  steps: 0           # PPO only: the init weights are "BC alone" in the evaluation
  lambda_kl: 0.1
  lambda_commit: 0.25
  T: 40
  H: 8
dagger:
  rounds: 0
ppo:
  frames: 32768      # 16 iterations of 2,048 frames
  frames_per_batch: 2048
  envs: 8
  epochs: 4
  minibatch: 256
  slice_len: 16
  clip: 0.2
  gamma: 0.99
  lmbda: 0.95
  entropy: 0.0
  critic_warmup_iters: 3
  kl_to_bc: 0.1
  temperature: 0.5
  lr: 3.0e-5
  critic_lr: 3.0e-4
  val_episodes: 100
  val_every: 2
  val_seed: 200000
  reward: {wait: 0.0}
  env_kwargs: {yield_prob: 0.25}
eval:
  episodes: 500
  seed: 100000
  workers: 1
  batch: 32
  baselines: []
seed: 0
threads: 1
