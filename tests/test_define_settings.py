"""The grouped settings of ``define_plant`` (``PlantDomain``, ``ModelDetails``, ``AnalysisChoices``,
``TaskChoices``): each field checked when the object is made, each one reaching the plant, the
common call short, and the old flat keywords refused with their new home."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from etc_gym.errors import EtcGymError
from etc_gym.plants import AnalysisChoices, ModelDetails, PlantDomain, PlantError, TaskChoices, define_plant

Y, Z, U = sp.symbols("y z u")
TEXTBOOK = {"states": [Y, Z], "inputs": [U], "vector_field": [Y * Z, Z + U - Y**2], "gains": [[0, -2]]}


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: PlantDomain(-0.5), "domain must be a positive finite number, got -0.5"),
        (lambda: PlantDomain(True), "domain must be a number r"),
        (lambda: PlantDomain("0.5"), "domain must be a number r"),
        (lambda: PlantDomain(0.5, yw_domain=(0.1,)), r"yw_domain must be two numbers"),
        (lambda: PlantDomain(0.5, yw_domain=(0.1, 0.0)), r"yw_domain\[1\] must be a positive finite number, got 0.0"),
        (lambda: PlantDomain(0.5, observation_bound=[1.0, float("inf")]), r"observation_bound\[1\] must be a positive"),
        (lambda: ModelDetails(parameters={"a": float("nan")}), r"parameters\['a'\] must be a finite number"),
        (lambda: ModelDetails(parameters={"2a": 1.0}), "parameter names must be identifiers"),
        (lambda: ModelDetails(state_labels="yz"), "state_labels must be a list of names"),
        (lambda: ModelDetails(description=3), "description must be text"),
        (lambda: AnalysisChoices(manifold_order=1), r"manifold_order must be an integer in \[2, 30\], got 1"),
        (lambda: AnalysisChoices(manifold_order=4.0), "manifold_order must be an integer"),
        (lambda: AnalysisChoices(exact_manifold="y**2"), "exact_manifold must be a function"),
        (lambda: AnalysisChoices(lyapunov_q=[[1.0, 0.0]]), r"lyapunov_q must be a square matrix, got shape \(1, 2\)"),
        (lambda: TaskChoices(dt=0.0), "dt must be a positive finite number, got 0.0"),
        (lambda: TaskChoices(dt=True), "dt must be a positive finite number, got True"),
        (lambda: TaskChoices(dt=0.1, horizon=0.05), "horizon .* must be at least one check period"),
        (lambda: TaskChoices(sigma=-1.0), r"sigma \(or None\) must be a positive finite number"),
        (lambda: TaskChoices(s_f=1.0), r"s_f \(eq. sigma_sf\) must be a finite number in \(0, 1\), got 1.0"),
        (lambda: TaskChoices(initial_states=[[0.1, np.nan]]), "initial_states must be a non-empty finite"),
        (lambda: TaskChoices(initial_sets={"reference": [[0.1, 0.1]]}), "the set 'reference' is made from"),
        (lambda: TaskChoices(sample_initial_state=3), "sample_initial_state must be a function"),
    ],
)
def test_each_field_is_checked_when_the_object_is_made(make, message):
    with pytest.raises(PlantError, match=message) as caught:
        make()
    assert isinstance(caught.value, EtcGymError)  # one "error:" line on the command line


def test_every_setting_reaches_the_plant():
    starts = [[0.1, 0.05], [-0.1, 0.02]]
    plant = define_plant(
        "settings_textbook",
        **TEXTBOOK,
        domain=PlantDomain(0.5, yw_domain=(0.4, 0.3), observation_bound=(1.0, 1.5)),
        model=ModelDetails(state_labels=("y", "z"), description="the textbook plant"),
        analysis=AnalysisChoices(manifold_order=6, lyapunov_q=[[2.0]]),
        task=TaskChoices(
            dt=0.05, horizon=5.0, sigma=0.1, s_f=0.25, initial_states=starts, initial_sets={"two": starts}
        ),
    )
    spec, task = plant.spec, plant.task
    assert spec.yw_domain == (0.4, 0.3) and spec.observation_bound == (1.0, 1.5)
    assert spec.state_labels == ("y", "z") and spec.description == "the textbook plant"
    assert spec.manifold_order == 6 and spec.lyapunov_q == ((2.0,),)
    assert (task.dt, task.horizon, task.reference_sigma, task.s_f) == (0.05, 5.0, 0.1, 0.25)
    np.testing.assert_array_equal(task.initial_sets["reference"], starts)
    np.testing.assert_array_equal(task.initial_sets["two"], starts)


def test_the_common_call_needs_no_settings_object():
    plant = define_plant("short_textbook", **TEXTBOOK, domain=0.5)
    assert plant.spec.domain_high == (0.5, 0.5) and plant.task.dt == 0.01 and plant.spec.manifold_order == 4
    assert PlantDomain.of(0.5) == PlantDomain(0.5)


@pytest.mark.parametrize(
    ("keyword", "home"),
    [
        ("dt", "task=TaskChoices"),
        ("manifold_order", "analysis=AnalysisChoices"),
        ("yw_domain", "domain=PlantDomain"),
        ("description", "model=ModelDetails"),
    ],
)
def test_an_old_keyword_is_refused_with_its_new_home(keyword, home):
    with pytest.raises(TypeError, match=rf"define_plant\(\): {keyword}=.* is now {home}\({keyword}=\.\.\.\)"):
        define_plant("moved_textbook", **TEXTBOOK, domain=0.5, **{keyword: 1})
    with pytest.raises(TypeError, match="unexpected keyword argument 'colour'"):
        define_plant("moved_textbook", **TEXTBOOK, domain=0.5, colour="red")
    with pytest.raises(PlantError, match="task must be a TaskChoices, got dict"):
        define_plant("moved_textbook", **TEXTBOOK, domain=0.5, task={"dt": 0.05})
