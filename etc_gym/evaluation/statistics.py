"""Means with 95 % bootstrap confidence intervals, and when one trigger "beats" another.

:func:`mean_ci` is the mean of a sample with a percentile-BCa bootstrap interval
(:func:`scipy.stats.bootstrap`, seeded, so every table is reproducible); :func:`separated` says
whether two intervals do not overlap.  A trigger *beats* another on a measure only where the
intervals separate (:func:`beats`); overlapping intervals are a tie, whatever the means say.
Where both triggers ran from the same starts, :func:`paired_difference_ci` (the interval of the
mean per-start difference) and :func:`beats_paired` are the sharper test; with several training
seeds of a learned trigger, :func:`paired_seeds_starts_ci` resamples both the seeds and the
(shared) starts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from etc_gym.errors import InvalidInputError

__all__ = [
    "Interval",
    "beats",
    "beats_paired",
    "mean_ci",
    "paired_difference_ci",
    "paired_seeds_starts_ci",
    "separated",
]

PAIRED_STATISTICS = ("ratio_of_means", "mean_ratio", "difference")
"""What :func:`paired_seeds_starts_ci` can estimate (see there)."""


@dataclass(frozen=True)
class Interval:
    """A mean and its confidence interval ``[low, high]`` over ``n`` samples."""

    mean: float
    low: float
    high: float
    n: int
    confidence: float = 0.95

    def __str__(self) -> str:
        if not math.isfinite(self.mean):
            return "-"
        return f"{self.mean:.4g} [{self.low:.4g}, {self.high:.4g}]"

    def to_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "low": self.low, "high": self.high, "n": self.n}


def mean_ci(
    samples: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    n_resamples: int = 9999,
    seed: int = 0,
    method: str = "BCa",
) -> Interval:
    """Mean of ``samples`` and its bootstrap confidence interval (:func:`scipy.stats.bootstrap`).

    Non-finite samples are dropped.  A constant sample (or a single one) gives the degenerate
    interval ``[mean, mean]``; an empty one NaN.

    :raises ValueError: ``confidence`` outside ``(0, 1)``.
    """
    if not 0.0 < confidence < 1.0:
        raise InvalidInputError(f"confidence must lie in (0, 1), got {confidence!r}")
    data = np.asarray(samples, dtype=float).ravel()
    data = data[np.isfinite(data)]
    if data.size == 0:
        return Interval(math.nan, math.nan, math.nan, 0, confidence)
    mean = float(data.mean())
    if data.size == 1 or np.all(data == data[0]):
        return Interval(mean, mean, mean, int(data.size), confidence)
    from scipy.stats import bootstrap  # lazy: scipy.stats costs ~0.5 s at import

    res = bootstrap(
        (data,),
        np.mean,
        confidence_level=confidence,
        n_resamples=n_resamples,
        method=method,
        rng=np.random.default_rng(seed),
    )
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (math.isfinite(low) and math.isfinite(high)):  # BCa can degenerate on tiny samples
        res = bootstrap(
            (data,),
            np.mean,
            confidence_level=confidence,
            n_resamples=n_resamples,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return Interval(mean, min(low, mean), max(high, mean), int(data.size), confidence)


def separated(a: Interval, b: Interval) -> bool:
    """True when the intervals do not overlap (either lies strictly above the other)."""
    return a.high < b.low or b.high < a.low


def beats(a: Interval, b: Interval, lower_is_better: bool = True) -> bool:
    """``a`` beats ``b``: the intervals separate and ``a`` lies on the better side."""
    if not separated(a, b):
        return False
    return a.high < b.low if lower_is_better else a.low > b.high


def paired_difference_ci(
    a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray, confidence: float = 0.95, seed: int = 0
) -> Interval:
    """Mean of ``a - b`` over paired samples (the same starts) with its bootstrap interval.

    :raises ValueError: samples of different lengths.
    """
    a_arr, b_arr = np.asarray(a, dtype=float).ravel(), np.asarray(b, dtype=float).ravel()
    if a_arr.shape != b_arr.shape:
        raise InvalidInputError(f"paired samples must have the same length, got {a_arr.size} and {b_arr.size}")
    return mean_ci(a_arr - b_arr, confidence=confidence, seed=seed)


def beats_paired(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    lower_is_better: bool = True,
    confidence: float = 0.95,
    seed: int = 0,
) -> bool:
    """``a`` beats ``b`` on paired samples: the interval of the mean difference excludes 0 on the
    better side."""
    diff = paired_difference_ci(a, b, confidence, seed)
    if not math.isfinite(diff.mean):
        return False
    return diff.high < 0 if lower_is_better else diff.low > 0


def paired_seeds_starts_ci(
    a: Sequence[Sequence[float]] | np.ndarray,
    b: Sequence[Sequence[float]] | np.ndarray,
    statistic: str = "ratio_of_means",
    confidence: float = 0.95,
    n_resamples: int = 9999,
    seed: int = 0,
) -> Interval:
    """Compare two triggers run from the same starts, ``a`` and ``b`` of shape ``(seeds, starts)``
    (a deterministic trigger: one row), with a two-level percentile bootstrap.

    Each resample draws the starts with replacement (the same draw for both: paired) and, for
    each trigger, its seeds with replacement; the interval covers both the training seeds' spread
    and the starts' sampling.  ``statistic``:

    * ``"ratio_of_means"``: mean of ``a`` over mean of ``b`` (updates per episode, a over b);
    * ``"mean_ratio"``: mean over seeds and starts of ``a / b`` start by start (``b`` averaged
      over its seeds first);
    * ``"difference"``: mean of ``a`` minus mean of ``b``.

    ``n`` of the result is the number of starts.

    :raises ValueError: arrays that are not 2-D, a different number of starts, an empty array, an
        unknown statistic or ``confidence`` outside ``(0, 1)``.
    """
    if statistic not in PAIRED_STATISTICS:
        raise InvalidInputError(f"statistic must be one of {PAIRED_STATISTICS}, got {statistic!r}")
    if not 0.0 < confidence < 1.0:
        raise InvalidInputError(f"confidence must lie in (0, 1), got {confidence!r}")
    a_arr, b_arr = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a_arr.ndim != 2 or b_arr.ndim != 2 or a_arr.shape[1] != b_arr.shape[1] or 0 in a_arr.shape + b_arr.shape:
        raise InvalidInputError(
            f"a and b must be non-empty (seeds, starts) arrays over the same starts, got {a_arr.shape} and {b_arr.shape}"
        )

    def estimate(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        # x: (..., seeds_a, starts), y: (..., seeds_b, starts) -> (...)
        if statistic == "ratio_of_means":
            return x.mean(axis=(-2, -1)) / y.mean(axis=(-2, -1))
        if statistic == "mean_ratio":
            return (x / y.mean(axis=-2, keepdims=True)).mean(axis=(-2, -1))
        return x.mean(axis=(-2, -1)) - y.mean(axis=(-2, -1))

    point = float(estimate(a_arr, b_arr))
    rng = np.random.default_rng(seed)
    (sa, n), sb = a_arr.shape, b_arr.shape[0]
    values = np.empty(n_resamples)
    chunk = 1000
    for lo in range(0, n_resamples, chunk):
        m = min(chunk, n_resamples - lo)
        starts = rng.integers(0, n, size=(m, 1, n))
        x = np.take_along_axis(a_arr[rng.integers(0, sa, size=(m, sa))], np.broadcast_to(starts, (m, sa, n)), axis=2)
        y = np.take_along_axis(b_arr[rng.integers(0, sb, size=(m, sb))], np.broadcast_to(starts, (m, sb, n)), axis=2)
        values[lo : lo + m] = estimate(x, y)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return Interval(point, math.nan, math.nan, n, confidence)
    tail = 100 * (1 - confidence) / 2
    low, high = (float(v) for v in np.percentile(values, [tail, 100 - tail]))
    return Interval(point, min(low, point), max(high, point), n, confidence)
