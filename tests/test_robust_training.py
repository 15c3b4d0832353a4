"""Robust training: every training episode under a scenario drawn at random.

The mixture env's draws follow the seed and really are scenarios (not the nominal model); the
same seed gives the same run; resume refuses another scenario set; the sweep's trial id changes
with it (and nominal ids do not change); bad input names what is allowed.
"""

from __future__ import annotations

import json
import warnings
from collections import Counter

import numpy as np
import pytest
from cli_helpers import assert_user_error

from etc_gym.agents import ResumeError, get_hyperparams, train_trigger
from etc_gym.agents.envs import make_training_env
from etc_gym.agents.scenario_mixture import (
    MISMATCH_LEVELS,
    ScenarioMixtureVecEnv,
    check_training_scenarios,
    robust_scenarios,
)
from etc_gym.agents.train_settings import QUIET, TrainSettings
from etc_gym.envs.sb3_adapter import make_sb3_vec_env
from etc_gym.envs.scenario import NAMED_SCENARIOS, named_scenario
from etc_gym.experiments.sweep import Trial, expand_grid
from etc_gym.plants import get_plant

EXAMPLE1 = get_plant("example1")
MIP = get_plant("mip")
SETTINGS = {"dt": 0.015, "horizon": 0.3, "update_cost": 0.01}  # 20-step episodes: many draws quickly


def roll(venv, steps: int, seed: int = 0) -> tuple[np.ndarray, list]:
    """Observations of ``steps`` steps under random actions (a fixed stream), and the draws."""
    rng = np.random.default_rng(seed)
    obs = [venv.reset()]
    for _ in range(steps):
        obs.append(venv.step(rng.integers(0, 2, venv.num_envs))[0])
    return np.array(obs), list(venv.draws)


def test_draws_follow_the_seed_and_cover_the_scenarios_with_random_magnitudes():
    names = robust_scenarios(EXAMPLE1)
    assert names == ("nominal", "disturbed", "noisy", "delayed", "lossy")  # Example 1 has no parameters
    obs_a, draws_a = roll(ScenarioMixtureVecEnv(EXAMPLE1, 4, names, seed=3, **SETTINGS), 200)
    obs_b, draws_b = roll(ScenarioMixtureVecEnv(EXAMPLE1, 4, names, seed=3, **SETTINGS), 200)
    obs_c, draws_c = roll(ScenarioMixtureVecEnv(EXAMPLE1, 4, names, seed=4, **SETTINGS), 200)
    assert np.array_equal(obs_a, obs_b) and draws_a == draws_b  # same seed, same run
    assert [(d.name, d.fraction) for d in draws_a] != [(d.name, d.fraction) for d in draws_c]
    assert not np.array_equal(obs_a, obs_c)
    assert len(draws_a) >= 4 * 10  # a new draw at every episode's end (20-step episodes)
    counts = Counter(d.name for d in draws_a)
    assert set(counts) == set(names)
    fractions = [d.fraction for d in draws_a if d.name in ("disturbed", "noisy", "lossy")]
    assert 0.0 <= min(fractions) < 0.5 < max(fractions) <= 1.0  # magnitudes spread over [0, named]
    named = {n: named_scenario(n, EXAMPLE1) for n in names}
    for d in draws_a:
        if d.name == "disturbed":
            assert d.scenario.disturbance == "piecewise_constant"
            assert d.scenario.disturbance_amplitude == pytest.approx(
                d.fraction * named["disturbed"].disturbance_amplitude
            )
        if d.name == "lossy":
            assert d.scenario.loss_probability == pytest.approx(d.fraction * 0.2)
        if d.name == "delayed":  # on the grid of the finer integration step, at most the named delay
            assert d.substeps == 10 and d.scenario.delay <= named["delayed"].delay + 1e-12
        if d.name == "nominal":
            assert d.scenario.is_nominal


def test_mixture_episodes_are_the_drawn_scenarios_not_the_nominal_model():
    """A slot's episode equals a single env built with the drawn scenario and the drawn env seed."""
    mix = ScenarioMixtureVecEnv(EXAMPLE1, 2, ("disturbed",), seed=0, **SETTINGS)
    first = mix.reset()
    draw = mix.draws[0]
    assert draw.scenario.disturbed
    own = make_sb3_vec_env(EXAMPLE1, 1, scenario=draw.scenario, **SETTINGS)
    own.seed(draw.env_seed)
    nominal = make_sb3_vec_env(EXAMPLE1, 1, **SETTINGS)
    nominal.seed(draw.env_seed)
    assert np.array_equal(own.reset()[0], first[0]) and np.array_equal(nominal.reset()[0], first[0])
    hold = np.zeros(2, dtype=np.int64)
    for _ in range(15):
        mixed = mix.step(hold)[0][0]
        ours = own.step(hold[:1])[0][0]
        theirs = nominal.step(hold[:1])[0][0]
    assert np.array_equal(mixed, ours)
    assert not np.allclose(mixed, theirs)  # the disturbance moved the state


def test_mismatched_draws_use_the_grid_of_levels_up_to_the_named_factor():
    # The MIP at +10 %: A_K of the true plant is not Hurwitz, but the env integrates it anyway
    # (Plant.integrating: the theory keeps the nominal model), so no level is left out.
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        mix = ScenarioMixtureVecEnv(MIP, 2, ("mismatched",), seed=0, dt=0.02, horizon=0.2, update_cost=0.01)
    assert mix.sampler.mismatch_levels == tuple(range(1, MISMATCH_LEVELS + 1))
    _, draws = roll(mix, 40)
    factors = {round(d.scenario.mismatch["b1"], 6) for d in draws}
    assert factors <= {1.025, 1.05, 1.075, 1.1} and len(factors) >= 3


def test_bad_training_scenarios_name_what_is_allowed():
    with pytest.raises(ValueError, match="allowed: .*'nominal', 'disturbed'"):
        check_training_scenarios(["disturbed", "windy"])
    with pytest.raises(ValueError, match="no 'mismatched' scenario; allowed for it"):
        check_training_scenarios(["mismatched"], EXAMPLE1)
    with pytest.raises(ValueError, match="distinct"):
        check_training_scenarios(["noisy", "noisy"])
    with pytest.raises(ValueError, match="alone"):
        check_training_scenarios(["robust", "noisy"])
    with pytest.raises(ValueError, match="train_scenario_scale must be a positive"):
        get_hyperparams("example1").with_overrides(train_scenarios=("noisy",), train_scenario_scale=-0.5)
    with pytest.raises(ValueError, match="shield"):
        make_training_env(EXAMPLE1, 2, 0, shield_rho=0.0, scenarios=("noisy",))
    assert check_training_scenarios("robust", MIP) == NAMED_SCENARIOS


def tiny(**overrides):
    settings = dict(
        total_timesteps=512,
        n_envs=2,
        n_steps=128,
        batch_size=128,
        n_epochs=1,
        eval_freq=512,
        checkpoint_freq=256,
        eval_horizon=0.5,
        n_validation_states=1,
        train_env={"dt": 0.015, "horizon": 0.5, "state_cost": 100.0, "failure_penalty": 10.0},  # many episodes
    )
    settings.update(overrides)
    return get_hyperparams("example1").with_overrides(**settings)


def test_robust_training_is_stored_reproducible_and_resume_checks_it(tmp_path):
    a = train_trigger(
        EXAMPLE1, tmp_path / "a", settings=TrainSettings(hyperparams=tiny(), train_scenarios="robust"), report=QUIET
    )
    b = train_trigger(
        EXAMPLE1, tmp_path / "b", settings=TrainSettings(hyperparams=tiny(), train_scenarios="robust"), report=QUIET
    )
    nominal = train_trigger(EXAMPLE1, tmp_path / "n", settings=TrainSettings(hyperparams=tiny()), report=QUIET)
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["hyperparams"]["train_scenarios"] == list(robust_scenarios(EXAMPLE1))
    assert a.trigger().metadata["train_scenarios"] == list(robust_scenarios(EXAMPLE1))
    assert "train_scenarios" not in nominal.trigger().metadata
    obs = np.abs(np.random.default_rng(0).normal(size=(64, 2 * EXAMPLE1.n + 4))) * 0.05
    for best in (True, False):  # same seed, same networks
        assert np.array_equal(
            a.trigger(best=best).update_probability(obs), b.trigger(best=best).update_probability(obs)
        )

    def curve(result):  # everything but the wall-clock seconds
        return [{k: v for k, v in p.items() if k not in ("train_seconds", "eval_seconds")} for p in result.curve]

    assert curve(a) == curve(b)  # same seed, same run
    last = [t.trigger(best=False).update_probability(obs) for t in (a, nominal)]
    assert not np.array_equal(*last)  # the scenarios changed what was trained on
    with pytest.raises(ResumeError, match="train_scenarios"):
        train_trigger(
            EXAMPLE1,
            tmp_path / "a",
            settings=TrainSettings(total_timesteps=1024, train_scenarios=["noisy"]),
            resume=True,
        )
    with pytest.raises(ResumeError, match="train_scenarios"):
        train_trigger(
            EXAMPLE1,
            tmp_path / "n",
            settings=TrainSettings(total_timesteps=1024, train_scenarios="robust"),
            resume=True,
        )
    resumed = train_trigger(
        EXAMPLE1, tmp_path / "a", settings=TrainSettings(total_timesteps=1024), resume=True, report=QUIET
    )
    assert resumed.timesteps == 1024 and resumed.hyperparams.train_scenarios == robust_scenarios(EXAMPLE1)


def test_cli_robust_options_and_errors(cli):
    assert_user_error(cli("train", "--scenarios", "windy"), "unknown training scenario", "'disturbed'", "robust")
    assert_user_error(cli("train", "--scenarios", "mismatched"), "no 'mismatched' scenario", "allowed for it")
    assert_user_error(cli("train", "--robust", "--scenario-scale", "-1"), "train_scenario_scale", "positive")
    code, _, err = cli("train", "--scenario-scale", "2")
    assert code == 2 and "--scenario-scale needs --scenarios or --robust" in err
    code, _, err = cli("train", "--robust", "--scenarios", "noisy")
    assert code == 2 and "not allowed with" in err


def test_sweep_trial_id_changes_with_the_scenarios_and_nominal_ids_do_not():
    nominal = expand_grid([EXAMPLE1], seeds=[0], update_cost_factors=[1.0], timesteps=128)[0]
    robust = expand_grid([EXAMPLE1], seeds=[0], update_cost_factors=[1.0], timesteps=128, scenarios=["robust"])[0]
    some = expand_grid([EXAMPLE1], seeds=[0], update_cost_factors=[1.0], timesteps=128, scenarios=["noisy"])[0]
    assert len({nominal.trial_id, robust.trial_id, some.trial_id}) == 3
    assert "-seed0-robust-" in robust.trial_id and "-seed0-noisy-" in some.trial_id
    assert robust.scenarios == robust_scenarios(EXAMPLE1)
    # a nominal trial's dict has exactly the fields of sweeps made before robust training existed
    assert "scenarios" not in nominal.to_dict()
    assert not {"train_scenarios", "train_scenario_scale"} & set(nominal.hyperparams)
    assert Trial.from_dict(json.loads(json.dumps(robust.to_dict()))).trial_id == robust.trial_id
    with pytest.raises(ValueError, match="allowed"):
        expand_grid([EXAMPLE1], seeds=[0], update_cost_factors=[1.0], scenarios=["windy"])
    with pytest.raises(ValueError, match="no 'mismatched'"):
        expand_grid([EXAMPLE1], seeds=[0], update_cost_factors=[1.0], scenarios=["mismatched"])


def test_sweep_cli_takes_robust(cli):
    code, out, _ = cli(
        "sweep",
        "--plants",
        "example1",
        "--seeds",
        "0",
        "--update-cost-factors",
        "1",
        "--rules",
        "--robust",
        "--dry-run",
    )
    assert code == 0 and "example1-ppo-cost0.01-seed0-robust-" in out
    assert_user_error(
        cli(
            "sweep",
            "--plants",
            "example1",
            "--update-cost-factors",
            "1",
            "--rules",
            "--scenarios",
            "windy",
            "--dry-run",
        ),
        "unknown training scenario",
        "allowed",
    )
