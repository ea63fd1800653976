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
# Detector and sensor model (rfmpose.data.noise, docs/data.md): masks that bleed, flying pixels,
# holes, quantisation. Strength 0 (or name none): the exact masks. Effect options: +data.train_mask_noise.dilation=0.1
train_mask_noise:
  name: detector
  strength: 1.0          # training: on by default
  prob: 0.75             # share of the objects corrupted (the rest keep exact masks)
mask_noise:
  name: detector
  strength: 0.0          # validation / eval: exact masks unless asked (rfmpose eval data.mask_noise.strength=1)
augment:
  enabled: true
  rot_deg: 15.0
  scale_range: [0.8, 1.2]
  jitter_std: 0.002
  jitter_clip: 0.005
  shift_std: 0.0
  prob: 1.0
