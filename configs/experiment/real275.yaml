# @package _global_
# Stage 1 in the paper's REAL275 set-up: CAMERA+REAL275 data, PointNet++, 1024 points, batch 256,
# one GPU (add trainer=ddp for every GPU of the node). Stage 2: experiment=real275_ppo.
# "paper": the value the paper states. "ours": the paper is silent and this is our choice.
#   rfmpose fit stage=fm experiment=real275 data.root=/data/NOCS
defaults:
  - override /data: nocs      # paper (CAMERA + REAL275)
  - override /encoder: pointnet2  # paper (PointNet++, GenPose's backbone)
  - override /trainer: gpu
preset:
  name: real275
  stage: fm
data:
  num_points: 1024           # paper
  batch_size: 256            # paper
  num_workers: 8             # ours
encoder:
  chunk_size: null           # ours: whole batch at once on a GPU
trainer:
  max_epochs: 200            # ours (the paper gives no schedule)
sampling:
  num_candidates: 50         # paper (K)
  steps: 20                  # paper (H)
