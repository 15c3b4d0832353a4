"""The verdict's edges: strict breach counting, the robust planner from perturbed starts, open-loop
schedules validated on fresh perturbations, and the robustness settings' errors.

The strict count is checked against an independent count: a schedule built with the numpy oracle
(``tests/oracle.py``) by a greedy rule that holds while ``V`` grows by at most ``1e-9`` relative
(the near-boundary holds the evaluator's old tolerance hid), replayed in the environment; the
evaluator's avoidable breaches, unavoidable instants and breaches at updates must equal the
oracle's, counted at ``rtol = 0`` from the definitions.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracle import certificate as oracle_certificate
from oracle import integrate, lyapunov

from etc_gym.baselines import make_rule
from etc_gym.baselines.schedules import ScheduledTrigger
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.rollouts import Ensemble
from etc_gym.evaluation import Perturbation, check_robustness, evaluate_certified, perturbed_starts
from etc_gym.evaluation.schedule import search_certified_schedules
from etc_gym.plants import get_plant

EX1 = get_plant("example1")
LOOSE = 1e-9


def _loose_greedy_with_strict_counts(plant, x0, config):
    """The oracle's greedy rule holding while ``V_hold <= V (1 + LOOSE)``, and its strict counts:
    per start the update steps, avoidable breaches, unavoidable instants, breaches at updates."""
    cfg = config.resolved(plant)
    h, substeps = float(cfg.dt) / int(cfg.substeps), int(cfg.substeps)
    x, z = x0.copy(), x0.copy()
    rows = x0.shape[0]
    steps = [[] for _ in range(rows)]
    avoidable, unavoidable, at_updates = (np.zeros(rows, dtype=int) for _ in range(3))
    for k in range(int(cfg.max_steps)):
        cert = oracle_certificate(plant, config, x, z, 0.0, 0.0)
        held = integrate(plant, x, plant.control(z), h, substeps)
        fresh = integrate(plant, x, plant.control(x), h, substeps)
        v_hold, v_update = lyapunov(plant, held.state), lyapunov(plant, fresh.state)
        hold = ~held.failed & (v_hold <= cert["V"] + LOOSE * np.abs(cert["V"])) if k else np.zeros(rows, bool)
        unavoidable += ~cert["update_ok"] & ~cert["hold_ok"]
        avoidable += hold & (v_hold > cert["target"]) & cert["update_ok"]
        at_updates += ~hold & (v_update > cert["target"])
        for i in np.flatnonzero(~hold):
            steps[i].append(k)
        z = np.where(hold[:, None], z, x)
        x = np.where(hold[:, None], held.state, fresh.state)
    return [np.array(s) for s in steps], avoidable, unavoidable, at_updates


def test_strict_count_equals_an_independent_count_on_near_boundary_holds():
    config = EnvConfig(horizon=8.0)
    x0 = EX1.initial_set("paper")[:4]
    steps, avoidable, unavoidable, at_updates = _loose_greedy_with_strict_counts(EX1, x0, config)
    assert avoidable.sum() > 0  # the construction does hold where V grows by less than 1e-9
    result = evaluate_certified(ScheduledTrigger(EX1, steps, config), x0, plant=EX1, config=config)
    assert [e.updates for e in result.episodes] == [s.size for s in steps]
    assert [e.breaches_avoidable for e in result.episodes] == avoidable.tolist()
    assert [e.breaches_unavoidable for e in result.episodes] == unavoidable.tolist()
    assert [e.breaches_at_updates for e in result.episodes] == at_updates.tolist()
    assert result.aggregate["certificate_margin_min"] < 0  # a breach is a negative margin
    tolerant = evaluate_certified(ScheduledTrigger(EX1, steps, config), x0, plant=EX1, config=config, rtol=LOOSE)
    assert tolerant.aggregate["breaches_avoidable"] == 0  # what the old tolerance reported


def test_a_feedback_trigger_behind_the_certificate_has_a_nonnegative_margin():
    result = evaluate_certified(make_rule("greedy_certified", EX1), EX1.initial_set("paper")[:3], plant=EX1)
    assert result.aggregate["breaches_avoidable"] == 0
    assert result.aggregate["certificate_margin_min"] >= 0.0


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    start=st.integers(0, 9),
    seed=st.integers(0, 2**16),
    log_eps=st.floats(-12.0, -4.0),
)
def test_the_robust_planner_keeps_the_certificate_from_perturbed_starts(start, seed, log_eps):
    config = EnvConfig(horizon=6.0)
    planner = make_rule("robust_planner", EX1, config=config)
    x0 = EX1.initial_set("paper")[start : start + 1]
    check = check_robustness(
        planner, EX1, x0, config=config, perturbation=Perturbation(copies=2, eps=10.0**log_eps, seed=seed)
    )
    summary = check.summary()
    for name in ("perturbed", "finer"):
        assert summary[name]["breaches_avoidable"] == 0 and summary[name]["failures"] == 0, summary
    assert not check.flagged


def test_perturbed_starts_are_copies_at_the_relative_radius_start_by_start():
    x0 = EX1.initial_set("paper")[:3]
    copies = perturbed_starts(x0, Perturbation(copies=4, eps=1e-6, seed=3))
    assert copies.shape == (12, EX1.n)
    distance = np.linalg.norm(copies - np.repeat(x0, 4, axis=0), axis=1)
    np.testing.assert_allclose(distance, 1e-6 * np.repeat(np.linalg.norm(x0, axis=1), 4), rtol=1e-9)
    again = perturbed_starts(x0, Perturbation(copies=4, eps=1e-6, seed=3))
    assert np.array_equal(copies, again)  # the same seed, the same copies
    assert not np.array_equal(copies, perturbed_starts(x0, Perturbation(copies=4, eps=1e-6, seed=4)))


@pytest.fixture(scope="module")
def schedules():
    """From two paper starts of Example 1 over 25 s: the exact-model schedules and the robust ones."""
    x0 = EX1.initial_set("paper")[:2]
    budget = {"width": 4, "candidates": 32, "progress": False}
    validation = Perturbation(copies=8, eps=1e-6, finer=4, seed=11)
    exact = search_certified_schedules(EX1, x0, validation=validation, **budget)
    robust = search_certified_schedules(
        EX1, x0, robust=Ensemble(copies=4, eps=1e-4, fine_integrator=True, seed=2), validation=validation, **budget
    )
    return x0, exact, robust


@pytest.mark.slow
def test_an_exact_schedule_breaks_under_perturbation_and_is_not_reported_robust(schedules):
    _, exact, _ = schedules
    assert exact.verified  # it replays as searched from the exact starts
    assert all(not s.robust for s in exact.schedules)
    assert sum(s.validation_breaches for s in exact.schedules) > 0
    assert exact.label == "open-loop schedule (exact model)"


@pytest.mark.slow
def test_a_schedule_reported_robust_replays_clean_from_fresh_perturbations(schedules):
    x0, exact, robust = schedules
    assert robust.label == "open-loop schedule (robust)"
    reported = [i for i, s in enumerate(robust.schedules) if s.robust]
    assert reported, "no robust schedule found"
    for i in reported:  # fresh copies of yet another seed, at the validation radius, and 4 substeps
        trigger = ScheduledTrigger(EX1, [robust.schedules[i].update_steps])
        fresh = check_robustness(trigger, EX1, x0[i : i + 1], perturbation=Perturbation(copies=16, finer=4, seed=99))
        assert not fresh.flagged, fresh.summary()
    # robustness costs updates: never fewer than the exact model's schedule
    assert (robust.updates >= exact.updates).all()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: Perturbation(eps=-1e-6), "eps"),
        (lambda: Perturbation(eps=0.0), "eps"),
        (lambda: Perturbation(copies=0), "copies"),
        (lambda: Perturbation(finer=1), "finer"),
        (lambda: Perturbation(eps=float("nan")), "eps"),
        (lambda: Ensemble(copies=-1, eps=1e-6), "copies"),
        (lambda: Ensemble(copies=2, eps=0.0), "positive eps"),
        (lambda: Ensemble(eps=-1.0), "eps"),
        (lambda: make_rule("robust_planner", EX1, copies=2, eps=-1e-6), "eps"),
        (lambda: search_certified_schedules(EX1, "paper", robust="yes"), "Ensemble"),
        (
            lambda: check_robustness(make_rule("greedy_certified", EX1), EX1, EX1.initial_set("paper"), perturbation=3),
            "Perturbation",
        ),
    ],
)
def test_bad_robustness_settings_are_refused_with_what_is_allowed(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_the_robust_planner_takes_its_candidates_from_the_plant_unless_given():
    from etc_gym.plants.errors import PlantError
    from etc_gym.plants.task import TaskDefaults

    for name in ("example1", "example2", "mip"):
        plant = get_plant(name)
        assert make_rule("robust_planner", plant).candidates == plant.task.planner_candidates
        assert make_rule("robust_planner", plant, candidates=7).candidates == 7
    assert EX1.task.planner_candidates is None  # Example 1 tries every allowed instant
    with pytest.raises(PlantError, match="planner_candidates"):
        TaskDefaults(planner_candidates=0)
