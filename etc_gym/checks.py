"""One check for each kind of value a user passes: a finite number in a range, an integer in a range.

Every function returns the value converted (``float`` or ``int``) or raises one clear error that
names the argument, what is allowed and what was given (shortened: a value's ``repr`` is cut to
:data:`REPR_LIMIT` characters, so a list of a million numbers does not make a megabyte message).
Booleans are refused where a number is asked for (``dt=True`` is not one second), and so are
strings, ``None``, NaN and infinities.  Python and numpy integers and floats are accepted; an
integer too large for a float (``10**400``) is refused, not an ``OverflowError``.

>>> positive_number(0.5, "dt")
0.5
>>> integer(3, "substeps", minimum=1, maximum=10_000)
3
>>> positive_number(-1, "dt")
Traceback (most recent call last):
...
etc_gym.errors.InvalidInputError: dt must be a positive finite number, got -1
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping
from typing import Any

from etc_gym.errors import InvalidInputError, InvalidTypeError

__all__ = [
    "REPR_LIMIT",
    "short_repr",
    "is_real_number",
    "real_number",
    "positive_number",
    "non_negative_number",
    "integer",
    "positive_integer",
    "refuse_moved_keywords",
]

REPR_LIMIT = 120
"""Characters of a refused value's ``repr`` shown in an error message."""


def short_repr(value: Any, limit: int = REPR_LIMIT) -> str:
    """``repr(value)``, cut to ``limit`` characters (with ``...`` and the full length) if longer."""
    try:
        text = repr(value)
    except Exception:  # a user object whose repr raises
        return f"<{type(value).__name__}>"
    if len(text) <= limit:
        return text
    return f"{text[: limit - 3]}... ({len(text)} characters)"


def is_real_number(value: Any) -> bool:
    """A real number of Python or numpy (``int``, ``float``, ``np.integer``, ``np.floating``), not a bool."""
    if isinstance(value, bool) or type(value).__name__ == "bool_":
        return False
    return isinstance(value, numbers.Real)


def _or(alternatives: str | None) -> str:
    return f" or {alternatives}" if alternatives else ""


def _bound(value: float) -> str:
    return str(value) if isinstance(value, int) else f"{value:g}"  # an integer bound exactly (2**32 - 1)


def _describe(kind: str, minimum: float | None, maximum: float | None, low_open: bool, high_open: bool) -> str:
    if minimum is None and maximum is None:
        return kind
    if minimum is not None and maximum is not None:
        left, right = "(" if low_open else "[", ")" if high_open else "]"
        return f"{kind} in {left}{_bound(minimum)}, {_bound(maximum)}{right}"
    if minimum is not None:
        return f"{kind} {'above' if low_open else 'of at least'} {_bound(minimum)}"
    assert maximum is not None
    return f"{kind} {'below' if high_open else 'of at most'} {_bound(maximum)}"


def real_number(
    value: Any,
    name: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    error: type[Exception] = InvalidInputError,
    kind: str = "a finite number",
    alternatives: str | None = None,
) -> float:
    """``value`` as a finite float within the bounds (``low_open``/``high_open``: the bound excluded).

    :param alternatives: what else the caller accepts before calling this (``"None"``, ``"'bound'"``),
        named in the message: ``sigma must be a positive finite number or None, got -1``.
    :raises InvalidInputError: (or ``error``) otherwise, naming ``name`` and the allowed range.
    """
    ok = is_real_number(value)
    number = math.nan
    if ok:
        try:
            number = float(value)
        except (OverflowError, ValueError, TypeError):
            ok = False
    ok = ok and math.isfinite(number)
    if ok and minimum is not None:
        ok = number > minimum if low_open else number >= minimum
    if ok and maximum is not None:
        ok = number < maximum if high_open else number <= maximum
    if not ok:
        allowed = _describe(kind, minimum, maximum, low_open, high_open) + _or(alternatives)
        raise error(f"{name} must be {allowed}, got {short_repr(value)}")
    return number


def positive_number(
    value: Any,
    name: str,
    *,
    maximum: float | None = None,
    error: type[Exception] = InvalidInputError,
    alternatives: str | None = None,
) -> float:
    """``value`` as a finite float ``> 0`` (and ``<= maximum``); ``alternatives`` as for :func:`real_number`."""
    bounds = {"minimum": 0.0, "low_open": True, "kind": "a number"}
    return _at_most("a positive finite number", real_number, value, name, maximum, error, alternatives, bounds)


def non_negative_number(
    value: Any,
    name: str,
    *,
    maximum: float | None = None,
    error: type[Exception] = InvalidInputError,
    alternatives: str | None = None,
) -> float:
    """``value`` as a finite float ``>= 0`` (and ``<= maximum``); ``alternatives`` as for :func:`real_number`."""
    bounds = {"minimum": 0.0, "kind": "a number"}
    return _at_most("a non-negative finite number", real_number, value, name, maximum, error, alternatives, bounds)


def integer(
    value: Any,
    name: str,
    *,
    minimum: int | None = None,
    maximum: int | None = None,
    error: type[Exception] = InvalidInputError,
    alternatives: str | None = None,
) -> int:
    """``value`` as an ``int`` (a Python or numpy integer, not a bool or a float) within the bounds;
    ``alternatives`` as for :func:`real_number`."""
    ok = is_real_number(value) and isinstance(value, numbers.Integral)
    number = int(value) if ok else 0
    if ok and minimum is not None:
        ok = number >= minimum
    if ok and maximum is not None:
        ok = number <= maximum
    if not ok:
        allowed = _describe("an integer", minimum, maximum, False, False) + _or(alternatives)
        raise error(f"{name} must be {allowed}, got {short_repr(value)}")
    return number


def positive_integer(
    value: Any,
    name: str,
    *,
    maximum: int | None = None,
    error: type[Exception] = InvalidInputError,
    alternatives: str | None = None,
) -> int:
    """``value`` as an ``int >= 1`` (and ``<= maximum``); ``alternatives`` as for :func:`real_number`."""
    return _at_most("a positive integer", integer, value, name, maximum, error, alternatives, {"minimum": 1})


def _at_most(
    unbounded: str,
    check: Callable[..., Any],
    value: Any,
    name: str,
    maximum: float | None,
    error: type[Exception],
    alternatives: str | None,
    bounds: dict[str, Any],
) -> Any:
    """``check(value, name, **bounds)`` (:func:`real_number` or :func:`integer`) with ``maximum``, if
    any; without one a refusal names the range as ``unbounded`` ("a positive integer", ...)."""
    if maximum is None:
        try:
            return check(value, name, error=error, **bounds)
        except error:
            raise error(f"{name} must be {unbounded}{_or(alternatives)}, got {short_repr(value)}") from None
    return check(value, name, maximum=maximum, error=error, alternatives=alternatives, **bounds)


def refuse_moved_keywords(function: str, given: Mapping[str, Any], moved: Mapping[str, str]) -> None:
    """Refuse the keywords ``given`` that ``function`` does not take (its ``**moved`` catch-all), naming,
    for a keyword of an older signature, where it went (``moved``: keyword -> its new home, e.g.
    ``"settings=TrainSettings"``).

    :raises InvalidTypeError: for any keyword in ``given``.
    """
    if not given:
        return
    parts = []
    for name, value in given.items():
        home = moved.get(name)
        if home is None:
            raise InvalidTypeError(f"{function}() got an unexpected keyword argument {name!r}")
        parts.append(f"{name}={short_repr(value, 40)} is now {home}({name}=...)")
    raise InvalidTypeError(f"{function}(): " + "; ".join(parts))
