"""The action grids of the event-level environment (:mod:`etc_gym.envs.event_env`): what an action
stands for.

With ``hold_mode="steps"`` an action names a hold in check periods (:func:`hold_choices`, checked
by :func:`check_holds`); with ``hold_mode="fraction"`` it names a fraction of the certified hold
``m`` (:func:`fraction_choices`, or the grid dense at ``m``'s end, :func:`edge_choices`; checked by
:func:`check_grid`), turned into holds by :func:`fraction_holds`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from etc_gym.checks import integer, positive_integer, real_number, short_repr
from etc_gym.errors import InvalidInputError

__all__ = [
    "action_grid",
    "DEFAULT_FRACTION_CHOICES",
    "DEFAULT_HOLD_CHOICES",
    "HOLD_GRIDS",
    "HOLD_MODES",
    "MAX_HOLD_CHOICES",
    "check_grid",
    "check_holds",
    "edge_choices",
    "fraction_choices",
    "fraction_holds",
    "hold_choices",
]

DEFAULT_HOLD_CHOICES = 24
"""Hold lengths an agent chooses from by default (``hold_mode="steps"``)."""
DEFAULT_FRACTION_CHOICES = 16
"""Fractions of the certified hold an agent chooses from by default (``hold_mode="fraction"``)."""
HOLD_MODES = ("steps", "fraction")
"""What an action names: a hold in check periods, or a fraction of the certified hold."""
HOLD_GRIDS = ("log", "edge")
"""The named grids of ``hold_mode="fraction"``: log-spaced fractions (:func:`fraction_choices`), or
a grid dense at the certified hold's end (:func:`edge_choices`)."""
MAX_HOLD_CHOICES = 1024
"""The most actions (holds or fractions) an event-level env takes: every decision simulates each
fraction's certified hold (``hold_mode="fraction"``) and the action masks span them all."""


def hold_choices(max_hold_steps: int, count: int = DEFAULT_HOLD_CHOICES, min_hold_steps: int = 1) -> np.ndarray:
    """``count`` hold lengths in check periods, log-spaced from ``min_hold_steps`` to
    ``max_hold_steps`` (rounded; repeated values dropped, so there may be fewer).

    :raises ValueError: ``count`` outside ``[1, MAX_HOLD_CHOICES]`` or ``1 <= min_hold_steps <= max_hold_steps``
        not holding.
    """
    integer(count, "count (hold_count)", minimum=1, maximum=MAX_HOLD_CHOICES)
    for name, value in (("count", count), ("min_hold_steps", min_hold_steps), ("max_hold_steps", max_hold_steps)):
        positive_integer(value, name)
    if min_hold_steps > max_hold_steps:
        raise InvalidInputError(f"min_hold_steps ({min_hold_steps}) must not exceed max_hold_steps ({max_hold_steps})")
    return np.unique(np.round(np.geomspace(min_hold_steps, max_hold_steps, count)).astype(np.int64))


def fraction_choices(count: int = DEFAULT_FRACTION_CHOICES, smallest: float = 0.02) -> np.ndarray:
    """``count`` fractions of the certified hold, log-spaced from ``smallest`` to 1.

    :raises ValueError: ``count`` outside ``[1, MAX_HOLD_CHOICES]`` or ``smallest`` outside ``(0, 1]``.
    """
    integer(count, "count (hold_count)", minimum=1, maximum=MAX_HOLD_CHOICES)
    real_number(smallest, "smallest", minimum=0.0, maximum=1.0, low_open=True)
    return np.geomspace(smallest, 1.0, count) if count > 1 else np.ones(1)


def edge_choices(count: int, smallest: float = 0.003) -> tuple[np.ndarray, np.ndarray]:
    """A grid of ``count`` holds dense where a planner updates: at and just before the end of the
    certified hold ``m``.  ``(fractions, offsets)``; action ``a`` holds ``max(1, round(fractions[a]
    m) - offsets[a])`` check periods.  A quarter of the actions (at least one) end exactly
    ``0, 1, 2, ...`` check periods before ``m`` (``fractions`` 1); the others are fractions of
    ``m``: a third of them log-spaced from ``smallest`` to 1/2, the rest ``1 - g`` with ``g``
    log-spaced from 1/2 down to ``smallest``.

    Why: a planner's holds are mostly the certified hold or a few check periods short of it
    (Example 1: half of them exactly ``m``), and the next certified hold after an update changes
    steeply with its instant there (one check period earlier than the planner costs it about 40 %
    more updates on Example 1), so a grid of log-spaced fractions rounds away what the planner
    gains (measured: ``docs/imitation.md``).

    :raises ValueError: ``count`` outside ``[2, MAX_HOLD_CHOICES]`` or ``smallest`` outside ``(0, 1/2)``.
    """
    count = integer(count, "count (hold_count)", minimum=2, maximum=MAX_HOLD_CHOICES)
    real_number(smallest, "smallest", minimum=0.0, maximum=0.5, low_open=True, high_open=True)
    exact = max(1, count // 4)
    body = count - exact
    low = body // 3
    fractions = np.concatenate(
        [
            np.geomspace(smallest, 0.5, low, endpoint=False),
            1.0 - np.geomspace(0.5, smallest, body - low),
            np.ones(exact),
        ]
    )
    offsets = np.concatenate([np.zeros(body, dtype=np.int64), np.arange(exact - 1, -1, -1, dtype=np.int64)])
    return fractions, offsets


def _check_choice_count(values: Any, name: str) -> None:
    """Refuse more than :data:`MAX_HOLD_CHOICES` holds or fractions before they are converted."""
    size = len(values) if hasattr(values, "__len__") else None
    if size is not None and size > MAX_HOLD_CHOICES:
        raise InvalidInputError(f"{name} has {size:,} entries; an event-level env takes at most {MAX_HOLD_CHOICES}")


def check_holds(holds: Any, max_steps: int) -> np.ndarray:
    """The holds (check periods) of ``hold_mode="steps"``, checked: a non-empty increasing 1-d sequence
    of positive integers, at most :data:`MAX_HOLD_CHOICES` of them, none past ``max_steps``."""
    _check_choice_count(holds, "holds")
    arr = np.asarray(holds)
    if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
        raise InvalidInputError(
            f"holds must be a non-empty 1-d sequence of integers (check periods), got {short_repr(holds)}"
        )
    arr = arr.astype(np.int64)
    if np.any(arr < 1) or np.any(np.diff(arr) <= 0):
        raise InvalidInputError(
            f"holds must be increasing positive numbers of check periods, got {short_repr(arr.tolist())}"
        )
    if arr[-1] > max_steps:
        raise InvalidInputError(f"holds reach {int(arr[-1])} check periods, past the episode's {max_steps}")
    return arr


def _fraction_values(fractions: Any) -> np.ndarray:
    """The fractions as an array, checked to be a non-empty 1-d sequence of numbers in ``(0, 1]``."""
    _check_choice_count(fractions, "fractions")
    try:
        arr = np.asarray(fractions, dtype=float)
    except (TypeError, ValueError, OverflowError):
        arr = np.zeros(0)  # refused just below
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0) or np.any(arr > 1):
        raise InvalidInputError(
            f"fractions must be a non-empty 1-d sequence of numbers in (0, 1], got {short_repr(fractions)}"
        )
    return arr


def _check_fractions(fractions: Any) -> np.ndarray:
    arr = _fraction_values(fractions)
    if np.any(np.diff(arr) <= 0):
        raise InvalidInputError(f"fractions must be increasing, got {short_repr(arr.tolist())}")
    return arr


def check_grid(fractions: Any, offsets: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
    """The grid's fractions and offsets (None: all 0), checked: fractions in ``(0, 1]``, offsets
    non-negative integers, one per fraction, the holds ``round(f m) - offset`` increasing with
    the action for a long certified hold (fractions non-decreasing, offsets decreasing where equal)."""
    if offsets is None:
        return _check_fractions(fractions), None
    arr = _fraction_values(fractions)
    off = np.asarray(offsets)
    if off.shape != arr.shape or off.dtype.kind not in "iu" or np.any(off < 0):
        raise InvalidInputError(
            f"offsets must be non-negative integers (check periods), one per fraction ({arr.size}), got {short_repr(offsets)}"
        )
    off = off.astype(np.int64)
    steps, drops = np.diff(arr), np.diff(off)
    if np.any(steps < 0) or np.any((steps == 0) & (drops >= 0)):
        raise InvalidInputError(
            "the grid's holds must increase with the action: fractions non-decreasing, offsets decreasing where the fractions are equal"
        )
    return arr, off


def fraction_holds(fractions: np.ndarray, offsets: np.ndarray | None, limits: np.ndarray) -> np.ndarray:
    """The holds ``max(1, round(f m) - offset)`` of every fraction at every certified hold ``m``, ``(B, K)``."""
    holds = np.round(np.asarray(fractions)[None, :] * np.asarray(limits)[:, None]).astype(np.int64)
    if offsets is not None:
        holds -= np.asarray(offsets, dtype=np.int64)[None, :]
    return np.maximum(1, holds)


def action_grid(
    hold_mode: str,
    longest_hold: int,
    max_steps: int,
    holds: Any = None,
    hold_count: int | None = None,
    fractions: Any = None,
    offsets: Any = None,
    hold_grid: str = "log",
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """What the actions of an event-level env stand for, from its arguments (checked):
    ``(holds, fractions, offsets)``.

    * ``hold_mode="fraction"``: ``fractions`` (with ``offsets``) where given, else ``hold_count``
      (default :data:`DEFAULT_FRACTION_CHOICES`) actions of the named ``hold_grid``
      (:func:`fraction_choices` or :func:`edge_choices`); ``holds`` is ``1, ..., K`` (unused: the
      hold depends on the state).
    * ``"steps"``: ``holds`` where given, else ``hold_count`` (default :data:`DEFAULT_HOLD_CHOICES`)
      holds log-spaced up to ``longest_hold`` check periods (:func:`hold_choices`), none past
      ``max_steps``; no fractions.

    :raises ValueError: arguments of the other mode, or bad holds, fractions or offsets.
    """
    if hold_mode == "fraction":
        if holds is not None:
            raise InvalidInputError("hold_mode='fraction' takes fractions=, not holds=")
        count = DEFAULT_FRACTION_CHOICES if hold_count is None else hold_count
        if hold_grid == "edge":
            chosen, chosen_offsets = edge_choices(count)
        else:
            chosen, chosen_offsets = fraction_choices(count), None
        if fractions is not None:
            chosen, chosen_offsets = fractions, offsets
        elif offsets is not None:
            raise InvalidInputError("offsets= go with fractions= (one offset per fraction)")
        grid, grid_offsets = check_grid(chosen, chosen_offsets)
        return np.arange(1, grid.size + 1), grid, grid_offsets
    if fractions is not None or offsets is not None or hold_grid != "log":
        raise InvalidInputError("fractions=, offsets= and hold_grid= need hold_mode='fraction'")
    if holds is None:
        holds = hold_choices(longest_hold, DEFAULT_HOLD_CHOICES if hold_count is None else hold_count)
    return check_holds(holds, max_steps), None, None
