# CAMERA25 + REAL275 in the SPD-processed layout (see docs/data.md), from your own copy.
name: nocs
root: ${oc.env:RFMPOSE_NOCS,data/NOCS}
num_points: 1024
batch_size: 32
num_workers: 2
train_splits: [CAMERA/train, Real/train]
val_split: Real/test
test_split: Real/test
detections: null         # folder of Mask R-CNN results_*.pkl for the test split; null = GT masks
mug_meta: null           # null = root/obj_models/mug_meta.pkl when present
cache_dir: null          # null = root/cache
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
