"""The two-level paired bootstrap over training seeds and shared starts."""

from __future__ import annotations

import numpy as np
import pytest

from etc_gym.evaluation.statistics import mean_ci, paired_seeds_starts_ci, separated


def test_an_exact_ratio_start_by_start_gives_a_degenerate_interval_at_that_ratio():
    b = np.random.default_rng(0).uniform(10, 300, size=(1, 20))
    a = np.repeat(0.6 * b, 5, axis=0)  # five seeds, each exactly 0.6 of b on every start
    for statistic in ("ratio_of_means", "mean_ratio"):
        ci = paired_seeds_starts_ci(a, b, statistic, n_resamples=2000)
        assert ci.mean == pytest.approx(0.6) and ci.low == pytest.approx(0.6) and ci.high == pytest.approx(0.6)
    diff = paired_seeds_starts_ci(a, b, "difference", n_resamples=2000)
    assert diff.mean == pytest.approx(-0.4 * b.mean())


def test_pairing_separates_what_intervals_over_heterogeneous_starts_cannot():
    # Starts differ by an order of magnitude; a needs 10 % fewer updates than b on every start.
    rng = np.random.default_rng(1)
    b = rng.uniform(10, 300, size=(1, 20))
    a = 0.9 * b * rng.uniform(0.98, 1.02, size=(5, 20))
    unpaired_a, unpaired_b = mean_ci(a.mean(axis=0)), mean_ci(b[0])
    assert not separated(unpaired_a, unpaired_b)
    ci = paired_seeds_starts_ci(a, b, n_resamples=3000)
    assert ci.high < 1.0 and ci.low < 0.9 < ci.high


def test_intervals_cover_the_truth_about_95_percent_of_the_time():
    # a and b: independent draws of one distribution; the ratio of their means is 1 in truth.
    rng = np.random.default_rng(2)
    covered = 0
    trials = 200
    for _ in range(trials):
        b = rng.gamma(4.0, 5.0, size=(1, 30))
        a = rng.gamma(4.0, 5.0, size=(4, 30))
        ci = paired_seeds_starts_ci(a, b, "difference", n_resamples=999, seed=int(rng.integers(1 << 30)))
        covered += ci.low <= 0.0 <= ci.high
    assert 0.88 <= covered / trials <= 0.995


def test_the_same_seed_gives_the_same_interval():
    rng = np.random.default_rng(3)
    a, b = rng.uniform(1, 2, size=(3, 10)), rng.uniform(1, 2, size=(1, 10))
    assert paired_seeds_starts_ci(a, b, seed=7) == paired_seeds_starts_ci(a, b, seed=7)
    assert paired_seeds_starts_ci(a, b, seed=7) != paired_seeds_starts_ci(a, b, seed=8)


@pytest.mark.parametrize(
    ("a", "b", "kwargs", "match"),
    [
        (np.ones((2, 3)), np.ones((1, 4)), {}, "same starts"),
        (np.ones(3), np.ones((1, 3)), {}, "same starts"),
        (np.ones((0, 3)), np.ones((1, 3)), {}, "non-empty"),
        (np.ones((2, 3)), np.ones((1, 3)), {"statistic": "median"}, "statistic must be one of"),
        (np.ones((2, 3)), np.ones((1, 3)), {"confidence": 1.5}, "confidence"),
    ],
)
def test_bad_input_is_refused(a, b, kwargs, match):
    with pytest.raises(ValueError, match=match):
        paired_seeds_starts_ci(a, b, **kwargs)


def test_the_certified_table_s_verdicts_pair_the_starts():
    from types import SimpleNamespace

    from etc_gym.experiments.certified import CertifiedComparison, CertifiedRow

    rng = np.random.default_rng(4)
    base = rng.uniform(10, 300, size=20)
    updates = {"a": 0.9 * base, "b": base}
    results, rows = {}, []
    for name, values in updates.items():
        episodes = [SimpleNamespace(updates=float(u), deviation=0.05) for u in values]
        results[name] = SimpleNamespace(episodes=episodes)
        rows.append(CertifiedRow(name, {}, mean_ci(values), mean_ci([0.05] * 20), mean_ci([1.0] * 20), 0, 0, 0, 20))
    assert not separated(rows[0].updates, rows[1].updates)  # unpaired: a tie
    paired = CertifiedComparison("p", 0.0, 0.01, 1.0, rows, results)
    assert paired.verdict("a", "b", "updates") == "+" and paired.verdict("b", "a", "updates") == "-"
    assert paired.verdict("a", "b", "deviation") == "="
    assert CertifiedComparison("p", 0.0, 0.01, 1.0, rows, {}).verdict("a", "b", "updates") == "="
    assert "vs a (upd/D)" in paired.table(focus="a") and paired.table(focus="b").splitlines()[2].endswith("-/=")
