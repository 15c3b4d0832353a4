"""The base of every exception and warning etc-gym raises: :class:`EtcGymError`, :class:`EtcGymWarning`.

Each project exception also keeps the built-in base it had before the common base existed
(``class PlantError(EtcGymError, ValueError)``), so ``except ValueError`` still catches it.

The command line (:func:`etc_gym.cli.main`) reports an :class:`EtcGymError` as one ``error: ...``
line and exit code 2: it is the user's input (a plant, an option, a file) that is wrong.  Any
other exception is a bug of etc-gym or of a library under it and keeps its traceback.

A deliberate check of a value raises :class:`InvalidInputError` (a ``ValueError``) or
:class:`InvalidTypeError` (a ``TypeError``) when no more specific class fits; an unknown keyword
argument raises :class:`UnknownKeywordError`, both (a ``TypeError`` as Python's own "unexpected
keyword argument", which Gymnasium's ``make`` and SB3's ``make_vec_env`` expect).
"""

from __future__ import annotations

__all__ = ["EtcGymError", "EtcGymWarning", "InvalidInputError", "InvalidTypeError", "UnknownKeywordError"]


class EtcGymError(Exception):
    """Base of every exception etc-gym raises on purpose (bad input, a refused file, a locked folder)."""


class EtcGymWarning(UserWarning):
    """Base of every warning etc-gym issues (an inaccurate step, a non-polynomial plant, a cache refused)."""


class InvalidInputError(EtcGymError, ValueError):
    """A value outside what the function accepts (an unknown name, a negative cost, a wrong shape)."""


class InvalidTypeError(EtcGymError, TypeError):
    """An argument of the wrong type (a plant that is not a Plant, a name that is not a string)."""


class UnknownKeywordError(InvalidInputError, TypeError):
    """A keyword argument the callee does not take (an unknown environment setting).

    A ``TypeError``, as Python raises for an unexpected keyword argument: Gymnasium's conventions
    and SB3's ``make_vec_env`` (which retries ``gymnasium.make`` without ``render_mode`` only on a
    ``TypeError``) expect one; and a ``ValueError`` (:class:`InvalidInputError`), as before.
    """
