# BC (+ DAgger) on expert rollouts, then PPO fine-tuning, on the unprotected-left-turn scenario.
# The OccludedCrossing recipe's model and training settings (d_model 32, 1 layer, 10 s / 40-frame memory of
# 116 tokens; 2,000 expert episodes; DAgger driven by the student alone), so that the ablation ladder trains
# every scenario the same way. The session-2 recipe (300 episodes, DAgger beta 0.5) reached 46-54% success.
# Results and what each setting is for: docs/training.md and docs/ladder.md.
name: unprotected_left
env: memdrive/UnprotectedLeft-v0
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels: [[4, 4], [6, 2], [30, 1]]   # 10 s / 40 frames; 116 memory tokens
dataset:
  policy: expert
  episodes: 2000
  seed: 0
  workers: 2
bc:
  steps: 1100
  batch: 16
  lr: 1.0e-3
  weight_decay: 0.01
  warmup: 100
  lambda_kl: 0.1
  lambda_commit: 0.25
  T: 40
  H: 8
  grad_clip: 1.0
  eval_every: 0
  eval_episodes: 0    # the final evaluation compares BC alone and BC+PPO on 500 held-out seeds
  action_weight: 1.0   # + CE of the executed action token
  change_weight: 3.0   # key frames (the expert changes its action) weigh 4x: counters the copycat shortcut
  start_frac: 0.5      # half the slices start at an episode start (all their steps have exact memory)
dagger:              # driven by the student alone (beta 0), as on OccludedCrossing
  rounds: 2
  episodes: 50
  beta: 0.0
  beta_decay: 0.5
  steps: 200
  seed: 50000
ppo:
  frames: 8192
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
threads: 2  # BC/DAgger updates on both cores (x1.3 idle); eval workers run one torch thread each. Use 1 on a busy machine (spin-wait)
