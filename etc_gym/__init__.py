"""etc-gym: event-triggered control of nonlinear systems with center manifolds, as Gymnasium envs.

Importing the package registers the Gymnasium ids listed in :data:`etc_gym.ENV_IDS` (the paper's
horizons) and :data:`etc_gym.TRAIN_ENV_IDS` (training settings, ``max_episode_steps`` set).  Use
the ``"etc_gym:"``-prefixed form, ``gymnasium.make("etc_gym:etc_gym/CenterManifoldExample1-v0")``:
it imports etc-gym first, so it works in a fresh interpreter and in spawned or Ray worker
processes.  The plain ``"etc_gym/..."`` id works only where ``etc_gym`` was imported; elsewhere
Gymnasium 1.x (which loads no plugins) raises ``NamespaceNotFound``.

Layers, each importing only those below it (``docs/architecture.md``): :mod:`etc_gym.theory`,
:mod:`etc_gym.plants`, :mod:`etc_gym.envs`, :mod:`etc_gym.baselines` (analytic triggers),
:mod:`etc_gym.evaluation`, :mod:`etc_gym.agents` (learned triggers), :mod:`etc_gym.experiments`,
:mod:`etc_gym.cli`.
"""

from etc_gym._version import __version__
from etc_gym.envs.registration import ENV_IDS, PLANT_OF_ID, TRAIN_ENV_IDS, TRAIN_PLANT_OF_ID, register_envs

__all__ = ["ENV_IDS", "PLANT_OF_ID", "TRAIN_ENV_IDS", "TRAIN_PLANT_OF_ID", "register_envs", "__version__"]

register_envs()
