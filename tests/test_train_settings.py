"""The grouped settings of ``train_trigger`` (:mod:`etc_gym.agents.train_settings`): each field checked
when the object is made, the common call short, and the old flat keywords refused with their new home."""

from __future__ import annotations

import pytest
from stable_baselines3.common.callbacks import BaseCallback

from etc_gym.agents import Resume, TrainReporting, TrainSettings, get_hyperparams, train_trigger
from etc_gym.agents.train_settings import MOVED_TO_SETTINGS
from etc_gym.agents.training import check_train_settings
from etc_gym.errors import EtcGymError, InvalidInputError, InvalidTypeError
from etc_gym.plants import get_plant


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("total_timesteps", 0, r"total_timesteps must be an integer in \[1, 1000000000000\], got 0"),
        ("total_timesteps", 2.5, "total_timesteps must be an integer"),
        ("total_timesteps", True, "total_timesteps must be an integer"),
        ("update_cost", -0.1, "update_cost must be a non-negative finite number, got -0.1"),
        ("update_cost", float("nan"), "update_cost must be a non-negative finite number"),
        ("n_envs", 0, "n_envs must be an integer in"),
        ("shield_rho", 1.0, r"shield_rho must be a finite number in \[0, 1\), got 1.0"),
        ("train_scenarios", "nowhere", r"unknown training scenario\(s\) \['nowhere'\]"),
        ("train_scenarios", [], "train_scenarios must be a non-empty list"),
        ("train_scenario_scale", 0, "train_scenario_scale must be a positive finite number"),
    ],
)
def test_train_settings_check_every_field(field, value, message):
    with pytest.raises(InvalidInputError, match=message):
        TrainSettings(**{field: value})


def test_train_settings_keep_what_they_are_given():
    hp = get_hyperparams("example1")
    settings = TrainSettings(hyperparams=hp, total_timesteps=1024, train_scenarios=["noisy", "lossy"])
    assert settings.train_scenarios == ("noisy", "lossy")  # a tuple: the object is frozen and hashable
    assert settings.overrides()["total_timesteps"] == 1024 and settings.overrides()["update_cost"] is None
    assert TrainSettings(train_scenarios="robust").train_scenarios == ("robust",)  # expanded per plant later
    with pytest.raises(InvalidTypeError, match="hyperparams must be a PPOHyperparams"):
        TrainSettings(hyperparams={"plant": "example1"})
    with pytest.raises(AttributeError):
        settings.total_timesteps = 5  # type: ignore[misc]


def test_reporting_and_resume_check_their_fields():
    class Noop(BaseCallback):
        def _on_step(self) -> bool:
            return True

    assert TrainReporting(callback=Noop()).progress_bar
    with pytest.raises(InvalidTypeError, match="progress_bar must be True or False, got 'no'"):
        TrainReporting(progress_bar="no")
    with pytest.raises(InvalidInputError, match=r"verbose must be an integer in \[0, 2\], got 3"):
        TrainReporting(verbose=3)
    with pytest.raises(InvalidTypeError, match="callback must be a stable_baselines3 BaseCallback, got function"):
        TrainReporting(callback=lambda: None)
    assert Resume.of(True) == Resume() and Resume.of(False) is None
    assert Resume.of(Resume(allow_pickle=True)).allow_pickle
    with pytest.raises(InvalidTypeError, match="resume must be True, False or a Resume"):
        Resume.of("yes")
    with pytest.raises(InvalidTypeError, match="allow_pickle must be True or False"):
        Resume(allow_pickle=1)


@pytest.mark.parametrize(
    ("keyword", "home"),
    [
        ("total_timesteps", "settings=TrainSettings"),
        ("progress_bar", "report=TrainReporting"),
        ("allow_pickle", "resume=Resume"),
    ],
)
def test_an_old_keyword_is_refused_with_its_new_home(keyword, home, tmp_path):
    plant = get_plant("example1")
    for function in (train_trigger, check_train_settings):
        with pytest.raises(InvalidTypeError, match=f"{keyword}=.* is now {home}\\({keyword}=...\\)") as caught:
            function(plant, tmp_path / "run", **{keyword: 1})
        assert isinstance(caught.value, (EtcGymError, TypeError))
    with pytest.raises(InvalidTypeError, match="unexpected keyword argument 'colour'"):
        train_trigger(plant, tmp_path / "run", colour="red")
    assert not (tmp_path / "run").exists()  # refused before anything is written
    assert MOVED_TO_SETTINGS[keyword] == home


def test_the_checked_settings_are_those_of_the_run(tmp_path):
    plant = get_plant("example1")
    hp = check_train_settings(plant, tmp_path, settings=TrainSettings(total_timesteps=2048, n_envs=2, update_cost=0.5))
    assert (hp.total_timesteps, hp.n_envs, hp.update_cost) == (2048, 2, 0.5)
    assert check_train_settings(plant, tmp_path).total_timesteps == get_hyperparams("example1").total_timesteps
    with pytest.raises(InvalidTypeError, match="settings must be a TrainSettings, got dict"):
        check_train_settings(plant, tmp_path, settings={"total_timesteps": 5})
    with pytest.raises(InvalidTypeError, match="report must be a TrainReporting, got bool"):
        train_trigger(plant, tmp_path, report=False)
    assert list(tmp_path.iterdir()) == []
