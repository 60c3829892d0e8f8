# v1: the whole pipeline on the unprotected left turn (docs/training.md): collect 2,000 episodes of the
# rule-history policy -> BC -> 2 DAgger rounds labelled by rule-history -> PPO on training envs where three of
# four oncoming cars keep their speed -> 500-episode evaluation on the report seeds (docs/contracts.md).
#   compact-agent train unprotected_left --out runs/ul
# Taught by the privileged expert, the student copies departures timed on what it cannot see (an oncoming car
# that will yield); rule-history sees only what the student sees, so its labels can be learned. PPO samples at
# temperature 1 and meets the case BC gets wrong (a car that keeps its speed) four times as often; its update
# slices span each env copy's whole 128-step segment, as in occluded_crossing, so the gradient reaches the frames
# that showed that car (docs/findings.md: the first recipe's 16-step slices left seed 1 at 92.2%).
name: unprotected_left
env: memdrive/UnprotectedLeft-v1
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels: [[4, 4], [6, 2], [30, 1]]   # 10 s / 40 frames; 116 memory tokens
  lambda_kl: 0.1        # the paper's loss: L_traj + lambda_kl KL(q || p) + lambda_commit L_commit
  lambda_commit: 0.25
  horizon: 8            # future steps the trajectory head predicts (8 = 2 s)
dataset:
  policy: rule-history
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
  teacher: rule-history
ppo:
  frames: 49152        # 48 iterations of 1,024 frames
  frames_per_batch: 1024
  envs: 8
  epochs: 4
  minibatch: 256
  slice_len: 128       # the whole segment of each env copy: gradients reach the frames that showed the car
  clip: 0.2
  gamma: 0.99
  lmbda: 0.95
  entropy: 0.0
  critic_warmup_iters: 3
  kl_to_bc: 0.1
  temperature: 1.0
  lr: 1.0e-4
  critic_lr: 3.0e-4
  reward: {wait: 0.0}
  privileged_critic: true
  env_kwargs: {yield_prob: 0.25}   # training envs only; validation and evaluation keep the scenario's own
  val_episodes: 200
  val_every: 8
  val_seed: 200000
eval:
  episodes: 500
  seed: 300000         # the report range: no choice was made on it
  workers: 1
  batch: 32
  baselines: [rule-history, rule-memoryless]
seed: 0
checkpoint_every: 250
threads: 1
