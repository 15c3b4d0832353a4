"""Gymnasium environments of etc-gym (layer 3, above :mod:`etc_gym.plants`).

The single env (:class:`EventTriggeredEnv`), the natively batched vector env
(:class:`~etc_gym.envs.vector_env.EventTriggeredVectorEnv`) and the SB3 adapter
(:mod:`etc_gym.envs.sb3_adapter`) all run :meth:`EventTriggeredCore.step`.
"""

from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.observation import ObservationCodec
from etc_gym.envs.registration import register_plant, registered_plants, unregister_plant
from etc_gym.envs.vector_env import EventTriggeredVectorEnv

__all__ = [
    "EnvConfig",
    "EventTriggeredCore",
    "EventTriggeredEnv",
    "EventTriggeredVectorEnv",
    "ObservationCodec",
    "register_plant",
    "registered_plants",
    "unregister_plant",
]
