"""Learned triggers: PPO (Stable-Baselines3) deciding when the fixed controller's output is updated.

Layer 6 of etc-gym (above :mod:`etc_gym.evaluation`); installed as ``etc_gym.agents`` from the
repository's ``agents/`` folder::

    from etc_gym.agents import load_trigger, train_trigger
    from etc_gym.plants import get_plant

    result = train_trigger(get_plant("example1"), out_dir="runs/example1_seed0")   # a few minutes
    trigger = load_trigger(result.best_path)             # the plant named in the file
    actions, _ = trigger.predict(observations)           # raw observations, like any analytic rule

Modules: :mod:`~etc_gym.agents.hyperparams` (one file per plant), :mod:`~etc_gym.agents.training`
(:func:`train_trigger`, held-out initial states), :mod:`~etc_gym.agents.train_settings` (its grouped
settings: :class:`TrainSettings`, :class:`TrainReporting`, :class:`Resume`), :mod:`~etc_gym.agents.trigger`
(:class:`LearnedTrigger`, the one-file save format, :func:`load_trigger`, :func:`convert_trigger`),
:mod:`~etc_gym.agents.serialization` (the pickle-free trigger and checkpoint archives: loading a
file executes nothing from it; pickled files only with ``allow_pickle=True``),
:mod:`~etc_gym.agents.shielded` (shielded training: :class:`ShieldedVecEnv`, ``shield_rho``;
:class:`ShieldedTrigger`), :mod:`~etc_gym.agents.callbacks` (progress bar, evaluation with
best-model saving, atomic
checkpoints), :mod:`~etc_gym.agents.envs` (the one factory of vectorized training environments),
:mod:`~etc_gym.agents.events` (event-level PPO: :func:`make_event_training_env`,
:class:`EventLevelSB3VecEnv`, :class:`EventLevelTrigger`).
"""

from etc_gym.agents.events import EventLevelSB3VecEnv, EventLevelTrigger, make_event_training_env
from etc_gym.agents.hyperparams import HYPERPARAMS, PPOHyperparams, get_hyperparams, hyperparams_for
from etc_gym.agents.learned import LearnedTrigger
from etc_gym.agents.serialization import PickleRefusedError, TriggerFileError
from etc_gym.agents.shielded import ShieldedTrigger, ShieldedVecEnv, shielded
from etc_gym.agents.train_settings import Resume, TrainReporting, TrainSettings
from etc_gym.agents.training import (
    ResumeError,
    TrainResult,
    comparison_initial_states,
    train_trigger,
    validation_initial_states,
)
from etc_gym.agents.trigger import convert_trigger, load_trigger

__all__ = [
    "HYPERPARAMS",
    "PPOHyperparams",
    "get_hyperparams",
    "hyperparams_for",
    "LearnedTrigger",
    "TriggerFileError",
    "PickleRefusedError",
    "load_trigger",
    "convert_trigger",
    "ShieldedTrigger",
    "ShieldedVecEnv",
    "shielded",
    "ResumeError",
    "TrainResult",
    "train_trigger",
    "TrainSettings",
    "TrainReporting",
    "Resume",
    "comparison_initial_states",
    "validation_initial_states",
    "EventLevelSB3VecEnv",
    "EventLevelTrigger",
    "make_event_training_env",
]
