"""Gymnasium environments of etc-gym (layer 3, above :mod:`etc_gym.plants`).

The single env (:class:`EventTriggeredEnv`), the natively batched vector env
(:class:`~etc_gym.envs.vector_env.EventTriggeredVectorEnv`) and the SB3 adapter
(:mod:`etc_gym.envs.sb3_adapter`) all run :meth:`EventTriggeredCore.step`; the event-level envs
(:class:`EventLevelEnv`, :class:`EventLevelVectorEnv`: one decision per update, behind the
shield) run the same step in the event loop.  The names below are
imported on first use (``import etc_gym`` registers the ids without importing the environments).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from etc_gym._lazy import lazy_exports

if TYPE_CHECKING:
    from etc_gym.envs.config import EnvConfig
    from etc_gym.envs.core import EventTriggeredCore
    from etc_gym.envs.etc_env import EventTriggeredEnv
    from etc_gym.envs.event_env import EventLevelEnv, EventLevelVectorEnv
    from etc_gym.envs.observation import ObservationCodec
    from etc_gym.envs.registration import register_envs, register_plant, registered_plants, unregister_plant
    from etc_gym.envs.vector_env import EventTriggeredVectorEnv

_EXPORTS = {
    "EnvConfig": "etc_gym.envs.config",
    "EventTriggeredCore": "etc_gym.envs.core",
    "EventTriggeredEnv": "etc_gym.envs.etc_env",
    "EventLevelEnv": "etc_gym.envs.event_env",
    "EventLevelVectorEnv": "etc_gym.envs.event_env",
    "EventTriggeredVectorEnv": "etc_gym.envs.vector_env",
    "ObservationCodec": "etc_gym.envs.observation",
    "register_envs": "etc_gym.envs.registration",
    "register_plant": "etc_gym.envs.registration",
    "registered_plants": "etc_gym.envs.registration",
    "unregister_plant": "etc_gym.envs.registration",
}

__all__ = [
    "EnvConfig",
    "EventTriggeredCore",
    "EventTriggeredEnv",
    "EventTriggeredVectorEnv",
    "EventLevelEnv",
    "EventLevelVectorEnv",
    "ObservationCodec",
    "register_envs",
    "register_plant",
    "registered_plants",
    "unregister_plant",
]


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
