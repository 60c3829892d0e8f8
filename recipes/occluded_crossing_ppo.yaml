# The PPO phase of occluded_crossing.yaml alone: fine-tunes a shipped BC + DAgger policy (no dataset needed).
# `init` defaults to pretrained:oc-l1x8-compact-s2, whose memory loses the hidden car (Go SR 48.4% on the test
# range); any compact policy of the same model works (`--set init=checkpoint:runs/NAME/checkpoints/bc`).
#   compact-agent train occluded_crossing_ppo --out runs/oc-ppo
# Its model:, ppo: and eval: blocks equal occluded_crossing.yaml's (tests/test_v1_recipes.py).
name: occluded_crossing_ppo
env: memdrive/OccludedCrossing-v1
variant: compact
init: pretrained:oc-l1x8-compact-s2
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels: [[8, 2], [8, 2], [24, 1]]   # 10 s / 40 frames; 112 memory tokens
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
threads: 1
