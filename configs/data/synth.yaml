# The embedded synthetic NOCS world (default data). `rfmpose data synth` writes it; fitting
# generates it first if `root` has no world.json. Generator parameters: rfmpose.data.synth.
name: synth
root: ${oc.env:RFMPOSE_DATA,data_cache}/synth/default
num_points: 512          # CPU default; the protocol's 1024 for comparisons with papers
batch_size: 32
num_workers: 0
val_split: test          # shapes unseen in training
test_split: test         # what `rfmpose eval` scores; test_seen: new views of the training shapes (world.seen_test_scenes > 0)
cache_points: 2048       # points kept per crop in the crop cache
min_points: 50           # fewer points: instance skipped (and counted)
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
  rot_deg: 15.0          # rotation perturbation about the object origin (max angle)
  scale_range: [0.8, 1.2]  # per-axis box scaling in the object frame
  jitter_std: 0.002      # metres
  jitter_clip: 0.005
  shift_std: 0.0
  prob: 1.0
  truncate_prob: 0.0     # cut the cloud as an image border does (a fraction truncate_keep kept); 0: off
  truncate_keep: [0.4, 0.9]
world:
  train_scenes: 150
  test_scenes: 50
  seq_count: 2
  seq_frames: 120
  objects_per_scene: [4, 6]
  seed: 0
  frames_per_scene: 4
  test_frames_per_scene: 2
  train_shapes: 20       # shape instances per category (train and test are disjoint)
  test_shapes: 6
  distractors: [1, 2]
  color: false           # also write shaded NNNN_color.png files
  noise: true
  seen_test_scenes: 0    # scenes of a test_seen split: new scenes of the training shapes (0: none)
  families: classic      # shape families: classic (the default world), train, heldout, all, none (docs/data.md)
  meshes: null           # a folder of your own meshes, one subfolder per category (docs/data.md)
  mesh_units: m          # their unit: m, cm or mm
  mesh_splits: both      # the splits they join: both, train or test
  overwrite: false
