# @package _global_
# The recipe of the bundled model (rfmpose/assets/MODEL_CARD.md) on the default synthetic
# world: the PCN encoder, 40 epochs (3,360 steps) with a cosine learning-rate decay, the
# detector-noise training and the trim filter of the defaults. About 90 minutes on 2 CPU cores
# (v3); v4 continues it for 24 epochs from 3e-4, and v5 adds a candidate scorer (docs/training.md).
#   rfmpose fit stage=fm experiment=bundled
#   rfmpose fit stage=fm experiment=bundled init_from=RUN/checkpoints/last.ckpt trainer.max_epochs=24 optim.lr=3e-4
#   rfmpose fit stage=scorer init_from=RUN2/checkpoints/last.ckpt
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
