# Omni6DPose: SOPE (simulated) for training, ROPE (real) for testing. Needs `pip install OpenEXR`.
name: omni6dpose
root: ${oc.env:RFMPOSE_OMNI6DPOSE,data/Omni6DPose}
num_points: 1024
batch_size: 32
num_workers: 2
train_split: SOPE
val_split: ROPE
test_split: ROPE
obj_meta: null           # null = root/Meta/obj_meta.json (symmetry labels)
cache_dir: null
cache_points: 2048
min_points: 50
seed: 0
augment:
  enabled: true
  rot_deg: 15.0
  scale_range: [0.8, 1.2]
  jitter_std: 0.002
  jitter_clip: 0.005
  shift_std: 0.0
  prob: 1.0
