# v1: BC + DAgger on the all-way stop (docs/training.md): collect 2,000 expert episodes -> BC -> 2 DAgger
# rounds -> 500-episode evaluation on the report seeds (docs/contracts.md). No PPO phase: no PPO setting
# has helped on this scenario (docs/findings.md). The ego must remember who had stopped before it: it waits several
# seconds while earlier arrivals cross, so the memory keeps 10 s / 40 frames, the newest 16 at 2 tokens each (112
# tokens: the layout of occluded_crossing, +2.5 [+0.5, +5.0] points over [[4,4],[6,2],[30,1]] on 200 test seeds).
#   compact-agent train all_way_stop --out runs/aws
name: all_way_stop
env: memdrive/AllWayStop-v1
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
dagger:              # driven by the student alone (beta 0): it must see itself wait at the line to be told to go
  rounds: 2
  episodes: 50
  beta: 0.0
  beta_decay: 0.5
  steps: 200
  seed: 50000
ppo:
  frames: 0
eval:
  episodes: 500
  seed: 300000         # the report range: no choice was made on it
  workers: 1
  batch: 32
  baselines: [rule-history, rule-memoryless]
seed: 0
checkpoint_every: 250
threads: 1
