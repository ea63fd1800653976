"""Stage 2: PPO refinement of the flow (``rfmpose fit stage=ppo``).

:mod:`~rfmpose.training.ppo.module` is the recipe (:class:`PPOModule`),
:mod:`~rfmpose.training.ppo.exploration` the registered ways of drawing rollouts and
:mod:`~rfmpose.training.ppo.objectives` the rewards, log-probabilities and advantages.
"""

from rfmpose.training.ppo.module import PPOModule

__all__ = ["PPOModule"]
