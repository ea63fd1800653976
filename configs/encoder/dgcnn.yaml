# DGCNN-style: EdgeConv on 3-D neighbours, EdgeConv on feature neighbours, then 128 -> 1024 and a max-pool.
name: dgcnn
k: 16
edge_widths: [[64, 64], [64]]
widths: [1024]
input_scale: 10.0
