"""The registry of rules: what a rule class declares is what make_rule, the sweep and continuous
monitoring use, and a condition written once gives the same triggering function on arrays and as
compiled float code."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from etc_gym.baselines import RULES, ThresholdRule, make_rule
from etc_gym.baselines.quantities import Quantities
from etc_gym.baselines.registry import (
    MONITORING_KINDS,
    RULE_CLASSES,
    register_rule,
    rule_parameters,
    takes_rho,
    unregister_rule,
)
from etc_gym.baselines.rules import SigmaSF
from etc_gym.evaluation.fast_events import _plant_code
from etc_gym.evaluation.fast_terms import compiles
from etc_gym.experiments.sweep.grid import CERTIFIED_RULES, EXACT_SCHEDULE
from etc_gym.plants import get_plant


@pytest.fixture(scope="module")
def ex1():
    return get_plant("example1")


def test_every_rule_is_registered_under_its_own_name():
    assert set(RULES) == set(RULE_CLASSES)
    for name, cls in RULE_CLASSES.items():
        assert cls.name == name and cls.monitoring in MONITORING_KINDS


def test_the_sweeps_certified_rules_are_the_rules_that_take_rho(ex1):
    rho_rules = [name for name in CERTIFIED_RULES if name != EXACT_SCHEDULE]
    assert set(rho_rules) == {name for name, cls in RULE_CLASSES.items() if "rho" in rule_parameters(cls)}
    assert {"greedy_certified", "certified_planner", "robust_planner"} <= set(rho_rules)
    for name in rho_rules:
        assert make_rule(name, ex1, rho=0.25).rho == 0.25
    assert not takes_rho(SigmaSF)


def test_register_rule_refuses_a_taken_name_and_a_class_without_its_own_name():
    with pytest.raises(ValueError, match="taken"):

        @register_rule
        class Impostor(SigmaSF):
            name = "sigma_sf"

    with pytest.raises(ValueError, match="own name"):

        @register_rule
        class Nameless(SigmaSF):
            pass

    with pytest.raises(TypeError):
        register_rule(dict)
    assert RULE_CLASSES["sigma_sf"] is SigmaSF


@pytest.mark.parametrize(
    ("name", "compiled"),
    [("sigma_sf", True), ("trig_4_simple", True), ("imp2", True), ("remark_prop_3", True), ("trig_4", False)],
)
def test_which_threshold_rules_continuous_monitoring_compiles(ex1, name, compiled):
    assert compiles(make_rule(name, ex1)) is compiled


def test_time_triggered_is_not_a_compiled_threshold_rule(ex1):
    assert not compiles(make_rule("time_triggered", ex1, period=0.1))


@pytest.mark.parametrize("plant_name", ["example1", "example2"])
def test_a_condition_written_once_is_the_same_function_compiled(plant_name):
    """A rule of every quantity (also |x| and the time since the update): the compiled float code
    and the array path agree to rounding on random states."""

    @register_rule
    class EveryQuantity(ThresholdRule):
        name = "every_quantity_test_rule"

        def error_term(self, q: Quantities) -> Any:
            return q.hypot(q.e_y, q.e_v) + 0.5 * q.e + q.tau / 4

        def threshold_term(self, q: Quantities) -> Any:
            return self.sigma * (q.w + q.y**3) + 1e-3 * q.sqrt(q.x) - (q.y - 2.0) / 8

        def dead_zone_term(self, q: Quantities) -> Any:
            return q.x - 1e-3

    plant = get_plant(plant_name)
    try:
        rule = make_rule("every_quantity_test_rule", plant, sigma=0.1, manifold="approximate")
        assert compiles(rule)
        make = _plant_code(plant).trigger_factory(rule)
        rng = np.random.default_rng(1)
        for _ in range(20):
            x, held = rng.uniform(-0.1, 0.1, size=(2, plant.n))
            tau = float(rng.uniform(0.0, 1.0))
            g, _ = make(tuple(held.tolist()))
            expected = rule.trigger_function(x[None], held[None], np.array([tau]))[0]
            assert g(tau, *x.tolist()) == pytest.approx(expected, rel=1e-12, abs=1e-15)
    finally:
        unregister_rule("every_quantity_test_rule")


def test_sigma_bound_is_declared_by_the_rule(ex1):
    # trig_4_simple with the exact manifold has eq. trig_4_simple's bound, the others eq. sigma_sf's
    assert make_rule("trig_4_simple", ex1, sigma="bound").sigma == ex1.sigma_bound_trig_4_simple
    assert make_rule("sigma_sf", ex1, sigma="bound").sigma == ex1.sigma_bound_sigma_sf
    with pytest.raises(ValueError, match="no computed sigma bound"):
        make_rule("trig_4", ex1, sigma="bound")
