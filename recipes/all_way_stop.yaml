# BC with DAgger on the all-way stop: the privileged expert relabels the states the student visits.
# Same CPU-sized model as the other scenario recipes; no PPO phase (set ppo.frames to add one).
name: all_way_stop
env: memdrive/AllWayStop-v0
variant: compact
model:
  d_model: 32
  n_heads: 2
  n_layers: 1
  levels: [[4, 4], [5, 2], [11, 1]]   # 5 s / 20 frames; 74 memory tokens (the default small config has 190)
dataset:
  policy: expert
  episodes: 300
  seed: 0
  workers: 2
bc:
  steps: 2000
  batch: 16
  lr: 1.0e-3
  warmup: 100
  T: 20
  H: 8
  eval_every: 500
  eval_episodes: 50
dagger:
  rounds: 2
  episodes: 50
  beta: 0.5
  beta_decay: 0.5
  steps: 500
  seed: 50000
ppo:
  frames: 0
eval:
  episodes: 500
  seed: 100000
  workers: 2
  baselines: [rule-history, rule-memoryless]
seed: 0
checkpoint_every: 250
threads: 2  # BC/DAgger updates on both cores (x1.3 idle); eval workers run one torch thread each. Use 1 on a busy machine (spin-wait)
