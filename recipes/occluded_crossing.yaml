# v1: the whole pipeline on the dynamic-occlusion scenario, with the best settings found (docs/training.md):
# collect 2,000 expert episodes -> BC -> 2 DAgger rounds -> PPO on the -v1 reward with validation selection ->
# 500-episode evaluation on the report seeds (docs/contracts.md, "Seed ranges").
#   compact-agent train occluded_crossing --out runs/oc          (about 1 CPU-hour on one core)
# The memory: 8 frames kept at half resolution, 8 more at half, then 24 compressed to one token group each
# (10 s / 40 frames, 112 tokens): the car seen on the approach is hidden for up to 7 s before it reappears.
# PPO repairs a BC memory that lost the hidden car only if its gradients reach the frames that showed it:
# update slices of the whole 128-step segment per env copy, actor lr 1e-4, the Go SR deadline priced
# (`late`), and a critic that also reads the privileged right-of-way flag (the actor never does).
name: occluded_crossing
env: memdrive/OccludedCrossing-v1
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels: [[8, 2], [8, 2], [24, 1]]   # 10 s / 40 frames; 112 memory tokens
  lambda_kl: 0.1        # the paper's loss: L_traj + lambda_kl KL(q || p) + lambda_commit L_commit
  lambda_commit: 0.25
  horizon: 8            # future steps the trajectory head predicts (8 = 2 s)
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
  T: 40
  grad_clip: 1.0
  eval_every: 0
  eval_episodes: 0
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
  frames: 49152        # 48 iterations of 1,024 frames
  frames_per_batch: 1024
  envs: 8              # 8 env copies, one batched forward per step
  epochs: 4
  minibatch: 256
  slice_len: 128       # the whole segment of each env copy: gradients reach the frames that showed the car
  clip: 0.2
  gamma: 0.99
  lmbda: 0.95
  entropy: 0.005
  critic_warmup_iters: 3
  kl_to_bc: 0.05
  temperature: 0.5
  lr: 1.0e-4
  critic_lr: 3.0e-4
  reward: {late: -1.0}
  privileged_critic: true
  # Selection: BC and every 8th iterate on 200 validation episodes (a candidate's score is then within
  # about +-2.5 points; fewer, larger validations pick fewer noise winners than many small ones).
  val_episodes: 200
  val_every: 8
  val_seed: 200000
  val_metric: success_go
eval:
  episodes: 500
  seed: 300000         # the report range: no choice was made on it
  workers: 1
  batch: 32
  baselines: [rule-history, rule-memoryless]
seed: 0
checkpoint_every: 250
threads: 1
