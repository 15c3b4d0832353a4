"""Error messages that stay one readable line, whatever the input put into them.

A hostile file or command line can put megabytes or many lines into a message (a list of 100,000
archive members, a value's ``repr``); :func:`one_line` is what every refusal that quotes its
input passes through (trigger files, the command line's ``error: ...``).
"""

from __future__ import annotations

__all__ = ["MAX_MESSAGE_CHARS", "one_line"]

MAX_MESSAGE_CHARS = 1000
"""Longest message about a file or an input (the middle is cut to fit)."""


def one_line(message: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``message`` on one line (newlines and tabs as spaces) and at most ``limit`` characters (the middle cut)."""
    text = " ".join(str(message).split())
    if len(text) <= limit:
        return text
    keep = (limit - 40) // 2
    return f"{text[:keep]} ... [{len(text) - 2 * keep} characters omitted] ... {text[-keep:]}"
