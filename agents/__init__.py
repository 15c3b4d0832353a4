"""Learned triggers: PPO (Stable-Baselines3) deciding when the fixed controller's output is updated.

    >>> from agents import train_trigger, load_trigger
    >>> result = train_trigger("example1", out_dir="runs/example1_seed0")   # about 5 minutes
    >>> trigger = load_trigger(result.best_path, plant="example1")
    >>> actions, _ = trigger.predict(observations)      # raw observations, like any analytic rule

Modules: :mod:`agents.hyperparams` (one file per plant), :mod:`agents.training`
(:func:`train_trigger`, held-out initial states), :mod:`agents.trigger` (:class:`LearnedTrigger`,
the one-file save format, :func:`load_trigger`), :mod:`agents.callbacks` (progress bar,
evaluation with best-model saving, atomic checkpoints), :mod:`agents.envs` (the one factory of
vectorized training environments).
"""

from agents.hyperparams import HYPERPARAMS, PPOHyperparams, get_hyperparams
from agents.training import (
    ResumeError,
    TrainResult,
    comparison_initial_states,
    train_trigger,
    validation_initial_states,
)
from agents.trigger import LearnedTrigger, TriggerFileError, load_trigger

__all__ = [
    "HYPERPARAMS",
    "PPOHyperparams",
    "get_hyperparams",
    "LearnedTrigger",
    "TriggerFileError",
    "load_trigger",
    "ResumeError",
    "TrainResult",
    "train_trigger",
    "comparison_initial_states",
    "validation_initial_states",
]
