# @package _global_
# The paper's form of stage 2: every action drawn from the Gaussian, GAE advantages, Adam, five
# PPO epochs of 1024-transition minibatches over 32 objects per update, anchor 0.1, and the
# paper's critic (global feature only) learning every state, one step next to each actor step.
#   rfmpose fit stage=ppo experiment=ppo_paper init_from=RUN_FM/checkpoints/last.ckpt
data:
  batch_size: 32
ppo:
  exploration: every_step
  actor_optimizer: adam
  actor_lr: 1.0e-4
  actor_clip_grad_norm: 1.0
  ppo_epochs: 5
  minibatch_size: 1024
  anchor_coef: 0.1
  critic_points: 0
  critic_epochs: 0
trainer:
  val_check_interval: 0.25
  max_epochs: 1
