# @package _global_
# The recipe of the bundled model (v3, rfmpose/assets/MODEL_CARD.md) on the default synthetic
# world: the PCN encoder, 40 epochs (3,360 steps) with a cosine learning-rate decay, the
# detector-noise training and the trim filter of the defaults. About 90 minutes on 2 CPU cores.
#   rfmpose fit stage=fm experiment=bundled
defaults:
  - override /encoder: pcn
preset:
  name: bundled
  stage: fm
optim:
  schedule: cosine           # to min_lr_ratio x lr at the last step
trainer:
  max_epochs: 40
  check_val_every_n_epoch: 5
