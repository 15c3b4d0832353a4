"""LISS constants and inter-event bounds of Example 1, against a hand derivation.

By hand from eq. example_1_origin with u = -2 (v + e_v) and w = v - y^2:
    y' = -y^3 - y w                      ->  N_1 = -y w
    w' = -w - 2 e_v - 2 w (w + y^2)      ->  N_2 = -2 w (w + y^2)
(the paper's eq. ex1er prints -w (w + y^2), dropping the factor 2 that its eq. ref_ydot has).
On S_1 = {|y| <= 1/sqrt(6), |w| <= 1/6}: sup |N_1|/|w| = 1/sqrt(6), sup |N_2|/|w| = 2/3.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from etc_gym.baselines.liss import estimate_liss_constants, inter_event_bounds, perturbations
from etc_gym.plants import get_plant


def test_example1_perturbations_match_hand_derivation():
    plant = get_plant("example1")
    rng = np.random.default_rng(0)
    y = rng.uniform(-0.4, 0.4, size=(1000, 1))
    w = rng.uniform(-0.16, 0.16, size=(1000, 1))
    e_v = rng.uniform(-0.01, 0.01, size=(1000, 1))
    n1, n2, ydot, wdot = perturbations(plant, y, w, np.zeros_like(y), e_v)
    assert np.allclose(n1, -y * w, atol=1e-14)
    assert np.allclose(n2, -2 * w * (w + y**2), atol=1e-14)
    assert np.allclose(wdot, -w - 2 * e_v - 2 * w * (w + y**2), atol=1e-14)


def test_example1_constants_on_s1():
    plant = get_plant("example1")
    c = estimate_liss_constants(plant, y_max=1 / math.sqrt(6), w_max=1 / 6, e_max=1e-9, samples=100_000, seed=1)
    # sup over the box of |y| and of 2 |w + y^2|: 1/sqrt(6) and 2 (1/6 + 1/6) = 2/3
    assert c.k1 == pytest.approx(1 / math.sqrt(6), rel=1e-2) and c.k1 <= 1 / math.sqrt(6) + 1e-12
    assert c.k2 == pytest.approx(2 / 3, rel=2e-2) and c.k2 <= 2 / 3 + 1e-12
    assert c.k5 == pytest.approx(1.0) and c.k6 == pytest.approx(1.0)  # g_1 = -y^3 exactly
    assert c.k8 == pytest.approx(2.0)  # Dh = 2 y


def test_example1_tau1_from_the_proof():
    plant = get_plant("example1")
    k1, k2, delta, p, sigma = 1 / math.sqrt(6), 2 / 3, 1 / 6, 3, 1 / 16
    c = estimate_liss_constants(plant, y_max=1 / math.sqrt(6), w_max=1 / 6, samples=2000, seed=2)
    exact = type(c)(**{**c.as_dict(), "k1": k1, "k2": k2, "k5": 1.0, "k8": 2.0})
    bounds = inter_event_bounds(plant, sigma, exact, delta_yw=delta)
    # |A_c| = |A_K| = 1, |B2 K11| = 2
    a1 = max(1 + k2 + 2 * k1 * delta, 2 * 1.0)
    a2 = 2 + k2 + delta * k1 * 2
    a3 = max(1 + k2 + (p + 1) * delta**p * k1, delta ** (p - 1))
    a4 = 2 + k2 + (p + 1) * delta**p * k1
    assert bounds["a1"] == pytest.approx(a1) and bounds["a4"] == pytest.approx(a4)
    b2 = 4 * a1 * a4 - (a2 + a3) ** 2
    if b2 > 0:
        b = math.sqrt(b2)
        closed = 2 / b * (math.atan((2 * a4 * sigma + a2 + a3) / b) - math.atan((a2 + a3) / b))
    else:  # real roots: partial fractions
        r = math.sqrt(-b2)
        lo, hi = (-(a2 + a3) - r) / (2 * a4), (-(a2 + a3) + r) / (2 * a4)
        closed = math.log(((sigma - hi) * (0 - lo)) / ((sigma - lo) * (0 - hi))) / (a4 * (hi - lo))
    assert bounds["tau1"] == pytest.approx(closed, rel=1e-9)
    # the bound is below the paper's observed MIETs of 30.3 ms, as a lower bound must be
    assert 0 < bounds["tau1"] < 0.0303


def test_bad_region_is_rejected():
    with pytest.raises(ValueError, match="y_max > 0"):
        estimate_liss_constants(get_plant("example1"), y_max=0.0, w_max=0.1)
    with pytest.raises(ValueError, match="coordinates must be 'w' or 'v'"):
        estimate_liss_constants(get_plant("example1"), coordinates="z")
