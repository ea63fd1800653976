# BOP-layout data (docs/data.md, "BOP layout"): ROOT/SPLIT/SCENE/{scene_camera.json, scene_gt.json,
# depth/, mask_visib/} and ROOT/models/models_info.json; only the objects of `objects` are read.
name: bop
root: ${oc.env:RFMPOSE_BOP,data/bop}
objects: null            # obj_id -> category: {1: mug, 5: bowl}, {1: {category: mug, R: [[1,0,0],[0,0,1],[0,-1,0]]}}, or a JSON/YAML file
models: null             # models_info.json; null = root/models/models_info.json
num_points: 1024
batch_size: 32
num_workers: 2
train_split: train_pbr
val_split: test
test_split: test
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
