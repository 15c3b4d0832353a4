"""The observation's encoding, written once: the rows of float32 observations the step writes and
its logarithmic features (the trigger's view of the state; layout: :mod:`etc_gym.envs.observation`).

Compiled with :mod:`etc_gym.envs.step` and :mod:`etc_gym.envs.loops` into each plant's module
(:mod:`etc_gym.envs.compiled`); plain Python on floats and arrays, in the subset numba compiles.

* :func:`write_observation`: one row (the observed state, the error of the held state, the time
  since the last update; the raw features of the logarithmic entries);
* :func:`log_features`: the logarithmic entries of a batch, ``log10(feature + LOG_FLOOR)`` clipped
  to ``[LOG_LOW, LOG_HIGH]``, by :func:`log10_values`: fdlibm's logarithm in plain arithmetic, the
  same bits on every CPU.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["LOG_FLOOR", "LOG_LOW", "LOG_HIGH", "log10_values", "log_features", "write_observation"]

LOG_FLOOR = 1e-12
"""Added to the quantities of the observation's logarithmic features before ``log10``."""
LOG_LOW, LOG_HIGH = -12.0, 6.0
"""The range the logarithmic features are clipped to."""

# fdlibm's logarithm (e_log.c): the coefficients of its minimax polynomial in s^2, s = f / (2 + f)
_LG1, _LG2, _LG3 = 6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01
_LG4, _LG5, _LG6 = 2.222219843214978396e-01, 1.818357216161805012e-01, 1.531383769920937332e-01
_LG7 = 1.479819860511658591e-01
_LOG10_2_HI, _LOG10_2_LO = 3.01029995663611771306e-01, 3.69423907715893078616e-13
_INV_LN10 = 4.34294481903251816668e-01
_SQRT2 = 1.4142135623730951
_MANTISSA, _EXPONENT_ONE = 0x000FFFFFFFFFFFFF, 0x3FF0000000000000


def log10_values(values: Any, out: Any) -> None:
    """``out[i] = log10(values[i])`` for positive (or NaN) ``values``, to 2 ulp of libm's ``log10``,
    with the same bits on every CPU: fdlibm's logarithm written out in ``+ - * /`` and integer
    operations (no library call), which the compiler turns into vector instructions, eight to ten
    times faster than libm's ``log10`` (the observation's three features of every row, each step).

    ``x = m 2^e`` with ``m`` in ``[sqrt(1/2), sqrt(2))``; ``log(m)`` from fdlibm's kernel;
    ``log10(x) = e log10(2) + log(m) / ln(10)``."""
    bits = values.view(np.int64)
    count = values.shape[0]
    mantissa = np.empty(count)
    mantissa_bits = mantissa.view(np.int64)
    exponent = np.empty(count)
    for i in range(count):
        b = bits[i]
        mantissa_bits[i] = (b & _MANTISSA) | _EXPONENT_ONE
        exponent[i] = float(((b >> 52) & 0x7FF) - 1023)
    for i in range(count):
        m, e = mantissa[i], exponent[i]
        if m > _SQRT2:
            m, e = m * 0.5, e + 1.0
        f = m - 1.0
        s = f / (2.0 + f)
        z = s * s
        w = z * z
        r = z * (_LG1 + w * (_LG3 + w * (_LG5 + w * _LG7))) + w * (_LG2 + w * (_LG4 + w * _LG6))
        half_square = 0.5 * f * f
        log_m = f - (half_square - s * (half_square + r))
        x = values[i]
        out[i] = e * _LOG10_2_HI + (e * _LOG10_2_LO + log_m * _INV_LN10) if x == x else x


def log_features(raw: Any, obs: Any, first: int) -> None:
    """``obs[b, first + j] = log10(raw[b, j] + LOG_FLOOR)`` clipped to ``[LOG_LOW, LOG_HIGH]`` (NaN
    stays NaN), for the ``(B, 3)`` raw features (:func:`log10_values`, in one pass over the batch)."""
    rows = raw.shape[0]
    values = np.empty(3 * rows)
    for b in range(rows):  # the three features unrolled, no division by the width: twice as fast
        values[3 * b] = raw[b, 0] + LOG_FLOOR
        values[3 * b + 1] = raw[b, 1] + LOG_FLOOR
        values[3 * b + 2] = raw[b, 2] + LOG_FLOOR
    logs = np.empty(3 * rows)
    log10_values(values, logs)
    for b in range(rows):
        for j in range(3):
            v = logs[3 * b + j]
            obs[b, first + j] = LOG_LOW if v < LOG_LOW else (LOG_HIGH if v > LOG_HIGH else v)


def write_observation(
    obs: Any, b: int, seen: tuple, held: tuple, since_update: float, features: tuple, raw: Any
) -> None:
    """Row ``b`` of the float32 observations: the observed state, the error ``held - seen`` and the
    time since the last update (layout: :mod:`etc_gym.envs.observation`); the three features of the
    logarithmic entries go to ``raw[b]`` (:func:`log_features` writes those entries for the batch)."""
    n = len(seen)
    for i in range(n):
        obs[b, i] = seen[i]
        obs[b, n + i] = held[i] - seen[i]
    obs[b, 2 * n] = since_update
    raw[b, 0] = features[0]
    raw[b, 1] = features[1]
    raw[b, 2] = features[2]
