"""A threshold rule's condition as float source: the float twin of
:class:`~etc_gym.baselines.rules.Quantities`, for :mod:`etc_gym.evaluation.fast_events`.

A :class:`~etc_gym.baselines.rules.ThresholdRule` writes its condition once
(``error_term``, ``threshold_term``, ``dead_zone_term`` of the quantities ``q``).  Called with
:class:`SourceQuantities`, the same methods return :class:`Source` terms: the same operations
in the same order as on arrays, as Python source that the fast solver compiles.
"""

from __future__ import annotations

from typing import Any

from etc_gym.baselines.rules import ThresholdRule
from etc_gym.checks import real_number
from etc_gym.errors import InvalidTypeError

__all__ = ["Source", "SourceQuantities", "compiles"]


def compiles(rule: Any) -> bool:
    """Whether the rule's triggering function is its threshold-rule condition alone (no override of
    the array methods), which :mod:`etc_gym.evaluation.fast_events` generates as float code."""
    if not isinstance(rule, ThresholdRule) or not rule.compiles:
        return False
    cls = type(rule)
    return all(
        getattr(cls, name) is getattr(ThresholdRule, name)
        for name in ("trigger_function", "error_measure", "threshold", "dead_zone_margin")
    )


class Source:
    """A term of a rule's condition as Python source on floats: what a
    :class:`~etc_gym.baselines.rules.Quantities` term is on arrays, written with the same
    operations in the same order (so each path keeps its own rounding)."""

    __slots__ = ("text", "atomic")

    def __init__(self, text: str, atomic: bool = False) -> None:
        self.text, self.atomic = text, atomic

    @property
    def wrapped(self) -> str:
        """The text, in parentheses unless it is a name or a non-negative number."""
        return self.text if self.atomic else f"({self.text})"

    @staticmethod
    def of(value: Any) -> Source:
        """``value`` as source: a term, or a finite number (else TypeError: not compilable)."""
        if isinstance(value, Source):
            return value
        number = real_number(value, "a constant of compiled float source", error=InvalidTypeError)
        return Source(repr(number), atomic=number >= 0)

    def _op(self, op: str, other: Any, reflected: bool = False) -> Source:
        a, b = (Source.of(other), self) if reflected else (self, Source.of(other))
        return Source(f"{a.wrapped} {op} {b.wrapped}" if op != "**" else f"{a.wrapped}**{b.wrapped}")

    def __add__(self, other: Any) -> Source:
        return self._op("+", other)

    def __radd__(self, other: Any) -> Source:
        return self._op("+", other, True)

    def __sub__(self, other: Any) -> Source:
        return self._op("-", other)

    def __rsub__(self, other: Any) -> Source:
        return self._op("-", other, True)

    def __mul__(self, other: Any) -> Source:
        return self._op("*", other)

    def __rmul__(self, other: Any) -> Source:
        return self._op("*", other, True)

    def __truediv__(self, other: Any) -> Source:
        return self._op("/", other)

    def __rtruediv__(self, other: Any) -> Source:
        return self._op("/", other, True)

    def __pow__(self, other: Any) -> Source:
        return self._op("**", other)

    def __rpow__(self, other: Any) -> Source:
        return self._op("**", other, True)

    def __neg__(self) -> Source:
        return Source(f"-{self.wrapped}")

    def __abs__(self) -> Source:
        return Source(f"abs({self.text})", atomic=True)

    def __float__(self) -> float:
        raise InvalidTypeError("a source term has no value")

    def __bool__(self) -> bool:
        raise InvalidTypeError("a condition that branches on a quantity is not compiled")


class SourceQuantities:
    """The quantities of :class:`~etc_gym.baselines.rules.Quantities` as source names (``|y|`` is
    ``ny``, ...); records which ones the condition used."""

    _NAMES = {"y": "ny", "w": "nw", "e_y": "ney", "e_v": "nev", "e": "ne", "x": "nx", "tau": "tau"}

    def __init__(self) -> None:
        self.used: set[str] = set()

    def __getattr__(self, key: str) -> Source:
        if key not in SourceQuantities._NAMES:
            raise AttributeError(key)
        name = SourceQuantities._NAMES[key]
        self.used.add(name)
        return Source(name, atomic=True)

    @staticmethod
    def hypot(a: Any, b: Any) -> Source:
        """``sqrt(a^2 + b^2)`` as ``_sqrt(a*a + b*b)``."""
        a, b = Source.of(a), Source.of(b)
        return Source(f"_sqrt({a.wrapped}*{a.wrapped} + {b.wrapped}*{b.wrapped})", atomic=True)

    @staticmethod
    def sqrt(a: Any) -> Source:
        """``sqrt(a)`` as ``_sqrt(a)``."""
        return Source(f"_sqrt({Source.of(a).text})", atomic=True)
