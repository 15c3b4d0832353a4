"""Error messages that stay one readable line, whatever the input put into them.

A hostile file or command line can put megabytes or many lines into a message (a list of 100,000
archive members, a value's ``repr``), or terminal control sequences (a lock file whose
``purpose`` holds ``ESC [2K`` and a carriage return prints a forged ``error:`` line over the
real one).  :func:`one_line` is what every refusal that quotes its input passes through (trigger
files, lock files, the command line's ``error: ...``); :func:`printable` is the escaping it
applies, for any other text of a file that is printed.
"""

from __future__ import annotations

__all__ = ["MAX_MESSAGE_CHARS", "one_line", "printable"]

MAX_MESSAGE_CHARS = 1000
"""Longest message about a file or an input (the middle is cut to fit)."""

_ESCAPES = {0x7F: "\\x7f"}
_ESCAPES.update({c: f"\\x{c:02x}" for c in range(0x20) if chr(c) not in "\n\t"})
_ESCAPES.update({c: f"\\x{c:02x}" for c in range(0x80, 0xA0)})
_ESCAPES.update({ord(c): f"\\u{ord(c):04x}" for c in "\u2028\u2029\u200e\u200f\u202a\u202b\u202c\u202d\u202e"})


def printable(text: str) -> str:
    """``text`` with every terminal control character shown as an escape (``\\x1b``, ``\\r``, ``\\x07``,
    the C1 controls and the Unicode line separators and direction overrides); newlines and tabs kept.

    >>> printable("\\x1b[2K\\rerror: forged")
    '\\\\x1b[2K\\\\x0derror: forged'
    """
    return str(text).translate(_ESCAPES)


def one_line(message: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``message`` on one line (newlines and tabs as spaces, control characters escaped by
    :func:`printable`) and at most ``limit`` characters (the middle cut)."""
    text = " ".join(printable(message).split())
    if len(text) <= limit:
        return text
    keep = (limit - 40) // 2
    return f"{text[:keep]} ... [{len(text) - 2 * keep} characters omitted] ... {text[-keep:]}"
