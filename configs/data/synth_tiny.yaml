# A seconds-to-generate synthetic world for tests and smoke runs.
name: synth
root: ${oc.env:RFMPOSE_DATA,data_cache}/synth/tiny
num_points: 256
batch_size: 8
num_workers: 0
val_split: test
cache_points: 1024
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
world:
  train_scenes: 3
  test_scenes: 2
  seq_count: 1
  seq_frames: 6
  objects_per_scene: [3, 4]
  seed: 0
  frames_per_scene: 2
  test_frames_per_scene: 2
  train_shapes: 2
  test_shapes: 1
  distractors: [1, 1]
  color: false
  noise: true
  overwrite: false
