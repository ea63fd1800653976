# Deeper PointNet with LayerNorm, PCN's two-stage form: 3 -> 64 -> 128, concat the max-pool, -> 256 -> 1024.
name: pcn
first: [64, 128]
second: [256, 1024]
input_scale: 10.0
