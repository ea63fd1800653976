# @package _global_
# A seconds-long smoke run: a tiny synthetic world, 5 steps, one validation batch, small K/H.
defaults:
  - override /data: synth_tiny
trainer:
  max_steps: -1
  max_epochs: 1
  limit_train_batches: 5
  limit_val_batches: 1
  val_check_interval: 1.0
  check_val_every_n_epoch: 1
  log_every_n_steps: 1
  enable_progress_bar: false
data:
  batch_size: 4
loss:
  repeats: 4
optim:
  warmup_steps: 2
sampling:
  num_candidates: 4
  steps: 3
