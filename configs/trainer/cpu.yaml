# Single process on the CPU.
accelerator: cpu
devices: 1
precision: 32-true
max_epochs: 10
max_steps: -1
gradient_clip_val: null     # FM clips in the module (so PPO's manual optimisation can too)
log_every_n_steps: 10
val_check_interval: 1.0
check_val_every_n_epoch: 1
limit_train_batches: null
limit_val_batches: null
num_sanity_val_steps: 0
enable_progress_bar: true
deterministic: false
