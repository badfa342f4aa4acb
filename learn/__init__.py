"""learn: the torch side of N-LIMB -- universal controller, observation normalisation, PPO.

Sees only torch tensors in the observation contract of :mod:`nlimb.learn.spaces`; no warp,
no other nlimb subpackage.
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
