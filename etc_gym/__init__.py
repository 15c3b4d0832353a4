"""etc-gym: event-triggered control of nonlinear systems with center manifolds, as Gymnasium envs.

Importing the package registers the Gymnasium ids listed in :data:`etc_gym.ENV_IDS`, so
``gymnasium.make("etc_gym:etc_gym/CenterManifoldExample1-v0")`` works in a fresh interpreter.
"""

from etc_gym.registration import ENV_IDS, PLANT_OF_ID, register_envs

__version__ = "0.1.0"
__all__ = ["ENV_IDS", "PLANT_OF_ID", "register_envs", "__version__"]

register_envs()
