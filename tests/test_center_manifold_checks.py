"""The center-manifold solver on plants that are not the paper's, and every check of the analysis.

Expected manifolds and reduced dynamics are derived by hand in the docstrings/comments here (or
from a known closed form / Taylor series), never from the solver.  Every analysis runs with
``use_cache=False`` or against a temporary cache directory, so nothing depends on earlier runs.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import sympy as sp

from etc_gym.plants import (
    NoCenterManifoldError,
    NonPolynomialWarning,
    NotHurwitzError,
    Plant,
    PlantError,
    PlantSpec,
    ReducedDynamicsDegenerate,
    ReducedDynamicsWarning,
    TaskDefaults,
    UncontrollableError,
    analyze,
)
from etc_gym.theory.taylor import homogeneous_part


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ETC_GYM_CACHE", str(tmp_path / "cache"))


def _spec(name, states, inputs, f, controller, half=0.5, **kw) -> PlantSpec:
    n = len(states)
    return PlantSpec(
        name=name,
        states=tuple(states),
        inputs=tuple(inputs),
        vector_field=sp.Matrix(f),
        controller=sp.Matrix(controller),
        domain_low=(-half,) * n,
        domain_high=(half,) * n,
        **kw,
    )


def _coeffs(expr, y, max_degree):
    poly = sp.Poly(sp.expand(expr), y)
    return [poly.coeff_monomial(y**d) for d in range(max_degree + 1)]


# ---------------------------------------------------------------------------------------------
# Manifolds and reduced dynamics to the requested order


def _khalil_like(a):
    """y' = y z, z' = z + u + a y^2 with u = -2 z: closed loop z' = -z + a y^2 (the classic
    textbook center-manifold example y' = yz, z' = -z + a y^2, with the input on the stable part)."""
    y, z, u = sp.symbols("y z u")
    return _spec(f"khalil_like_{abs(a.p)}_{a.q}", [y, z], [u], [y * z, z + u + a * y**2], [-2 * z])


@pytest.mark.parametrize("a", [sp.Integer(-1), sp.Rational(-1, 3)])
def test_khalil_like_series_matches_hand_recursion_to_order_8(a):
    """By hand: h = c2 y^2 + c4 y^4 + ... (even: the loop is invariant under y -> -y) solves
    h'(y) * y h(y) = -h(y) + a y^2.  Degree 2: c2 = a.  Degree 4: 2 c2^2 = -c4, so c4 = -2 a^2.
    Degree 6: (4 + 2) c2 c4 = -c6, so c6 = 12 a^3.  Degree 8: 8 c2 c6 + 4 c4^2 = -c8, so
    c8 = -(96 + 16) a^4 = -112 a^4.  Reduced: y' = y h = a y^3 - 2 a^2 y^5 + 12 a^3 y^7 - 112 a^4 y^9."""
    an = analyze(_khalil_like(a), 8, use_cache=False)
    y = an.y_symbols[0]
    assert np.allclose(an.M, np.eye(2))
    expected_h = [0, 0, a, 0, -2 * a**2, 0, 12 * a**3, 0, -112 * a**4]
    assert _coeffs(an.series.manifold(8)[0], y, 8) == expected_h  # exact rationals
    for order in (2, 4, 6):  # truncations are the same series
        assert _coeffs(an.series.manifold(order)[0], y, 8) == expected_h[: order + 1] + [0] * (8 - order)
    expected_reduced = [0, 0, 0, a, 0, -2 * a**2, 0, 12 * a**3, 0, -112 * a**4]
    assert _coeffs(an.series.reduced(9)[0], y, 9) == expected_reduced
    assert an.reduced_exponent == 3
    assert an.reduced_leading[0] == pytest.approx(float(a))
    assert an.reduced_stable


def _cosine_manifold_spec(with_exact: bool = False):
    """Closed-form, non-polynomial manifold by construction: with h(y) = 1 - cos y,
    y' = -y v,  v' = v + u + h(y) - y v h'(y),  u = -2 v.
    On v = h(y): v' = -h + h - y h h' = -y h h' = h'(y) y', so v = h(y) is invariant."""
    y, v, u = sp.symbols("y v u")
    h = 1 - sp.cos(y)
    f = [-y * v, v + u + h - y * v * sp.diff(h, y)]
    exact = (lambda ys: [1 - sp.cos(ys[0])]) if with_exact else None
    return _spec("cosine_manifold" + ("_exact" if with_exact else ""), [y, v], [u], f, [-2 * v], exact_manifold=exact)


def test_closed_form_non_polynomial_manifold_to_order_8():
    with pytest.warns(NonPolynomialWarning, match="degree 9"):
        an = analyze(_cosine_manifold_spec(), 8, use_cache=False)
    y = an.y_symbols[0]
    # Taylor series of 1 - cos y: y^2/2 - y^4/24 + y^6/720 - y^8/40320.
    expected = [0, 0, sp.Rational(1, 2), 0, -sp.Rational(1, 24), 0, sp.Rational(1, 720), 0, -sp.Rational(1, 40320)]
    assert _coeffs(an.series.manifold(8)[0], y, 8) == expected
    # Reduced: y' = -y (1 - cos y) = -y^3/2 + y^5/24 - y^7/720 + y^9/40320.
    assert _coeffs(an.series.reduced(9)[0], y, 9) == [0] + [-c for c in expected]
    assert an.reduced_exponent == 3 and an.reduced_leading[0] == pytest.approx(-0.5)
    assert not an.is_polynomial and an.taylor_degree == 9


def test_exact_manifold_is_checked_and_used_for_the_reduced_dynamics():
    with pytest.warns(NonPolynomialWarning):
        an = analyze(_cosine_manifold_spec(with_exact=True), 4, use_cache=False)
    y = an.y_symbols[0]
    assert sp.simplify(an.manifold()[0] - (1 - sp.cos(y))) == 0
    assert an.reduced_exponent == 3 and an.reduced_leading[0] == pytest.approx(-0.5)
    # A wrong "exact" manifold is rejected with the degree where eq. partial fails.
    y_, v, u = sp.symbols("y v u")
    wrong = _spec(
        "wrong_exact",
        [y_, v],
        [u],
        [-y_ * v, v + u + y_**2 - 2 * v**2],
        [-2 * v],
        exact_manifold=lambda ys: [ys[0] ** 2 + ys[0] ** 4],
    )
    with pytest.raises(PlantError, match="invariance equation .* at degree 4"):
        analyze(wrong, 4, use_cache=False)
    not_tangent = _spec(
        "not_tangent", [y_, v], [u], [-y_ * v, v + u + y_**2 - 2 * v**2], [-2 * v], exact_manifold=lambda ys: [ys[0]]
    )
    with pytest.raises(PlantError, match="h\\(0\\) = 0 and Dh\\(0\\) = 0"):
        analyze(not_tangent, 2, use_cache=False)


def test_two_dimensional_center_in_mixed_coordinates():
    """In (y1, y2, v): y1' = -y1 v, y2' = -y2 v, v' = v + u + y1^2 + y2^2 - 2 v^2, u = -2 v.
    On v = r^2 = y1^2 + y2^2: v' = -2 r^4 = 2 (y1 y1' + y2 y2'), so h = y1^2 + y2^2 exactly and
    y_i' = -y_i (y1^2 + y2^2).  The plant is given in x = S (y1, y2, v), S = [[1,0,1],[0,1,0],[0,0,1]];
    the analysis must recover M = S (its y rows are the reduced echelon basis of the center left
    eigenvectors, (1, 0, -1) and (0, 1, 0) = first rows of S^-1, and E removes the y1 coupling)."""
    x1, x2, x3, u = sp.symbols("x1 x2 x3 u")
    y1, y2, v = x1 - x3, x2, x3  # S^-1 x
    f_s = sp.Matrix([-y1 * v, -y2 * v, v + u + y1**2 + y2**2 - 2 * v**2])
    s_mat = sp.Matrix([[1, 0, 1], [0, 1, 0], [0, 0, 1]])
    spec = _spec("center_2d", [x1, x2, x3], [u], list(s_mat * f_s), [-2 * x3])
    an = analyze(spec, 6, use_cache=False)
    assert an.k == 2
    assert np.allclose(an.M, np.array(s_mat, dtype=float), atol=1e-12)
    ys = an.y_symbols
    r2 = ys[0] ** 2 + ys[1] ** 2
    for order in (2, 4, 6):
        assert sp.expand(an.series.manifold(order)[0] - r2) == 0
    reduced = an.series.reduced(7)
    assert sp.expand(reduced[0] + ys[0] * r2) == 0 and sp.expand(reduced[1] + ys[1] * r2) == 0
    assert an.reduced_exponent == 3
    assert an.reduced_stable  # y . g_3(y) = -|y|^4 < 0


def test_nilpotent_a1_homological_equation():
    """A1 = [[0, 1], [0, 0]] (A1 != 0): y1' = y2, y2' = -y1 v, v' = v + u + y1^2 + 2 y1 y2, u = -2 v.
    On v = y1^2: v' = -y1^2 + y1^2 + 2 y1 y2 = 2 y1 y1', so h = y1^2 exactly (the term - Dh A1 y
    of the homological equation is what makes the 2 y1 y2 term vanish from h)."""
    y1, y2, v, u = sp.symbols("y1 y2 v u")
    spec = _spec("nilpotent", [y1, y2, v], [u], [y2, -y1 * v, v + u + y1**2 + 2 * y1 * y2], [-2 * v])
    with pytest.warns(ReducedDynamicsWarning, match="A1 .* is not zero"):
        an = analyze(spec, 5, use_cache=False)
    assert np.allclose(an.A1, [[0, 1], [0, 0]])
    ys = an.y_symbols
    for order in (2, 3, 5):
        assert sp.expand(an.series.manifold(order)[0] - ys[0] ** 2) == 0
    reduced = an.series.reduced(6)
    assert sp.expand(reduced[0] - ys[1]) == 0 and sp.expand(reduced[1] + ys[0] ** 3) == 0
    assert an.reduced_exponent == 3 and not an.satisfies_assumption_2


def test_mip_series_at_order_8_solves_the_invariance_equation_numerically():
    """Independent check of the non-polynomial expansion: with the *exact* equations (lambdified,
    no series), the residual R(y) = v' - h'(y) y' on v = h^a(y) must be O(|y|^(N+1)): halving y
    divides it by about 2^(N+1)."""
    from etc_gym.plants.builtin.mip import mip_spec

    spec = mip_spec()
    xs = sp.Matrix(spec.states)
    rhs = spec.vector_field.xreplace(dict(zip(spec.inputs, spec.controller)))
    f = sp.lambdify([list(xs)], list(rhs), modules="mpmath")
    import mpmath

    mpmath.mp.dps = 40
    for order in (4, 8):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NonPolynomialWarning)
            an = analyze(spec, order, use_cache=False)
        y = an.y_symbols[0]
        h = an.series.manifold(order)
        h_fn = sp.lambdify(y, list(h), modules="mpmath")
        dh_fn = sp.lambdify(y, list(h.diff(y)), modules="mpmath")
        m = mpmath.matrix(an.M.tolist())
        m_inv = mpmath.inverse(m)

        def residual(value, h_fn=h_fn, dh_fn=dh_fn, m=m, m_inv=m_inv):
            value = mpmath.mpf(value)
            x = m * mpmath.matrix([value, *h_fn(value)])
            s_dot = m_inv * mpmath.matrix(f([x[i] for i in range(6)]))
            slope = dh_fn(value)
            return mpmath.norm(mpmath.matrix([s_dot[i + 1] - slope[i] * s_dot[0] for i in range(5)]))

        ratio = residual(0.02) / residual(0.01)
        slope = math.log2(float(ratio))
        assert order + 0.5 < slope < order + 1.5, (order, slope)


def test_homogeneous_part_agrees_with_sympy_series():
    t = sp.Symbol("t")
    expr = sp.exp(sp.sin(t)) / (2 + t) + sp.atanh(t / 3) * sp.cos(t) ** 2 + sp.sqrt(4 + t)
    series = sp.series(expr, t, 0, 8).removeO()
    for d in range(8):
        assert sp.simplify(homogeneous_part(expr, (t,), d) - series.coeff(t, d) * t**d) == 0


# ---------------------------------------------------------------------------------------------
# Every check raises its error, with a message that says what is wrong and what to do


def test_no_eigenvalue_on_the_imaginary_axis():
    x1, x2, u = sp.symbols("x1 x2 u")
    spec = _spec("hurwitz", [x1, x2], [u], [-x1 + x2**2, x2 + u], [-2 * x2])
    with pytest.raises(NoCenterManifoldError, match="no eigenvalue on the imaginary axis.*Hurwitz"):
        analyze(spec, use_cache=False)


def test_a_k_not_hurwitz():
    y, v, u = sp.symbols("y v u")
    spec = _spec("unstable_part", [y, v], [u], [-y * v, v + u + y**2], [-0.5 * v])  # v' = 0.5 v
    with pytest.raises(NotHurwitzError, match="A_K is not Hurwitz.*0.5.*gains"):
        analyze(spec, use_cache=False)


def test_stable_part_not_controllable():
    y, z1, z2, u = sp.symbols("y z1 z2 u")
    spec = _spec("uncontrollable", [y, z1, z2], [u], [-y * z1, z1 + u + y**2, -z2], [-2 * z1])
    with pytest.raises(UncontrollableError, match=r"\(A2, B2\) is not controllable"):
        analyze(spec, use_cache=False)


def test_center_mode_driven_by_the_input():
    y, z, u = sp.symbols("y z u")
    spec = _spec("driven_center", [y, z], [u], [y + u + z**2, -z + y**2], [-y])  # y' = z^2 at first order 0
    with pytest.raises(UncontrollableError, match="driven by the input"):
        analyze(spec, use_cache=False)


def test_reduced_dynamics_vanishing_at_the_requested_order_asks_for_more():
    """y' = -y v^2, v' = v + u + y^2, u = -2 v: h = y^2 + O(y^6), so y' = -y^5 + O(y^9).  Orders 2
    and 3 give the reduced dynamics only to degree 3 and 4: all zero."""
    y, v, u = sp.symbols("y v u")
    spec = _spec("quintic", [y, v], [u], [-y * v**2, v + u + y**2], [-2 * v])
    for order in (2, 3):
        with pytest.raises(ReducedDynamicsDegenerate, match=f"up to degree {order + 1}.*higher manifold order"):
            analyze(spec, order, use_cache=False)
    an = analyze(spec, 4, use_cache=False)
    assert an.reduced_exponent == 5 and an.reduced_leading[0] == pytest.approx(-1.0)


def test_destabilizing_reduced_dynamics_warns():
    y, v, u = sp.symbols("y v u")
    spec = _spec("unstable_center", [y, v], [u], [y * v, v + u + y**2], [-2 * v])  # y' = +y^3
    with pytest.warns(ReducedDynamicsWarning, match="not make y = 0 asymptotically stable"):
        an = analyze(spec, 2, use_cache=False)
    assert not an.reduced_stable


def test_non_polynomial_warning_names_the_order():
    y, v, u = sp.symbols("y v u")
    spec = _spec("sine", [y, v], [u], [-sp.sin(y) * v, v + u + y**2], [-2 * v])
    with pytest.warns(NonPolynomialWarning, match="Taylor series to degree 7 .* order 6"):
        analyze(spec, 6, use_cache=False)


def test_non_smooth_and_non_equilibrium_plants():
    y, v, u = sp.symbols("y v u")
    with pytest.raises(PlantError, match="not smooth at the origin"):
        analyze(_spec("kink", [y, v], [u], [-y * sp.Abs(v), v + u + y**2], [-2 * v]), use_cache=False)
    with pytest.raises(PlantError, match="no Taylor series at the origin"):
        analyze(_spec("root", [y, v], [u], [-y * v, v + u + sp.sqrt(y**2 + v**2) * y], [-2 * v]), use_cache=False)
    with pytest.raises(PlantError, match="origin must be an equilibrium"):
        analyze(_spec("offset", [y, v], [u], [-y * v + 0.1, v + u], [-2 * v]), use_cache=False)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"vector_field": None}, "vector_field must have exactly 2 entries"),
        ({"vector_field": "param"}, r"symbols \['a'\] that are neither states"),
        ({"controller": "input"}, "controller uses symbols"),
        ({"domain_low": (0.1, -1.0)}, "must contain the origin"),
        ({"domain_low": (-1.0,)}, "domain_low must have 2 entries"),
        ({"states": "not_symbols"}, "states must be sympy Symbols"),
        ({"inputs": "clash"}, "both states and inputs"),
        ({"name": "1bad name"}, "name must start with a letter"),
        ({"manifold_order": 1}, "manifold_order must be an integer of at least 2"),
        ({"lyapunov_q": ((1.0, 2.0), (0.0, 1.0))}, "symmetric"),
        ({"observation_bound": (0.1, 0.1)}, "must contain the domain"),
    ],
)
def test_plant_spec_validation(change, message):
    y, v, u, a = sp.symbols("y v u a")
    kwargs = _valid_spec(y, v, u)
    special = {
        None: sp.Matrix([-y * v]),
        "param": sp.Matrix([-a * y * v, v + u]),
        "input": sp.Matrix([-2 * v + u]),
        "not_symbols": ("y", "v"),
        "clash": (v,),
    }
    for key, value in change.items():
        kwargs[key] = special.get(value, value) if isinstance(value, (str, type(None))) and key != "name" else value
    with pytest.raises(PlantError, match=message):
        PlantSpec(**kwargs)
    PlantSpec(**{**kwargs, **_valid_defaults(y, v, u)})  # the unchanged spec is fine


def _valid_spec(y, v, u):
    """A valid plant spec's keywords (the optional settings left at their defaults)."""
    return dict(
        name="valid",
        states=(y, v),
        inputs=(u,),
        vector_field=sp.Matrix([-y * v, v + u + y**2]),
        controller=sp.Matrix([-2 * v]),
        domain_low=(-1.0, -1.0),
        domain_high=(1.0, 1.0),
    )


def _valid_defaults(y, v, u):
    return {**_valid_spec(y, v, u), "lyapunov_q": None, "observation_bound": None, "manifold_order": 4}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"s_f": 1.5}, r"s_f \(eq. sigma_sf\) must be a finite number in \(0, 1\)"),
        ({"dt": -1.0}, r"dt \[s\] must be a positive finite number"),
        ({"dt": 1.0, "horizon": 0.5}, "must be at least one check period"),
        ({"reference_sigma": 0.0}, "reference_sigma must be a positive finite number or None"),
        ({"initial_sets": {"a": [[0.0, np.nan]]}, "reference_set": "a"}, "finite"),
        ({"initial_sets": {"a": [[0.1, 0.1]]}, "reference_set": "b"}, "reference_set 'b' is not one of"),
    ],
)
def test_task_defaults_validation(kwargs, message):
    with pytest.raises(PlantError, match=message):
        TaskDefaults(**kwargs)


def test_initial_sets_must_fit_the_model():
    y, v, u = sp.symbols("y v u")
    spec = PlantSpec(**_valid_defaults(y, v, u))
    with pytest.raises(PlantError, match="outside the domain box"):
        Plant(spec, TaskDefaults(initial_sets={"far": [[2.0, 0.0]]}, reference_set="far"))
    with pytest.raises(PlantError, match=r"shape \(N, 2\)"):
        Plant(spec, TaskDefaults(initial_sets={"wide": [[0.1, 0.1, 0.1]]}, reference_set="wide"))


def test_bad_orders_are_rejected():
    y, v, u = sp.symbols("y v u")
    spec = _spec("orders", [y, v], [u], [-y * v, v + u + y**2 - 2 * v**2], [-2 * v])
    for bad in (1, 2.5, "3", True):
        with pytest.raises(PlantError, match=r"manifold order must be an integer in \[2, 30\]"):
            analyze(spec, bad)
