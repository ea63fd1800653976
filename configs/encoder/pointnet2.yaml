# PointNet++ MSG, GenPose's "light" setting (1.02 M parameters), pure torch: the paper's encoder.
name: pointnet2
num_centres: [512, 256, 128, null]          # null: group-all last level
radii: [[0.02, 0.04], [0.04, 0.08], [0.08, 0.16], null]
nsamples: [[16, 32], [16, 32], [16, 32], null]
mlps:
  - [[16, 16, 32], [32, 32, 64]]
  - [[64, 64, 128], [64, 96, 128]]
  - [[128, 196, 256], [128, 196, 256]]
  - [[256, 256, 512], [256, 384, 512]]
normalize_xyz: true      # neighbour offsets divided by the ball radius
chunk_size: 8            # clouds encoded at a time (same result; faster on CPU). null = all
