# @package _global_
# Stage 2 in the paper's REAL275 set-up: the paper's PPO form (experiment=ppo_paper) on
# CAMERA+REAL275 with PointNet++ and 1024 points, from an experiment=real275 checkpoint.
#   rfmpose fit stage=ppo experiment=real275_ppo data.root=/data/NOCS init_from=RUN_FM/checkpoints/last.ckpt
defaults:
  - ppo_paper
  - override /data: nocs      # paper
  - override /encoder: pointnet2  # paper
  - override /trainer: gpu
preset:
  name: real275_ppo
  stage: ppo
data:
  num_points: 1024           # paper
  batch_size: 256            # paper
  num_workers: 8             # ours
encoder:
  chunk_size: null           # ours
sampling:
  num_candidates: 50         # paper (K)
  steps: 20                  # paper (H)
