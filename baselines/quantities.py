"""The norms a threshold rule's triggering condition is written in (:class:`Quantities`).

:class:`~etc_gym.baselines.rules.ThresholdRule` writes its condition once, with these quantities;
on arrays here, as float source in :mod:`etc_gym.evaluation.fast_terms`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from etc_gym.errors import InvalidInputError

__all__ = ["Quantities", "Coordinates", "Errors"]

Coordinates = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""``(y, w)`` of states ``(B, n)`` with a rule's manifold knowledge (``ThresholdRule`` passes its own)."""
Errors = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""``(e_y, e_v)`` of states and held states ``(B, n)``, in the ``(y; v)`` coordinates."""


def _norm(a: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis."""
    return np.sqrt(np.einsum("...i,...i->...", a, a))


class Quantities:
    """The norms a threshold rule's condition is written in, here as arrays ``(B,)`` of a batch.

    A :class:`ThresholdRule` writes its condition once, as :meth:`~ThresholdRule.error_term`,
    :meth:`~ThresholdRule.threshold_term` and :meth:`~ThresholdRule.dead_zone_term` of these
    quantities with ``+ - * / **`` and :meth:`hypot` / :meth:`sqrt`;
    :mod:`etc_gym.evaluation.fast_events` calls the same methods with quantities that write
    source code, and compiles the result.  Each quantity is computed on first use:

    * ``y``, ``w``: ``|y|`` and ``|w|`` (``w`` with the rule's manifold knowledge; ``|v|`` for ``manifold="v"``);
    * ``e_y``, ``e_v``, ``e``: ``|e_y|``, ``|e_v|`` and ``|e| = |(e_y; e_v)|`` (``e = (y; v)(t_i) - (y; v)(t)``);
    * ``x``: ``|x|``; ``tau``: the time since the last update.

    :param coordinates: ``(y, w)`` of states with the rule's manifold knowledge.
    :param errors: ``(e_y, e_v)`` of states and held states.
    :param x: the states ``(B, n)``; :param x_held: the held states (only for the error term);
    :param tau: the times since the last update (only for the error term).
    """

    def __init__(
        self,
        coordinates: Coordinates,
        errors: Errors,
        x: np.ndarray,
        x_held: np.ndarray | None = None,
        tau: np.ndarray | None = None,
    ) -> None:
        self._coordinates, self._errors = coordinates, errors
        self._x, self._x_held, self._tau = x, x_held, tau
        self._cache: dict[str, np.ndarray] = {}

    def _yw_norms(self) -> None:
        y, w = self._coordinates(self._x)
        self._cache["y"], self._cache["w"] = _norm(y), _norm(w)

    def _error_norms(self) -> None:
        if self._x_held is None:
            raise InvalidInputError("this term has no held state: only error_term may use e_y, e_v and e")
        e_y, e_v = self._errors(self._x, self._x_held)
        self._cache["e_y"], self._cache["e_v"] = _norm(e_y), _norm(e_v)

    def _get(self, key: str) -> np.ndarray:
        if key not in self._cache:
            if key in ("y", "w"):
                self._yw_norms()
            elif key in ("e_y", "e_v"):
                self._error_norms()
            elif key == "e":
                self._cache["e"] = np.sqrt(self.e_y**2 + self.e_v**2)
            elif key == "x":
                self._cache["x"] = _norm(self._x)
            else:  # tau
                if self._tau is None:
                    raise InvalidInputError("this term has no time since the update: only error_term may use tau")
                self._cache["tau"] = np.atleast_1d(np.asarray(self._tau, dtype=float))
        return self._cache[key]

    y = property(lambda self: self._get("y"), doc="``|y|``, ``(B,)``.")
    w = property(lambda self: self._get("w"), doc="``|w|`` (``|v|`` for ``manifold='v'``), ``(B,)``.")
    e_y = property(lambda self: self._get("e_y"), doc="``|e_y|``, ``(B,)``.")
    e_v = property(lambda self: self._get("e_v"), doc="``|e_v|``, ``(B,)``.")
    e = property(lambda self: self._get("e"), doc="``|e| = sqrt(|e_y|^2 + |e_v|^2)``, ``(B,)``.")
    x = property(lambda self: self._get("x"), doc="``|x|``, ``(B,)``.")
    tau = property(lambda self: self._get("tau"), doc="Time since the last update, ``(B,)``.")

    @staticmethod
    def hypot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``sqrt(a^2 + b^2)``."""
        return np.sqrt(a**2 + b**2)

    @staticmethod
    def sqrt(a: np.ndarray) -> np.ndarray:
        """``sqrt(a)``."""
        return np.sqrt(a)
