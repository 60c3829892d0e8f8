# BC (+ DAgger) on expert rollouts, then PPO fine-tuning, on the dynamic-occlusion scenario.
# Sized for the goal of issue 4, BC in <= 30 CPU-minutes: a CPU-sized model (d_model 32, 1 layer) with a
# 10 s / 40-frame hierarchical memory (116 tokens): in OccludedCrossing the car seen on the approach is
# hidden for a median 5 s and up to 7 s before it reappears, so the 5 s memory of session 1 lost it.
# ~1.2 CPU-s per BC step; BC + DAgger ~31 CPU-minutes. Results and what each setting is for: docs/training.md.
# Measured: BC+DAgger 92.6% success (rule-history 99.4%); this recipe's PPO phase (on the -v0 reward) then
# LOWERS it to 70.4%, so use checkpoints/bc, or fine-tune it with occluded_crossing_ppo.yaml (the -v1 reward:
# +15.6 and +22.4 points on two training seeds; docs/training.md).
name: occluded_crossing
env: memdrive/OccludedCrossing-v0
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels: [[4, 4], [6, 2], [30, 1]]   # 10 s / 40 frames; 116 memory tokens
dataset:
  policy: expert
  episodes: 2000       # ~3 min to collect, 88 MB compressed; 300 episodes gave 45-50% (docs/training.md)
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
dagger:              # driven by the student alone (beta 0): it must see itself stuck at the line to be told to go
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
