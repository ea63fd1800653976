# @package _global_
# The paper's REAL275 setting: CAMERA+REAL275 data, PointNet++ encoder, 1024 points, batch 256,
# one GPU (add trainer=ddp for every GPU of the node).
defaults:
  - override /data: nocs
  - override /encoder: pointnet2
  - override /trainer: gpu
data:
  num_points: 1024
  batch_size: 256
  num_workers: 8
encoder:
  chunk_size: null         # whole batch at once on a GPU
trainer:
  max_epochs: 200
sampling:
  num_candidates: 50
  steps: 20
