"""The settings of :func:`etc_gym.agents.training.train_trigger`, grouped: what to train, how the run
reports, how it resumes.

The common call needs none of them (``train_trigger(plant, out_dir="runs/x", seed=0)``: the plant's
hyperparameters, a progress bar, a new run).  Each object checks its fields when it is made, with
the helpers of :mod:`etc_gym.checks`, so a bad value is refused before any file is touched::

    from etc_gym.agents import Resume, TrainReporting, TrainSettings, train_trigger

    train_trigger(plant, out_dir="runs/x", settings=TrainSettings(total_timesteps=50_000, update_cost=0.05))
    train_trigger(plant, out_dir="runs/x", resume=True, settings=TrainSettings(total_timesteps=100_000))
    train_trigger(plant, out_dir="runs/x", report=TrainReporting(progress_bar=False, tensorboard=True))
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from etc_gym.agents.hyperparams import PPOHyperparams
from etc_gym.agents.hyperparams.base import MAX_TIMESTEPS
from etc_gym.agents.scenario_mixture import check_scenario_scale, check_training_scenarios
from etc_gym.checks import integer, non_negative_number, real_number, refuse_moved_keywords, short_repr
from etc_gym.errors import InvalidTypeError

__all__ = ["TrainSettings", "TrainReporting", "QUIET", "Resume", "MOVED_TO_SETTINGS", "refuse_moved"]


@dataclass(frozen=True)
class TrainSettings:
    """What to train: the PPO hyperparameters and the changes asked for (None: the hyperparameters' own).

    :param hyperparams: use these instead of the plant's (:func:`etc_gym.agents.hyperparams.hyperparams_for`);
        the fields below still apply to them.
    :param total_timesteps: target number of environment steps, an integer from 1 to ``10**12``; with
        ``resume`` it counts the steps already trained.
    :param update_cost: reward cost of one update, a non-negative number.
    :param n_envs: parallel environments, an integer from 1 to ``2**31 - 1``.
    :param shield_rho: train behind the shield with this ``rho`` in ``[0, 1)`` (see
        :class:`~etc_gym.agents.shielded.ShieldedVecEnv`); the saved trigger records it and loads shielded.
    :param train_scenarios: robust training: each training episode runs under a scenario drawn
        from these named ones, with a random magnitude (``"robust"``: every named scenario of the
        plant; see :mod:`etc_gym.agents.scenario_mixture`).  Stored, expanded, in ``config.json`` and
        the checkpoint; ``resume`` refuses another set.
    :param train_scenario_scale: the largest training magnitude as a multiple of the named one, a
        positive number.
    :raises InvalidInputError: a value outside what the field allows (naming it and the range).
    :raises InvalidTypeError: ``hyperparams`` that is not a :class:`PPOHyperparams`.
    """

    hyperparams: PPOHyperparams | None = None
    total_timesteps: int | None = None
    update_cost: float | None = None
    n_envs: int | None = None
    shield_rho: float | None = None
    train_scenarios: Sequence[str] | str | None = None
    train_scenario_scale: float | None = None

    def __post_init__(self) -> None:
        if self.hyperparams is not None and not isinstance(self.hyperparams, PPOHyperparams):
            raise InvalidTypeError(f"hyperparams must be a PPOHyperparams, got {short_repr(self.hyperparams)}")
        if self.total_timesteps is not None:
            integer(self.total_timesteps, "total_timesteps", minimum=1, maximum=MAX_TIMESTEPS)
        if self.update_cost is not None:
            non_negative_number(self.update_cost, "update_cost")
        if self.n_envs is not None:
            integer(self.n_envs, "n_envs", minimum=1, maximum=2**31 - 1)
        if self.shield_rho is not None:
            real_number(self.shield_rho, "shield_rho", minimum=0.0, maximum=1.0, high_open=True)
        # names checked (``"robust"`` kept: it is expanded for the plant when the run starts)
        object.__setattr__(self, "train_scenarios", check_training_scenarios(self.train_scenarios))
        if self.train_scenario_scale is not None:
            check_scenario_scale(self.train_scenario_scale)

    def overrides(self) -> dict[str, Any]:
        """The fields that change the hyperparameters (None: keep), by their names in :class:`PPOHyperparams`."""
        return {
            "total_timesteps": self.total_timesteps,
            "update_cost": self.update_cost,
            "n_envs": self.n_envs,
            "shield_rho": self.shield_rho,
            "train_scenarios": self.train_scenarios,
            "train_scenario_scale": self.train_scenario_scale,
        }


@dataclass(frozen=True)
class TrainReporting:
    """How a run reports while it trains (none of it changes what is trained).

    :param progress_bar: show a tqdm bar.
    :param tensorboard: write TensorBoard logs to ``out_dir/tensorboard`` (ignored, with a message,
        if ``tensorboard`` is not installed).
    :param verbose: SB3's verbosity: 0, 1 or 2.
    :param callback: an extra SB3 callback (a ``BaseCallback``), called with the run's own.
    :raises InvalidInputError: a ``verbose`` outside 0..2; :raises InvalidTypeError: a flag that is
        not a bool or a callback that is not a ``BaseCallback``.
    """

    progress_bar: bool = True
    tensorboard: bool = False
    verbose: int = 0
    callback: BaseCallback | None = None

    def __post_init__(self) -> None:
        for name in ("progress_bar", "tensorboard"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidTypeError(f"{name} must be True or False, got {short_repr(getattr(self, name))}")
        integer(self.verbose, "verbose", minimum=0, maximum=2)
        if self.callback is not None and not isinstance(self.callback, BaseCallback):
            raise InvalidTypeError(
                f"callback must be a stable_baselines3 BaseCallback, got {type(self.callback).__name__}"
            )


QUIET = TrainReporting(progress_bar=False)
"""No progress bar (tests, sweeps, scripts that print their own progress)."""


@dataclass(frozen=True)
class Resume:
    """Continue a run from ``out_dir/checkpoint.zip`` (``resume=True`` is ``resume=Resume()``).

    The step count, the learning curve, the best score and the normalization statistics continue;
    the hyperparameters of the checkpoint are kept (only ``total_timesteps`` may change).

    :param allow_pickle: also accept a checkpoint of the old format (SB3 ``model.zip`` inside, which
        is unpickled): **only for run folders you trust**.
    """

    allow_pickle: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.allow_pickle, bool):
            raise InvalidTypeError(f"allow_pickle must be True or False, got {short_repr(self.allow_pickle)}")

    @staticmethod
    def of(resume: bool | Resume) -> Resume | None:
        """``resume`` as a :class:`Resume` (None: a new run)."""
        if isinstance(resume, Resume):
            return resume
        if not isinstance(resume, bool):
            raise InvalidTypeError(f"resume must be True, False or a Resume, got {short_repr(resume)}")
        return Resume() if resume else None


MOVED_TO_SETTINGS = {
    **{name: "settings=TrainSettings" for name in TrainSettings.__dataclass_fields__},
    **{name: "report=TrainReporting" for name in TrainReporting.__dataclass_fields__},
    "allow_pickle": "resume=Resume",
}
"""Keywords ``train_trigger`` took before its settings were grouped, and where each one went."""


def refuse_moved(function: str, given: dict[str, Any]) -> None:
    """Refuse keywords of the old flat signature of ``function``, naming where each one went.

    :raises InvalidTypeError: for any keyword in ``given`` (one the function does not take); for
        a moved one, the message says where it went.
    """
    refuse_moved_keywords(function, given, MOVED_TO_SETTINGS)
