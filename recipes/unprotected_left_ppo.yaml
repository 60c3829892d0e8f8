# The PPO phase of unprotected_left.yaml alone: fine-tunes a shipped BC + DAgger policy taught by rule-history
# (no dataset needed); `--set init=pretrained:ul-rh-compact-s1 --set seed=1` for the other shipped seed.
#   compact-agent train unprotected_left_ppo --out runs/ul-ppo
# Its model:, ppo: and eval: blocks equal unprotected_left.yaml's (tests/test_v1_recipes.py).
name: unprotected_left_ppo
env: memdrive/UnprotectedLeft-v1
variant: compact
init: pretrained:ul-rh-compact-s0
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels: [[4, 4], [6, 2], [30, 1]]   # 10 s / 40 frames; 116 memory tokens
  lambda_kl: 0.1        # the paper's loss: L_traj + lambda_kl KL(q || p) + lambda_commit L_commit
  lambda_commit: 0.25
  horizon: 8            # future steps the trajectory head predicts (8 = 2 s)
bc:
  steps: 0           # PPO only: the init weights are "BC alone" in the evaluation
dagger:
  rounds: 0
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
threads: 1
