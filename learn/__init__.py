"""learn: the torch side of N-LIMB -- universal controller, design distribution, PPO.

The models and PPO see only torch tensors in the observation contract of
:mod:`nlimb.learn.spaces`; the training driver (coopt, train, baselines) wires them to
:mod:`nlimb.engine` and :mod:`nlimb.grammar`.
"""

from .actor_critic import ActorCritic
from .normalizer import ObsNormalizer, RunningMeanStd
from .ppo import PPO, PPOConfig
from .spaces import ObsSpec
from .storage import RolloutStorage, compute_gae

__all__ = [
    "ActorCritic",
    "ObsNormalizer",
    "ObsSpec",
    "PPO",
    "PPOConfig",
    "RolloutStorage",
    "RunningMeanStd",
    "compute_gae",
]
