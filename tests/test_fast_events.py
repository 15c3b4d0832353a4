"""The fast continuous-monitoring solver against the solve_ivp reference (``simulate_exact``).

Both replay DOP853 with the same step sequence, so event times agree far below the 1e-9 s
tolerance asserted here; counts (events, grid samples, V growth, failures, truncation) agree
exactly.  Horizons are short to keep the suite fast; the reproduction runs the full ones.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import sympy as sp

from etc_gym.baselines import make_rule
from etc_gym.evaluation import evaluate_exact, fast_events
from etc_gym.evaluation.continuous import SOLVERS, simulate_exact
from etc_gym.plants import AnalysisChoices, TaskChoices, define_plant, get_plant

T_TOL = 1e-9


@pytest.fixture(scope="module")
def plants():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {name: get_plant(name) for name in ("example1", "example2", "mip")}


def both(rule, plant, x0, horizon, **kw):
    ref = simulate_exact(rule, plant, x0, horizon, solver="solve_ivp", **kw)
    fast = simulate_exact(rule, plant, x0, horizon, **kw)
    return ref, fast


def assert_same(a, b, t_tol=T_TOL):
    assert len(b.event_times) == len(a.event_times)
    np.testing.assert_allclose(b.event_times, a.event_times, rtol=0, atol=t_tol)
    assert b.failed == a.failed
    assert b.duration == pytest.approx(a.duration, abs=t_tol)
    assert b.cost == pytest.approx(a.cost, rel=1e-8, abs=1e-300)
    np.testing.assert_allclose(b.final_state, a.final_state, rtol=0, atol=1e-8)
    assert b.violations == a.violations
    assert b.steps == a.steps
    assert b.truncated_by_max_events == a.truncated_by_max_events


def test_example1_paper_starts(plants):
    """The paper's ten starts, 6 s (the reproduction's 25 s agree to ~5e-12 s too)."""
    plant = plants["example1"]
    rule = make_rule("sigma_sf", plant, manifold="exact")
    worst = 0.0
    for x0 in plant.initial_set("paper"):
        a, b = both(rule, plant, x0, 6.0)
        assert len(a.event_times) > 50
        assert_same(a, b)
        worst = max(worst, float(np.max(np.abs(a.event_times - b.event_times))))
    assert worst < T_TOL


def test_example2_approximate_order2(plants):
    plant = plants["example2"]
    rule = make_rule("sigma_sf", plant, manifold="approximate", order=2)
    for x0 in plant.initial_set("paper_p1")[::3]:
        assert_same(*both(rule, plant, x0, 4.0))


def test_mip_short_run(plants):
    plant = plants["mip"]
    rule = make_rule("sigma_sf", plant)
    a, b = both(rule, plant, plant.initial_set("paper")[0], 0.5)
    assert len(a.event_times) > 500
    assert_same(a, b)


@pytest.mark.parametrize("plant_name, horizon", [("example1", 3.0), ("mip", 0.3)])
@pytest.mark.parametrize("rule_name, params", [("time_triggered", {"period": 0.01}), ("always", {}), ("never", {})])
def test_periodic_continuous_never(plants, plant_name, horizon, rule_name, params):
    plant = plants[plant_name]
    rule = make_rule(rule_name, plant, **params)
    a, b = both(rule, plant, plant.initial_set("paper")[0], horizon, record_trajectory=True)
    assert_same(a, b)
    for key in ("time", "state", "held_state"):
        np.testing.assert_allclose(b.trajectory[key], a.trajectory[key], rtol=0, atol=1e-10)


def test_mip_never_leaves_domain(plants):
    plant = plants["mip"]
    a, b = both(make_rule("never", plant), plant, plant.initial_set("paper")[0], 3.0)
    assert a.failed and b.failed
    assert_same(a, b)


@pytest.mark.parametrize(
    "rule_name, params",
    [
        ("trig_4_simple", {}),
        ("trig_4_simple", {"manifold": "v"}),
        ("imp2", {}),
        ("remark_prop_3", {}),
        ("sigma_sf", {"manifold": "v"}),  # dead zone
        ("trig_4", {"sigma": 0.5}),  # not generated: rule.trigger_function on arrays
    ],
)
def test_other_rules_example1(plants, rule_name, params):
    plant = plants["example1"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rule = make_rule(rule_name, plant, **params)
    assert_same(*both(rule, plant, plant.initial_set("paper")[3], 1.5))


def test_max_events_truncates_alike(plants):
    plant = plants["mip"]
    rule = make_rule("sigma_sf", plant)
    a, b = both(rule, plant, plant.initial_set("paper")[0], 2.0, max_events=50)
    assert b.truncated_by_max_events and len(b.event_times) == 51
    assert_same(a, b)


def _user_plant(name, trig):
    y, z, u = sp.symbols("y z u")
    field = [y * z, z + u - (sp.sin(y) ** 2 if trig else y**2)]
    return define_plant(
        name,
        states=[y, z],
        inputs=[u],
        vector_field=field,
        gains=[[0, -2]],
        domain=0.5,
        analysis=AnalysisChoices(manifold_order=6),
        task=TaskChoices(dt=0.05, horizon=5.0),
    )


@pytest.mark.parametrize("trig", [False, True])
def test_user_plant(trig):
    """A plant from define_plant (polynomial, and with sin: numpy ufuncs become math functions)."""
    plant = _user_plant(f"fast_events_user_{int(trig)}", trig)
    x0 = np.array([0.3, 0.1])
    for rule_name, params in (("sigma_sf", {}), ("trig_4_simple", {}), ("time_triggered", {"period": 0.05})):
        rule = make_rule(rule_name, plant, sigma=0.2, **params) if rule_name != "time_triggered" else None
        rule = rule or make_rule(rule_name, plant, **params)
        a, b = both(rule, plant, x0, 3.0)
        assert len(a.event_times) > 3
        assert_same(a, b)


def test_evaluate_exact_solvers_agree(plants):
    plant = plants["example1"]
    rule = make_rule("sigma_sf", plant)
    x0 = plant.initial_set("paper")[:2]
    a = evaluate_exact(rule, x0, horizon=2.0, solver="solve_ivp")
    b = evaluate_exact(rule, x0, horizon=2.0)
    assert b.settings["solver"] == "fast" and a.settings["solver"] == "solve_ivp"
    for key in ("updates", "violations", "failures", "steps"):
        assert b.aggregate[key] == a.aggregate[key]
    assert b.aggregate["inter_event_min"] == pytest.approx(a.aggregate["inter_event_min"], abs=T_TOL)
    assert b.aggregate["cost_ratio_mean"] == pytest.approx(a.aggregate["cost_ratio_mean"], rel=1e-8)


def test_unknown_solver_rejected(plants):
    plant = plants["example1"]
    assert SOLVERS == ("fast", "solve_ivp")
    with pytest.raises(ValueError, match="solver"):
        simulate_exact(make_rule("sigma_sf", plant), plant, plant.initial_set("paper")[0], 0.1, solver="rk4")


def test_generated_code_uses_public_kernel_source(plants):
    """The solver builds on PlantKernels.scalar_source / manifold_function_name, cached per plant."""
    plant = plants["example2"]
    code = fast_events._plant_code(plant)
    assert fast_events._plant_code(plant) is code
    name = plant.kernels.manifold_function_name(4)
    assert any(line.startswith(f"def {name}(") for line in plant.kernels.scalar_source().lines)
    assert "_f" in code.ns and code.ns["_numpy_sqrt"] is __import__("math").sqrt
