"""Lightning modules of the two training stages.

:mod:`rfmpose.training.fm` holds :class:`~rfmpose.training.fm.FlowMatchingModule` (stage 1,
flow-matching pretraining); the PPO stage follows in :mod:`rfmpose.training.ppo`.
"""
