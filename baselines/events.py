"""Moved to :mod:`etc_gym.envs.event_env`, :mod:`etc_gym.envs.event_grid` and
:mod:`etc_gym.envs.event_inputs` (the old names warn: :data:`etc_gym.moved.MOVED`)."""

from etc_gym.moved import module_getattr

__getattr__ = module_getattr(__name__)
