# DDP simulated on the CPU: two processes talking over gloo. Tests distributed code paths on a
# machine without GPUs.
defaults:
  - cpu
  - _self_
accelerator: cpu
devices: 2
strategy: ddp
