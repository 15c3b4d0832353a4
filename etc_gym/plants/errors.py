"""The errors and warnings of a plant's model and its analysis (the bottom of :mod:`etc_gym.plants`).

Every module of the plants layer raises these: the spec and its safe expression parser
(:mod:`etc_gym.plants.spec`, :mod:`etc_gym.plants.expressions`), the analysis and its checks.
Each error is a :class:`~etc_gym.errors.EtcGymError` and a ``ValueError``; each warning an
:class:`~etc_gym.errors.EtcGymWarning`.
"""

from __future__ import annotations

from etc_gym.errors import EtcGymError, EtcGymWarning

__all__ = [
    "PlantError",
    "NoCenterManifoldError",
    "NotHurwitzError",
    "UncontrollableError",
    "NonPolynomialWarning",
    "ReducedDynamicsWarning",
]


class PlantError(EtcGymError, ValueError):
    """A plant specification that is malformed or does not satisfy the paper's standing assumptions."""


class NoCenterManifoldError(PlantError):
    """The closed loop has no eigenvalue on the imaginary axis, so there is no center manifold."""


class NotHurwitzError(PlantError):
    """``A_K`` (the closed-loop stable part) has an eigenvalue with positive real part."""


class UncontrollableError(PlantError):
    """The center part is driven by the input, or ``(A2, B2)`` is not controllable."""


class NonPolynomialWarning(EtcGymWarning):
    """The plant is not polynomial; its Taylor series is used to the degree named in the message."""


class ReducedDynamicsWarning(EtcGymWarning):
    """The leading term of the reduced dynamics does not make the origin asymptotically stable."""
