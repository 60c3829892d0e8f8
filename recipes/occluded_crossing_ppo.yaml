# PPO fine-tuning of the shipped BC+DAgger policy on OccludedCrossing, on the -v1 reward (no dataset needed).
# Starts from `pretrained:oc-compact-s0` (trained by occluded_crossing.yaml; change `init` to fine-tune
# another compact policy of the same model, e.g. pretrained:oc-compact-s1 or checkpoint:runs/NAME/checkpoints/bc).
# The -v1 reward prices a right-of-way violation (-2.5) above any time it saves, so PPO stops learning to go
# early, as it did on the -v0 reward. Model selection keeps the best iterate on validation seeds
# 200000-200099 (checkpoints/ppo-best); the final evaluation reports BC, the last iterate and ppo-best on
# seeds 100000-100499, paired. Results: docs/training.md ("PPO on the -v1 reward").
# From a BC policy whose memory loses the hidden car (e.g. pretrained:oc-l1x8-compact-s2), PPO repairs it only if
# its gradients reach the frames that showed the car: --set ppo.slice_len=128 --set ppo.lr=1e-4, with
# --set 'ppo.reward={late: -1.0}' --set ppo.privileged_critic=true (docs/training.md, "Session 17").
name: occluded_crossing_ppo
env: memdrive/OccludedCrossing-v1
variant: compact
init: pretrained:oc-compact-s0
model:               # must equal the init checkpoint's model (checked before any work)
  d_model: 32
  n_heads: 2
  n_layers: 1
  history: 40
  levels: [[4, 4], [6, 2], [30, 1]]
bc:
  steps: 0           # PPO only: the init weights are "BC alone" in the evaluation
  lambda_kl: 0.1
  lambda_commit: 0.25
  T: 40
  H: 8
dagger:
  rounds: 0
ppo:
  frames: 24576      # 24 iterations of 1,024 frames; ~6 CPU-minutes on one core with 8 env copies
  frames_per_batch: 1024
  envs: 8            # 8 env copies, one batched forward per step: a third of the CPU time of envs: 1 (docs/training.md)
  epochs: 4
  minibatch: 256
  slice_len: 16
  clip: 0.2
  gamma: 0.99
  lmbda: 0.95
  entropy: 0.005
  critic_warmup_iters: 3  # only the value head moves at first: the BC policy's critic is untrained
  kl_to_bc: 0.05
  lr: 3.0e-5
  critic_lr: 3.0e-4
  val_episodes: 100
  val_every: 4
  val_seed: 200000
eval:
  episodes: 500
  seed: 100000
  workers: 1
  batch: 32
  baselines: []
seed: 0
threads: 1
