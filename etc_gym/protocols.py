"""Typed interfaces shared by every layer (no etc-gym imports: the bottom of the house).

:class:`Trigger` is the duck type of every triggering policy: the analytic rules of
:mod:`etc_gym.baselines`, the learned triggers of :mod:`etc_gym.agents`, Stable-Baselines3 models
and any user object with the same ``predict`` (as SB3's ``PolicyPredictor``).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Trigger"]


@runtime_checkable
class Trigger(Protocol):
    """A policy with the Stable-Baselines3 ``predict`` signature, deciding 1 = update, 0 = hold.

    ``predict`` takes raw observations ``(B, d)`` (or one ``(d,)``) and returns the actions and
    the policy's recurrent state (``None`` for a stateless policy).
    """

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]: ...
