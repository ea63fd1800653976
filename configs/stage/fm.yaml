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
  velocity:                 # rfmpose.models.velocity.VelocityNet (the paper's sizes)
    time_embed_dim: 128     # Gaussian Fourier features of t
    time_scale: 16.0        # std of the Fourier frequencies
    pose_embed_dim: 256     # pose MLP 9 -> 256 -> 256
    hidden_dim: 256         # hidden width of each head (r1, r2, tau)
    activation: relu
  size_head:                # metric box size from the point feature (kind size_head); null: none
    name: mlp
    hidden_dim: 256
    prior_size: 0.15        # metres, the output before training
val:
  ranker: none              # all K validation candidates: the curve measures the flow itself
  aggregator: mean          # chordal mean of the K validation candidates
trainer:
  max_epochs: 25            # ~2,100 steps on the default synthetic world (~28 min on 2 CPU cores)
  check_val_every_n_epoch: 5
