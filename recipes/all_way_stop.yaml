# BC with optional DAgger on the all-way stop: the privileged expert relabels the states the student visits.
name: all_way_stop
env: memdrive/AllWayStop-v0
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
  warmup: 200
  T: 20
  H: 8
  eval_every: 1000
  eval_episodes: 50
dagger:
  rounds: 2
  episodes: 50
  beta: 0.5
  beta_decay: 0.5
  steps: 1000
  seed: 50000
ppo:
  frames: 0
eval:
  episodes: 500
  seed: 100000
  workers: 2
  baselines: [rule-history, rule-memoryless]
seed: 0
checkpoint_every: 500
