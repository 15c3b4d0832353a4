"""The shared value checks (etc_gym.checks) and the environment variables (etc_gym.variables)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from etc_gym.checks import integer, non_negative_number, positive_integer, positive_number, real_number, short_repr
from etc_gym.errors import InvalidInputError
from etc_gym.variables import cache_folder, check_variables, jit_threads

pytestmark = pytest.mark.faults


@pytest.mark.parametrize("value", [0.5, 1, np.float32(0.25), np.int64(3), 1e300])
def test_positive_number_accepts_and_converts(value):
    out = positive_number(value, "dt")
    assert type(out) is float and out == float(value)


@pytest.mark.parametrize("value", [0, -1.0, math.nan, math.inf, True, np.bool_(True), "1", None, 10**400, [1.0]])
def test_positive_number_refuses_with_the_name_and_the_value(value):
    with pytest.raises(InvalidInputError, match=r"^dt must be a positive finite number, got "):
        positive_number(value, "dt")


def test_bounds_are_named_and_open_bounds_excluded():
    assert real_number(0.0, "rho", minimum=0.0, maximum=1.0, high_open=True) == 0.0
    with pytest.raises(InvalidInputError, match=r"rho must be a finite number in \[0, 1\), got 1.0"):
        real_number(1.0, "rho", minimum=0.0, maximum=1.0, high_open=True)
    with pytest.raises(InvalidInputError, match=r"cost must be a number in \[0, 10\], got 11"):
        non_negative_number(11, "cost", maximum=10)
    with pytest.raises(InvalidInputError, match=r"lookahead must be a number in \(0, 10\], got 0"):
        positive_number(0, "lookahead", maximum=10)


def test_integers_refuse_floats_bools_and_out_of_range():
    assert integer(np.int32(7), "width", minimum=1, maximum=64) == 7
    for bad in (7.0, True, "7", 65, 0):
        with pytest.raises(InvalidInputError, match=r"width must be an integer in \[1, 64\]"):
            integer(bad, "width", minimum=1, maximum=64)
    with pytest.raises(InvalidInputError, match="substeps must be a positive integer"):
        positive_integer(0, "substeps")


def test_integer_bounds_are_shown_exactly():
    with pytest.raises(InvalidInputError, match=r"seed must be an integer in \[0, 4294967295\], got -1"):
        integer(-1, "seed", minimum=0, maximum=2**32 - 1)


@pytest.mark.parametrize(
    ("check", "message"),
    [
        (
            lambda: positive_number(-1, "sigma", alternatives="None or 'bound'"),
            "positive finite number or None or 'bound'",
        ),
        (lambda: non_negative_number(-1, "eta", alternatives="None"), "non-negative finite number or None"),
        (lambda: real_number(2, "rho", minimum=0, maximum=1, alternatives="None"), r"number in \[0, 1\] or None"),
        (lambda: integer(1, "order", minimum=2, alternatives="None"), "integer of at least 2 or None"),
        (lambda: positive_integer(0, "steps", alternatives="None"), "positive integer or None"),
    ],
)
def test_what_else_a_caller_accepts_is_named_in_the_message(check, message):
    with pytest.raises(InvalidInputError, match=message):
        check()


def test_long_values_are_shortened_in_messages():
    value = [0.5] * 10**6
    with pytest.raises(InvalidInputError) as caught:
        positive_number(value, "dt")
    assert len(str(caught.value)) < 300
    assert short_repr(value).endswith(f"({len(repr(value))} characters)")


def test_cache_folder_refuses_an_empty_value(monkeypatch, tmp_path):
    monkeypatch.setenv("ETC_GYM_CACHE", str(tmp_path))
    assert cache_folder() == tmp_path
    monkeypatch.setenv("ETC_GYM_CACHE", "")
    with pytest.raises(InvalidInputError, match="ETC_GYM_CACHE must name a folder"):
        check_variables()
    monkeypatch.delenv("ETC_GYM_CACHE")
    assert cache_folder().parts[-2:] == (".cache", "etc_gym")


@pytest.mark.parametrize("text", ["abc", "0", "-2", "1.5", "99999999999999999999"])
def test_jit_threads_refuses_what_is_not_a_thread_count(monkeypatch, text):
    monkeypatch.setenv("ETC_GYM_JIT_THREADS", text)
    with pytest.raises(InvalidInputError, match="ETC_GYM_JIT_THREADS must be an integer from 1"):
        jit_threads()


def test_jit_threads_default_and_value(monkeypatch):
    monkeypatch.delenv("ETC_GYM_JIT_THREADS", raising=False)
    assert jit_threads() == 1
    monkeypatch.setenv("ETC_GYM_JIT_THREADS", " 2 ")
    assert jit_threads() == 2
