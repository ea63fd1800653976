# Primary config of every rfmpose task. Each group below has one file per option, named after
# the registered component it selects (configs/<group>/<name>.yaml).
defaults:
  - rfmpose_settings/sampling@sampling  # the typed sampling section (rfmpose.inference.settings)
  - _self_             # first, so that groups (stage, debug, experiment) override these keys
  - data: synth
  - encoder: pointnet
  - pose: rot6d
  - integrator: euler
  - ranker: auto
  - aggregator: mode
  - cloud_filter: trim
  - trainer: cpu
  - stage: fm
  - debug: null
  - experiment: null

# Filled in by the CLI: the subcommand being run.
task: fit
seed: 0
# torch intra-op threads for this run (null: torch's default, the number of cores).
torch_threads: null
# Run folder; null = <output_root>/<task>/<timestamp>, made by the CLI.
run_dir: null
output_root: outputs
# A checkpoint to evaluate, track or predict with; baseline:centroid names the trivial baseline.
ckpt: null
# A checkpoint that initialises the PPO stage (stage=ppo, a stage-1 one), scorer fitting (stage=scorer)
# or continued stage-1 training (stage=fm).
init_from: null

# Inference settings shared by validation, eval, predict, track and export: with the ranker,
# aggregator and cloud_filter groups, backend and precision, they make one
# rfmpose.inference.settings.InferenceSettings, where every default lives and is documented
# (`rfmpose eval --cfg` prints them):
#   sampling.num_candidates  K                  sampling.steps  H
#   sampling.keep_ratio      ρ of the ranker    sampling.refine.passes / .start / .steps
#   (refinement passes: the flow restarted from its estimate, docs/concepts.md; refine=null: off)

# How eval, predict and track run the networks (docs/deployment.md): fused (the default: the
# reference's poses, faster) | torch (the reference) | compiled (fused through torch.compile) |
# onnx (onnxruntime, CPU).
backend: fused
precision: fp32        # fp32 | bf16 | fp16: the torch backends' networks under autocast (GPUs)

# rfmpose track: sequence folder and tracking settings.
track:
  seq: null
  init: auto           # auto: gt_noise with label files, detect without | gt_noise (CAPTRA) | detect (full estimate)
  intrinsics: null     # fx,fy,cx,cy or a file (--intrinsics); null: the folder's intrinsics.json/.txt, else REAL275's
  start_time: 0.9      # t0 of the warm-started flow
  num_candidates: 10   # K of a tracked frame
  steps: null          # H' of a tracked frame; null: round((1 - start_time) * sampling.steps)
  num_points: null     # points of a tracked instance (a random subset of data.num_points); null: all
  turns: 3             # of a tracked mug's K candidates, this many start from its pose turned about its axis
  motion: icp          # how a tracked pose is carried to the next frame: centroid (rotation kept) | icp (its cloud's ICP motion)
  smoothing: 0.3       # weight of a tracked frame's estimate against the carried pose, (0, 1]; 1: the estimate
  min_points: 50       # fewer valid points: the instance counts as absent (keeps its last pose)
  min_pixels: 50       # mask pixels of a tracked instance (CAPTRA)
  rot_noise_deg: 5.0   # gt_noise: |N(0,1)| * this about a random axis
  trans_noise_cm: 3.0  # gt_noise: N(0,1) * this in a random direction
  reinit_confidence: 0.3   # init=detect, calibrated model: detect afresh below this confidence (null: never)
  workers: 0           # processes reading the next frames while the networks run (0: none)
  device: cpu

# rfmpose predict: filled from its --flags.
predict:
  ckpt: null
  input: null
  category: null
  depth: null
  mask: null
  intrinsics: null
  output: null

# rfmpose eval: which split, where, and which tables.
eval:
  split: test        # test | val
  device: cpu
  max_batches: null
  map: true          # NOCS-style mAP
  strict: false      # < instead of <= (Omni6DPose's convention)
  size: model        # model | train_mean (each category's mean training size: the size baseline)
  save_candidates: false  # also write candidates.npz: the K candidates of each instance (rfmpose view)
  iou: catre         # catre | nocs: the 3D IoU of the mAP (catre: the corrected form; nocs: the NOCS/SPD/GenPose code's)
  nocs_results: false  # also write nocs_results/results_<scene>_<frame>.pkl, NOCS-format result files (needs sizes)

# rfmpose calibrate: fit a checkpoint's per-estimate confidence (docs/evaluation.md, "Confidence").
calibrate:
  split: test        # test | val: the split of data.root it is fitted on (a world of other shapes than the test's)
  also: []           # more data roots whose split is pooled with data.root's (e.g. a world of unseen styles)
  output: null       # the calibrated checkpoint; null: RUN/calibrated.ckpt
  l2: 0.01           # penalty on the logistic weights
  device: cpu
