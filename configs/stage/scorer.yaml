# @package _global_
# Candidate-scorer fitting on a frozen model (rfmpose.training.scorer.ScorerModule).
#   rfmpose fit stage=scorer init_from=outputs/fit/<run>/checkpoints/last.ckpt
# The scorer section is typed (rfmpose.training.settings.ScorerSettings, where every default
# lives and is documented; docs/training.md lists them). One step: the frozen flow draws
# scorer.train_candidates candidates for each of data.batch_size objects, the scorer learns
# their order. Validation and inference then rank by it (ranker=auto).
defaults:
  - /rfmpose_settings/scorer@scorer
stage:
  name: scorer
  save_every_n_batches: 50   # also write checkpoints/last.ckpt every this many batches (0: off)
  resume: null               # a scorer checkpoint (RUN/checkpoints/last.ckpt) to continue from
scorer:
  steps: null                # H of the candidates; null: the H of inference (sampling.steps)
trainer:
  max_epochs: 14             # 1,176 steps on the default world (~30 min on 2 CPU cores)
  check_val_every_n_epoch: 2
