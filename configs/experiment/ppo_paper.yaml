# @package _global_
# Stage 2 in the paper's form, on whatever data the run uses (experiment=real275_ppo for REAL275).
#   rfmpose fit stage=ppo experiment=ppo_paper init_from=RUN_FM/checkpoints/last.ckpt
# "paper": the value the paper states. "ours": the paper is silent and this is our choice.
preset:
  name: ppo_paper
  stage: ppo
data:
  batch_size: 256            # paper (batch size 256)
ppo:
  exploration: every_step    # paper: every action drawn from N(mu, sigma^2 I), GAE advantages
  sigma: 0.2                 # paper
  reward_bonus: 1.0          # paper (b = 1)
  value_target: advantage    # paper: the critics regress the advantage
  train_encoder: true        # paper: the rewards supervise feature extraction and pose generation jointly
  critic_points: 0           # paper: the critic reads (point feature, x_h, t_h)
  target_kl: 0.0             # paper: no KL early stop
  critic_warmup_updates: 0   # paper: no critic warm-up
  actor_optimizer: adam      # ours (the paper names no optimiser; Adam is PPO's usual one)
  actor_lr: 3.0e-6           # ours: at 1e-4 the ratio leaves [1/100, 100] within the first update (experiments/findings/ppo.md, "The paper's form")
  actor_clip_grad_norm: 1.0  # ours
  clip_range: 0.1            # ours
  gae_lambda: 0.95           # ours
  tau_rot_deg: 5.0           # ours (the paper does not give tau_R)
  tau_trans_cm: 2.0          # ours (nor tau_T)
  rollouts_per_object: 8     # ours
  ppo_epochs: 5              # ours
  minibatch_size: 1024       # ours
  critic_epochs: 5           # ours: the critic is "jointly trained"; as many passes as the actor
  critic_minibatch_size: 1024  # ours
trainer:
  val_check_interval: 1.0    # ours
  max_epochs: 4              # ours
