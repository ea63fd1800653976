name: mini_pointnet
width: 64
feature_dim: 128
