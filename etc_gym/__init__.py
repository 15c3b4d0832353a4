"""etc-gym: event-triggered control of nonlinear systems with center manifolds, as Gymnasium envs.

Importing the package registers the Gymnasium ids listed in :data:`etc_gym.ENV_IDS` (the paper's
horizons) and :data:`etc_gym.TRAIN_ENV_IDS` (training settings, ``max_episode_steps`` set), by
``"module:Class"`` entry points: nothing else is imported until an environment is made (no
sympy, no Stable-Baselines3).  Use the ``"etc_gym:"``-prefixed form,
``gymnasium.make("etc_gym:etc_gym/CenterManifoldExample1-v0")``: it imports etc-gym first, so it
works in a fresh interpreter and in spawned or Ray worker processes.  The plain ``"etc_gym/..."``
id works only where ``etc_gym`` was imported; elsewhere Gymnasium 1.x (which loads no plugins)
raises ``NamespaceNotFound``.

Layers, each importing only those below it (``docs/architecture.md``): :mod:`etc_gym.theory`,
:mod:`etc_gym.plants`, :mod:`etc_gym.envs`, :mod:`etc_gym.baselines` (analytic triggers),
:mod:`etc_gym.evaluation`, :mod:`etc_gym.agents` (learned triggers), :mod:`etc_gym.experiments`,
:mod:`etc_gym.cli`.

Every exception etc-gym raises on purpose is an :class:`~etc_gym.errors.EtcGymError` (each also
keeps its built-in base, e.g. ``ValueError``), every warning an :class:`~etc_gym.errors.EtcGymWarning`.
"""

import os as _os


def _check_layout() -> None:
    """Refuse, with what to do, the source checkout's ``etc_gym/`` imported without an editable install.

    In the repository ``agents/`` and ``baselines/`` sit beside ``etc_gym/``; an installed wheel
    has them inside it, an editable install maps them.  Python run inside the checkout finds its
    ``etc_gym/`` first, which hides an installed (non-editable) etc-gym, and then
    ``etc_gym.baselines`` would fail later with a bare ``cannot import name``.
    """
    here = _os.path.dirname(__file__)
    if _os.path.isdir(_os.path.join(here, "baselines")):
        return  # an installed wheel: the subpackages are inside
    import importlib.util

    if importlib.util.find_spec("etc_gym.baselines") is not None:
        return  # an editable install maps them
    checkout = _os.path.dirname(here)
    raise ImportError(
        f"etc_gym was imported from the source checkout {checkout} (its etc_gym/ folder comes first on "
        "the import path, here the current folder, and hides an installed etc-gym), but the checkout's "
        "agents/ and baselines/ belong to etc_gym only through an editable install. Run from another "
        f'folder to use the installed etc-gym, or install the checkout editable: pip install -e "{checkout}[fast]"'
    )


_check_layout()

from etc_gym._version import __version__  # noqa: E402 - after the layout check
from etc_gym.envs.registration import (  # noqa: E402
    ENV_IDS,
    PLANT_OF_ID,
    TRAIN_ENV_IDS,
    TRAIN_PLANT_OF_ID,
    register_envs,
)
from etc_gym.errors import EtcGymError, EtcGymWarning  # noqa: E402

__all__ = [
    "ENV_IDS",
    "PLANT_OF_ID",
    "TRAIN_ENV_IDS",
    "TRAIN_PLANT_OF_ID",
    "register_envs",
    "EtcGymError",
    "EtcGymWarning",
    "__version__",
]

register_envs()
