# BC on expert rollouts, then PPO fine-tuning, on the dynamic-occlusion scenario.
name: occluded_crossing
env: memdrive/OccludedCrossing-v0
variant: compact
dataset:
  policy: expert
  episodes: 400
  seed: 0
  workers: 2
bc:
  steps: 4000
  batch: 32
  lr: 5.0e-4
  weight_decay: 0.01
  warmup: 200
  lambda_kl: 0.1
  lambda_commit: 0.25
  T: 20
  H: 8
  grad_clip: 1.0
  eval_every: 1000
  eval_episodes: 50
ppo:
  frames: 40000
  frames_per_batch: 1024
  epochs: 4
  minibatch: 256
  slice_len: 16
  clip: 0.2
  gamma: 0.99
  lmbda: 0.95
  entropy: 0.005
  critic_warmup_iters: 5
  kl_to_bc: 0.05
  lr: 3.0e-5
  critic_lr: 3.0e-4
eval:
  episodes: 500
  seed: 100000
  workers: 2
  baselines: [rule-history, rule-memoryless]
seed: 0
checkpoint_every: 500
