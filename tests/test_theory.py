"""Theory values of the three plants, derived independently in each test.

The expected numbers come from the paper's printed formulas or from hand derivations written
out here, never from the library's own output.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp
from scipy.integrate import solve_ivp

from etc_gym.plants import get_plant
from etc_gym.plants.builtin.mip import MIP_CONSTANTS, PART_CONTROL_GAINS, pose_to_state
from etc_gym.plants.registry import BUILTIN_PLANTS
from etc_gym.theory.bounds import tau1_bound, tau3_bound


def _poly_coeffs(expr: sp.Expr, y: sp.Symbol, max_degree: int) -> list[float]:
    poly = sp.Poly(sp.expand(expr), y)
    return [float(poly.coeff_monomial(y**d)) for d in range(max_degree + 1)]


# ---------------------------------------------------------------------------------------------
# E (eq. finde) and P (Lyapunov) solve their equations, on every plant


@pytest.mark.parametrize("name", list(BUILTIN_PLANTS))
def test_e_solves_sylvester_and_p_solves_lyapunov(name):
    a = get_plant(name).analysis
    residual_e = a.A_K @ a.E - a.E @ a.A1 + a.A21 + a.B2 @ a.K12
    assert np.max(np.abs(residual_e)) < 1e-10
    residual_p = a.A_K.T @ a.P + a.P @ a.A_K + a.Q
    assert np.max(np.abs(residual_p)) < 1e-10
    assert np.allclose(a.P, a.P.T)
    assert np.min(np.linalg.eigvalsh(a.P)) > 0
    # In (y; v) the closed-loop linearization is block diagonal diag(A1, A_K) (the point of E).
    lin_yv = a.M_inv @ (a.A + a.B @ a.K) @ a.M
    k = a.k
    assert np.max(np.abs(lin_yv[k:, :k])) < 1e-10
    assert np.max(np.abs(lin_yv[:k, k:])) < 1e-10
    assert np.allclose(lin_yv[k:, k:], a.A_K)


def test_example1_theory_numbers():
    plant = get_plant("example1")
    a = plant.analysis
    # A_K = 1 + (-2) = -1; with Q = 2, P solves -2 P = -2 -> P = 1 (the paper's V = |y| + |w|).
    assert a.A_K == pytest.approx(np.array([[-1.0]]))
    assert a.P == pytest.approx(np.array([[1.0]]))
    assert np.allclose(a.E, 0.0)
    # sigma_sf: (1 - s_f) lmin(Q) / (2 |P B2 K1|) sqrt(lmin P / lmax P) = (1/4) * 2 / (2 * 2) = 1/8.
    assert plant.sigma_bound_sigma_sf == pytest.approx(1 / 8, rel=1e-12)
    # trig_4_simple: lmin(Q) / (4 |P B K1|) = 2 / 8 = 1/4.
    assert plant.sigma_bound_trig_4_simple == pytest.approx(1 / 4, rel=1e-12)
    assert plant.reference_sigma <= plant.sigma_bound_sigma_sf


def test_example1_exact_manifold_from_the_series_solver():
    """Solving eq. partial to order 8 gives v = y^2 with every higher coefficient zero."""
    from etc_gym.plants import analyze
    from etc_gym.plants.builtin.example1 import example1_spec

    a = analyze(example1_spec(), 8)
    y = a.y_symbols[0]
    h = a.series.manifold(8)[0]
    assert _poly_coeffs(h, y, 8) == [0, 0, 1, 0, 0, 0, 0, 0, 0]
    # reduced dynamics y' = -y v on v = y^2 is exactly -y^3
    assert sp.expand(a.series.reduced(9)[0] + y**3) == 0
    assert a.reduced_exponent == 3


def test_example2_manifold_matches_paper_and_reduced_dynamics_to_order_7():
    from etc_gym.plants import analyze
    from etc_gym.plants.builtin.example2 import example2_spec

    a = analyze(example2_spec(), 7)
    y = a.y_symbols[0]
    # The paper's h^a_1, h^a_2, h^a_3 (Example 2 revisited).
    h1 = sp.Matrix([y**2, -(y**2)])
    h2 = sp.Matrix([y**2, -(y**2) - 10 * y**4])
    h3 = sp.Matrix([y**2 - 200 * y**6, -(y**2) - 10 * y**4 - 80 * y**6])
    for order, expected in [(2, h1), (3, h1), (4, h2), (5, h2), (6, h3), (7, h3)]:
        assert sp.simplify(a.series.manifold(order) - expected) == sp.zeros(2, 1), order
    # Degree 7 of h vanishes: the closed loop is invariant under y -> -y, so h is even.
    # Reduced dynamics by hand from h^a_3: y' = -y (z1 - 4 z2) = -y (5 y^2 + 40 y^4 + 120 y^6).
    expected_reduced = -5 * y**3 - 40 * y**5 - 120 * y**7
    assert sp.expand(a.series.reduced(7)[0] - expected_reduced) == 0
    assert a.reduced_exponent == 3
    assert a.reduced_leading[0] == pytest.approx(-5.0)


def test_example2_sigma_bound_and_poles():
    a = get_plant("example2").analysis
    a_k = np.array([[0.0, 1.0], [-1.0, -1.0]])  # [[0,1],[-2,3]] + [0;1][1 -4]
    assert np.allclose(a.A_K, a_k)
    poles = np.sort_complex(np.linalg.eigvals(a.A_K))
    assert np.allclose(poles, [-0.5 - math.sqrt(3) / 2 * 1j, -0.5 + math.sqrt(3) / 2 * 1j])
    # P for Q = I by hand: A_K^T P + P A_K = -I gives P = [[1.5, 0.5], [0.5, 1.0]].
    p_hand = np.array([[1.5, 0.5], [0.5, 1.0]])
    assert np.allclose(a.P, p_hand)
    eig = np.linalg.eigvalsh(p_hand)
    b2k1 = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, -4.0]])
    expected = 0.5 * 1.0 / (2 * np.linalg.norm(p_hand @ b2k1[:, 1:], 2)) * math.sqrt(eig[0] / eig[1])
    assert get_plant("example2").sigma_bound_sigma_sf == pytest.approx(expected, rel=1e-12)
    assert get_plant("example2").reference_sigma <= expected


# ---------------------------------------------------------------------------------------------
# The MIP robot (REFERENCE.md section 3)


def _mip_linear_coefficients() -> dict[str, float]:
    """a1..a5 of eq. lin_model1 by hand from the Lagrange equations at the origin."""
    c = MIP_CONSTANTS
    m1 = 2 * (c["b2"] * c["b3"] - c["b5"] ** 2)
    m2 = c["b4"]
    return {
        "a1": 2 * c["b3"] * c["b5"] * c["a_g"] / m1,  # 2 b3 b5 a_g sin(x3) / m1 -> x3 coefficient
        "a2": -2 * c["b5"] ** 2 * c["a_g"] / m1,  # sin(2 x3) (-b5^2 a_g) / m1 -> 2 x3
        "a3": -2 * (c["b3"] * c["r"] + c["b5"]) / (c["r"] * m1),
        "a4": 2 * (c["b2"] + c["b5"] * c["r"]) / (c["r"] * m1),
        "a5": c["b"] / (c["r"] * m2),
    }


def test_mip_linearization_matches_reference():
    a = get_plant("mip").analysis
    hand = _mip_linear_coefficients()
    reference = {"a1": 31.66764, "a2": -3.84285, "a3": -6.07301, "a4": 1.35172, "a5": 4.66563}
    for key in reference:
        assert hand[key] == pytest.approx(reference[key], rel=1e-5), key  # constants have 6-7 digits
    assert a.A[3, 2] == pytest.approx(hand["a1"], rel=1e-12)
    assert a.A[4, 2] == pytest.approx(hand["a2"], rel=1e-12)
    assert a.B[3, 0] == pytest.approx(hand["a3"], rel=1e-12)
    assert a.B[4, 0] == pytest.approx(hand["a4"], rel=1e-12)
    assert a.B[5, 1] == pytest.approx(hand["a5"], rel=1e-12)
    # x1 is uncontrollable: its row of A and B is zero; x2' = x5, x3' = x4.
    assert np.all(a.A[0] == 0) and np.all(a.B[0] == 0)
    assert a.A[1, 4] == pytest.approx(1.0) and a.A[2, 3] == pytest.approx(1.0)


def test_mip_closed_loop_eigenvalues_and_coordinates():
    a = get_plant("mip").analysis
    eig = np.sort_complex(a.closed_loop_eigenvalues)
    expected = np.sort_complex(np.array([-2 + 0.5j, -2 - 0.5j, -1, -0.9, -0.5, 0]))
    assert np.allclose(eig, expected, atol=5e-3)  # gains are printed to 4 digits
    # y = x1 and z = (x2..x6): T is the identity, E = [0 0 0 0 -k22/k21] (paper, after cis).
    assert np.allclose(a.T, np.eye(6))
    k21, k22 = -PART_CONTROL_GAINS[1, 5], -PART_CONTROL_GAINS[1, 0]
    assert np.allclose(a.E.ravel(), [0, 0, 0, 0, -k22 / k21])
    # K12 + E K11 = 0 (Assumption 2's structure K1 = [0 K11]).
    assert np.allclose(a.K1[:, :1], 0.0, atol=1e-12)


def test_mip_center_manifold_structure_and_constants():
    """h^a(p1) = (c1 p1^2, 0, 0, -c2 p1^2, c3 p1^3) with c1, c2, c3 of eq. cis."""
    a = get_plant("mip").analysis
    c = MIP_CONSTANTS
    k11, k14 = -PART_CONTROL_GAINS[0, 1], -PART_CONTROL_GAINS[0, 4]  # u1 = -K1 [x2 x3 x4 x5]
    k21, k22 = -PART_CONTROL_GAINS[1, 5], -PART_CONTROL_GAINS[1, 0]  # u2 = -K2 [x6 x1]
    c1 = k14 * k22 / (k11 * k21)
    c2 = k22 / k21
    c3 = -c["b4"] * k14 * k22**3 * c["r"] / (k11 * k21**4 * c["b"])
    assert c1 == pytest.approx(1.97159, rel=1e-5) and c2 == pytest.approx(0.5)
    y = a.y_symbols[0]
    h = a.series.manifold(3)
    coeffs = [_poly_coeffs(h[i], y, 3) for i in range(5)]
    assert coeffs[0] == pytest.approx([0, 0, c1, 0], abs=1e-9)
    assert coeffs[1] == pytest.approx([0, 0, 0, 0], abs=1e-12)
    assert coeffs[2] == pytest.approx([0, 0, 0, 0], abs=1e-12)
    assert coeffs[3] == pytest.approx([0, 0, -c2, 0], abs=1e-9)
    assert coeffs[4] == pytest.approx([0, 0, 0, c3], rel=1e-9, abs=1e-12)
    # Reduced dynamics: p1' = atanh(x2) x6 (1 - x1^2) on the manifold = -c1 c2 p1^3 + O(p1^5)
    reduced = _poly_coeffs(a.series.reduced(4)[0], y, 4)
    assert reduced == pytest.approx([0, 0, 0, -c1 * c2, 0], abs=1e-9)
    assert a.reduced_exponent == 3


def test_mip_continuous_control_settles_along_the_manifold():
    """REFERENCE.md: from (2, 2, pi/2), x2 is near 1e-4 after 50 s and x1 about 7e-3 at 200 s."""
    plant = get_plant("mip")
    x0 = pose_to_state(2.0, 2.0, math.pi / 2)

    def rhs(_t, x):
        return plant.vector_field(x[None], plant.control(x[None]))[0]

    sol = solve_ivp(rhs, (0, 200), x0, method="LSODA", rtol=1e-9, atol=1e-12, t_eval=[50.0, 200.0])
    x50, x200 = sol.y[:, 0], sol.y[:, 1]
    assert 2e-5 < abs(x50[1]) < 5e-4
    assert 3e-3 < abs(x200[0]) < 1.5e-2
    # on the manifold: x2 tracks c1 x1^2 at 200 s
    c1 = float(plant.analysis.series.parts[2][0].subs(plant.analysis.y_symbols[0], 1))
    assert x200[1] == pytest.approx(c1 * x200[0] ** 2, rel=0.05)


# ---------------------------------------------------------------------------------------------
# Inter-event lower bounds


def test_tau1_matches_closed_form_when_b_is_real():
    a1, a2, a3, a4, sigma = 2.0, 0.5, 0.25, 3.0, 0.1
    b = math.sqrt(4 * a1 * a4 - (a2 + a3) ** 2)
    closed = 2 / b * (math.atan((2 * a4 * sigma + a2 + a3) / b) - math.atan((a2 + a3) / b))
    assert tau1_bound(sigma, a1, a2, a3, a4) == pytest.approx(closed, rel=1e-10)


def test_tau3_solves_the_comparison_equation():
    sigma, r1, delta_yw, lipschitz, p = 0.05, 0.01, 0.3, 4.0, 3
    tau = tau3_bound(sigma, r1, delta_yw, lipschitz, p)
    delta = lipschitz * delta_yw
    sigma_l = sigma * (r1 + r1 ** (p + 1))
    assert delta / lipschitz * (math.exp(lipschitz * tau) - 1) == pytest.approx(sigma_l, rel=1e-12)
