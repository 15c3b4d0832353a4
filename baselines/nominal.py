"""The certificate of the certified triggers, predicted with the nominal model.

At a check instant the certificate asks ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``,
``rho`` in ``[0, 1)``: ``V`` held / updated after one check period with the environment's own
step (:func:`etc_gym.envs.step.hold_test`: the same RK4 substeps, on the nominal model, the state
kept in the domain), ``V_cont`` after one period of the continuous controller from the *current*
state.  :func:`certificate` evaluates it for a batch (compiled:
:func:`etc_gym.envs.loops.certificate_rows`); :class:`~etc_gym.baselines.shield.Shield` decides
with the same test.
"""

from __future__ import annotations

import numpy as np

from etc_gym.checks import non_negative_number
from etc_gym.envs.compiled import compiled_plant
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.loops import CERTIFICATE_COLUMNS
from etc_gym.envs.rollouts import check_rho
from etc_gym.plants.numeric import Plant

__all__ = ["certificate"]


def certificate(
    plant: Plant,
    x: np.ndarray,
    x_held: np.ndarray,
    config: EnvConfig | None = None,
    *,
    rho: float = 0.0,
    rtol: float = 0.0,
) -> dict[str, np.ndarray]:
    """The certificate at a check instant for states ``x`` and held states ``x_held`` (``(B, n)``).

    :param config: the environment's settings (check period, substeps; the plant's defaults where None).
    :param rtol: relative slack of the tests (``V_next <= target + rtol |V|``); 0 is the strict test.
    :returns: ``V`` now, the ``target = V - rho (V - V_cont)``, the predicted ``V_hold`` and
        ``V_update`` after one check period (``V_update`` is predicted only where holding breaks
        the certificate, NaN elsewhere), and ``hold_ok`` / ``update_ok`` (False where not finite
        or where the period leaves the domain; ``update_ok`` True where holding keeps it).
    """
    rho = check_rho(rho)
    rtol = non_negative_number(rtol, "rtol")
    x = np.ascontiguousarray(np.atleast_2d(np.asarray(x, dtype=float)))
    z = np.ascontiguousarray(np.broadcast_to(np.atleast_2d(np.asarray(x_held, dtype=float)), x.shape))
    # the slack as a negative margin of the hold test: V_next <= target + rtol |V|
    settings = (EnvConfig() if config is None else config).step_settings(plant, rho=rho, margin=-rtol)
    out = np.empty((x.shape[0], len(CERTIFICATE_COLUMNS)))
    compiled_plant(plant).certificate_rows(x, z, settings, out)
    values = {name: out[:, j].copy() for j, name in enumerate(CERTIFICATE_COLUMNS)}
    values["hold_ok"], values["update_ok"] = values["hold_ok"] != 0, values["update_ok"] != 0
    return values
