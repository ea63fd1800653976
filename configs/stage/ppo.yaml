# @package _global_
# Stage 2: PPO refinement of a stage-1 checkpoint (rfmpose.training.ppo.PPOModule).
#   rfmpose fit stage=ppo init_from=outputs/fit/<run>/checkpoints/last.ckpt
# One training step is one PPO update on a batch of objects (data.batch_size of them).
# The defaults take one plain gradient step per update from 256 objects' rollouts (docs/results.md,
# "Why RL does not improve the averaged estimate", point 7); experiment=ppo_paper is the paper's form.
data:
  batch_size: 256            # objects per update: the policy gradient of fewer does not carry over to new objects
stage:
  name: ppo
  save_every_n_batches: 5  # also write checkpoints/last.ckpt every this many batches (0: off)
  resume: null               # a PPO checkpoint (RUN/checkpoints/last.ckpt) to continue from
ppo:
  sigma: 0.2                 # std of the Gaussian actions (fixed)
  rollout_steps: ${sampling.steps}  # H of the rollouts (the same H as at inference)
  rollouts_per_object: 8     # K' trajectories per object and update
  ppo_epochs: 1              # passes over each rollout (more fit the update's objects, not the task)
  minibatch_size: 0          # transitions per actor step; 0: all of an update's (256 objects x 32 = 8192), one step
  clip_range: 0.1            # epsilon of the clipped surrogate (log-probs are means over dims)
  gae_lambda: 0.95           # GAE lambda, gamma = 1
  target_kl: 0.02            # approximate-KL early stop of an update (0: off)
  actor_lr: 0.07             # with actor_optimizer=sgd: a step of 0.07 x gradient, at most 0.07 x actor_clip_grad_norm
  critic_lr: 1.0e-3
  critic_warmup_updates: 10  # every_step only: updates in which only the critic learns
  anchor_coef: 0.0           # penalty towards the frozen stage-1 policy's mean action (the paper's form: 0.1)
  value_target: return       # return (A + V_old) | advantage (the paper's form)
  value_coef: 1.0
  tau_rot_deg: 5.0           # tau_R of the rotation reward
  tau_trans_cm: 2.0          # tau_T of the translation reward
  reward_bonus: 1.0          # b, added inside the threshold
  train_encoder: false       # fine-tune the point encoder too (slow on a CPU)
  actor_clip_grad_norm: 0.35 # the gradient's norm is ~0.3 at the start: caps a step's length at 0.025
  critic_clip_grad_norm: 1.0
  critic_hidden_dim: 256
  critic_points: 64          # cloud points the critic reads in each candidate's frame (0: the paper's critic, global feature only)
  critic_states: auto        # last: the critic learns the states s_{H-1} it ranks at (one_step only) | all: every state (the paper's, GAE) | auto: last with one_step, all with every_step
  critic_epochs: 8           # critic passes over each update's states, apart from the actor (0: the paper's form, one critic step per actor step)
  critic_minibatch_size: 1024  # states per critic step (0: all)
  max_ratio: 100.0           # numerical guard: stop if a ratio exceeds this
  advantage: joint           # joint (the paper's) | per_head: A_rot drives the rotation block, A_trans the translation block
  reward_steps: every        # every (the paper's: each step's end-point estimate) | final (the last step only)
  # one_step (default): each group of rollouts_per_object trajectories shares a prior draw and
  # follows the policy mean except at one random step, where each draws its action; the actor
  # learns from that step with the group's mean return as baseline (docs/results.md, "Why RL
  # does not improve the averaged estimate"). every_step: the paper's form, every action noisy, GAE advantages;
  # run it with experiment=ppo_paper.
  exploration: one_step
  groups_per_object: 4       # one_step: groups (prior draw + noisy step) of rollouts_per_object trajectories per object
  actor_optimizer: sgd       # sgd (plain gradient steps) | adam (its per-weight scaling turns noise into full-size steps)
  actor_return: sample       # one_step: sample (the paper's: the trajectory's own return) | aggregate (its effect on the mean of the groups' poses)
  policy_ema_decay: 0.0      # per update: inference runs this moving average of the policy (0: the policy itself)
  fm_coef: 0.0               # weight of the stage-1 flow-matching loss added to every actor step (0: off)
trainer:
  val_check_interval: 1.0   # validate after every epoch (11 updates): the points of the training curve
  log_every_n_steps: 1      # one CSV row per PPO update (tools/plot_ppo_curves.py)
  max_epochs: 4             # 44 updates on the default world (~13 min on 2 CPU cores): the critic needs them (docs/results.md, Stage 2)
