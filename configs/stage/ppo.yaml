# @package _global_
# Stage 2: PPO refinement of a stage-1 checkpoint (rfmpose.training.ppo.PPOModule).
#   rfmpose fit stage=ppo init_from=outputs/fit/<run>/checkpoints/last.ckpt
# The ppo section is typed (rfmpose.training.settings.PPOSettings, where every default lives and
# is documented; docs/training.md lists them); `rfmpose fit stage=ppo --cfg` prints them all.
# One training step is one PPO update on a batch of data.batch_size objects.
defaults:
  - /rfmpose_settings/ppo@ppo
data:
  batch_size: 256            # objects per update
stage:
  name: ppo
  save_every_n_batches: 5    # also write checkpoints/last.ckpt every this many batches (0: off)
  resume: null               # a PPO checkpoint (RUN/checkpoints/last.ckpt) to continue from
ppo:
  rollout_steps: null        # H of the rollouts; null: the H of inference (sampling.steps)
trainer:
  val_check_interval: 1.0    # validate after every epoch (11 updates on the default world)
  log_every_n_steps: 1       # one CSV row per PPO update (tools/plot_ppo_curves.py)
  max_epochs: 4              # 44 updates on the default world (~13 min on 2 CPU cores)
