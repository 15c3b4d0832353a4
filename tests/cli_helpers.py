"""The command-line test helpers shared by test files (the ``cli`` fixture is in conftest.py)."""

from __future__ import annotations


def assert_user_error(result: tuple[int, str, str], *fragments: str) -> None:
    """A user error: exit code 2, ``error: ...`` on stderr, no traceback, every fragment named."""
    code, out, err = result
    assert code == 2, (code, err[-2000:])
    assert err.startswith("error: "), err
    assert "Traceback" not in err and "Traceback" not in out
    for fragment in fragments:
        assert fragment in err, (fragment, err)
