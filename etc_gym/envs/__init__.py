"""Gymnasium environments of etc-gym."""

from etc_gym.envs.core import EnvConfig, EventTriggeredCore
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.observation import ObservationCodec

__all__ = ["EnvConfig", "EventTriggeredCore", "EventTriggeredEnv", "ObservationCodec"]
