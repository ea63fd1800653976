# Plain PointNet, 3 -> 64 -> 128 -> 1024 with a max-pool: the CPU default (~5 ms per object).
name: pointnet
widths: [64, 128, 1024]
input_scale: 10.0        # centred coordinates x 10 (decimetres), so inputs are O(1)
