# @package _global_
# Stage 1: conditional flow-matching pretraining (rfmpose.training.fm.FlowMatchingModule).
# Validation uses sampling.num_candidates (K) and sampling.steps (H) with val.aggregator.
stage:
  name: fm
  save_every_n_batches: 20  # also write checkpoints/last.ckpt every this many batches (0: off)
  resume: null             # a checkpoint (e.g. RUN/checkpoints/last.ckpt) to continue training from
model:
  velocity:                # rfmpose.models.velocity.VelocityNet
    time_embed_dim: 128    # Gaussian Fourier features of t
    time_scale: 16.0       # std of the Fourier frequencies
    pose_embed_dim: 256    # pose MLP 9 -> 256 -> 256
    hidden_dim: 256        # hidden width of each head (r1, r2, tau)
    activation: relu
  size_head:               # metric box size from the point feature (kind size_head); null: none
    name: mlp
    hidden_dim: 256
    prior_size: 0.15       # metres, the output before training
loss:
  repeats: 20              # (t, x0) draws per encoded object (GenPose's repeat_num)
  time_sampling: uniform   # or logit_normal
  logit_normal_mean: 0.0
  logit_normal_std: 1.0
  size_weight: 1.0         # weight of the size head's L1 log-size loss next to the CFM loss
optim:
  optimizer: adam          # or adamw
  lr: 1.0e-3
  weight_decay: 0.0
  betas: [0.9, 0.999]
  warmup_steps: 100        # linear warm-up
  schedule: exponential    # exponential | cosine | constant
  decay_rate: 0.5          # exponential: lr x decay_rate every decay_steps
  decay_steps: 10000
  min_lr_ratio: 0.01       # floor of the multiplier (end of the cosine)
  total_steps: null        # cosine length; null = the trainer's estimate
  clip_grad_norm: 1.0      # clipped in the module (trainer.gradient_clip_val stays null)
  ema_decay: 0.999         # EMA of the weights: validation, estimate and checkpoints use it
  ema_warmup: true         # decay min(ema_decay, (1+n)/(10+n)) at update n
val:
  aggregator: mean         # chordal mean of the K validation candidates
trainer:
  max_epochs: 25           # ~2,100 steps on the default synthetic world (~35 min on 2 CPU cores)
  check_val_every_n_epoch: 5
