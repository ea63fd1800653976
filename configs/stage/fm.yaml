# @package _global_
# Stage 1: conditional flow-matching pretraining (rfmpose.training.fm.FlowMatchingModule).
# The loss and optim sections are typed (rfmpose.training.settings: LossSettings,
# OptimSettings), where their defaults live; `rfmpose fit --cfg` prints them all.
# Validation uses sampling.num_candidates (K) and sampling.steps (H) with val.aggregator.
defaults:
  - /rfmpose_settings/loss@loss
  - /rfmpose_settings/optim@optim
stage:
  name: fm
  save_every_n_batches: 20  # also write checkpoints/last.ckpt every this many batches (0: off)
  resume: null              # a checkpoint (e.g. RUN/checkpoints/last.ckpt) to continue training from
model:
  velocity: {}              # keyword arguments of rfmpose.models.velocity.VelocityNet (its defaults: the paper's sizes)
  size_head:                # metric box size from the point feature (kind size_head); null: none
    name: mlp
val:
  aggregator: mean          # chordal mean of the K validation candidates
trainer:
  max_epochs: 25            # ~2,100 steps on the default synthetic world (~28 min on 2 CPU cores)
  check_val_every_n_epoch: 5
