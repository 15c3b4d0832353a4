"""Callbacks of a training run: progress bar, evaluation with best-model saving, checkpoints.

They share one :class:`~agents.checkpoint.RunState` (learning curve, best score, next due
steps), which is what a checkpoint stores and a resumed run continues from.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from etc_gym.agents.checkpoint import CURVE_FIELDS, RunState, save_checkpoint
from etc_gym.agents.learned import LearnedTrigger
from etc_gym.agents.shielded import shielded
from etc_gym.atomic import atomic_write_bytes
from etc_gym.envs.config import EnvConfig
from etc_gym.evaluation.runner import evaluate
from etc_gym.interrupts import check_interrupt, deferred_interrupts
from etc_gym.plants.numeric import Plant

__all__ = ["ProgressBarCallback", "EvaluationCallback", "CheckpointCallback", "CURVE_FIELDS", "write_curve_csv"]


def write_curve_csv(path: Path | str, curve: list[dict[str, Any]]) -> Path:
    """Write the learning curve as CSV, atomically."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CURVE_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for point in curve:
        writer.writerow({k: ("" if point.get(k) is None else point.get(k)) for k in CURVE_FIELDS})
    return atomic_write_bytes(path, buffer.getvalue().encode())


class ProgressBarCallback(BaseCallback):
    """A tqdm bar over environment steps (SB3's own bar needs ``rich``, which is not a dependency).

    :param total_timesteps: the run's target step count.
    """

    def __init__(self, total_timesteps: int) -> None:
        super().__init__()
        self.total_timesteps = total_timesteps
        self.bar: tqdm | None = None

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total_timesteps, initial=self.model.num_timesteps, unit="step", desc="PPO")

    def _on_step(self) -> bool:
        assert self.bar is not None
        self.bar.update(self.model.num_timesteps - self.bar.n)
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()


class EvaluationCallback(BaseCallback):
    """Evaluate the current trigger on the validation states every ``eval_freq`` steps; keep the best.

    The trigger is the deterministic policy behind the current observation statistics, run by
    :func:`etc_gym.evaluation.evaluate` at the plant's default check period and horizon (the
    same metrics as the analytic baselines).  The best trigger has the fewest failures, then the
    highest score ``-(update_cost * updates + state_cost * J + failure_penalty * failure rate +
    error_cost * hold error)`` per episode (the reward's weights; the last term only where the
    training reward prices the holding error); it is saved atomically to ``best_path``.

    :param state: the shared run state (the curve is appended to it).
    :param plant: the plant.
    :param initial_states: validation initial states ``(N, n)``.
    :param eval_freq: environment steps between evaluations.
    :param weights: ``update_cost``, ``state_cost``, ``failure_penalty`` (and optionally ``error_cost``) of the score.
    :param best_path: file of the best trigger.
    :param curve_path: CSV of the learning curve (rewritten after every evaluation).
    :param metadata: stored in the saved trigger's ``trigger.json``.
    :param on_evaluation: called with every new curve point (e.g. to checkpoint).
    :param session_start: ``time.perf_counter()`` when this training session started.
    :param horizon: evaluation episode length (plant default if None).
    """

    def __init__(
        self,
        state: RunState,
        plant: Plant,
        initial_states: np.ndarray,
        eval_freq: int,
        weights: dict[str, float],
        best_path: Path,
        curve_path: Path,
        metadata: dict[str, Any],
        on_evaluation: Callable[[dict[str, Any]], None] | None = None,
        session_start: float | None = None,
        horizon: float | None = None,
    ) -> None:
        super().__init__()
        self.state = state
        self.plant = plant
        self.initial_states = np.asarray(initial_states, dtype=float)
        self.eval_freq = eval_freq
        self.weights = weights
        self.best_path = Path(best_path)
        self.curve_path = Path(curve_path)
        self.metadata = metadata
        self.on_evaluation = on_evaluation
        self.horizon = horizon
        self.session_start = time.perf_counter() if session_start is None else session_start
        self.seconds_before = state.train_seconds

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.state.next_eval:
            self.evaluate_now()
        return True

    def current_trigger(self) -> LearnedTrigger:
        """The model and current normalization statistics as a trigger."""
        meta = {**self.metadata, "timesteps": int(self.num_timesteps)}
        return LearnedTrigger.from_model(self.model, self.plant, self.model.get_vec_normalize_env(), meta)

    def evaluate_now(self) -> dict[str, Any]:
        """Evaluate, append a curve point, save the trigger if it is the best; returns the point.

        A safe point before and after the evaluation (:func:`etc_gym.interrupts.check_interrupt`): a
        signal that arrived stops the run before anything of this evaluation is written.
        """
        check_interrupt()
        eval_start = time.perf_counter()
        trigger = self.current_trigger()
        policy = shielded(trigger)  # a trigger trained shielded is validated behind its shield
        # D is not part of the score or the curve: skip its closed-loop reference on this hot path.
        result = evaluate(
            policy, self.initial_states, config=EnvConfig(horizon=self.horizon), reference=True, deviation=False
        )
        check_interrupt()
        agg = result.aggregate
        w = self.weights
        score = -(
            w["update_cost"] * agg["updates_mean"]
            + w["state_cost"] * agg["cost_mean"]
            + w["failure_penalty"] * agg["failure_rate"]
            + (w["error_cost"] * agg["hold_error_mean"] if w.get("error_cost") else 0.0)
        )
        returns = [info["r"] for info in self.model.ep_info_buffer] if self.model.ep_info_buffer else []
        elapsed = self.seconds_before + (time.perf_counter() - self.session_start)
        point = {
            "timesteps": int(self.num_timesteps),
            "train_seconds": round(elapsed, 2),
            "train_episode_return": float(np.mean(returns)) if returns else None,
            "score": float(score),
            "updates_mean": float(agg["updates_mean"]),
            "inter_event_mean": _finite(agg["inter_event_mean"]),
            "inter_event_min": _finite(agg["inter_event_min"]),
            "failures": int(agg["failures"]),
            "violation_rate": _finite(agg["violation_rate"]),
            "cost_ratio_mean": _finite(agg["cost_ratio_mean"]),
            "eval_seconds": round(time.perf_counter() - eval_start, 2),
        }
        self.state.curve.append(point)
        key = [float(agg["failures"]), -float(score)]
        if self.state.best_key is None or key < self.state.best_key:
            self.state.best_key = key
            self.state.best_timesteps = int(self.num_timesteps)
            trigger.save(self.best_path)
            point["best"] = True
        while self.state.next_eval <= self.num_timesteps:
            self.state.next_eval += self.eval_freq
        write_curve_csv(self.curve_path, self.state.curve)
        for key_name in ("score", "updates_mean", "failures", "cost_ratio_mean", "inter_event_mean"):
            if point[key_name] is not None:
                self.logger.record(f"eval/{key_name}", point[key_name])
        if self.on_evaluation is not None:
            self.on_evaluation(point)
        return point


class CheckpointCallback(BaseCallback):
    """Write an atomic checkpoint every ``checkpoint_freq`` steps (and on demand).

    It also holds SIGINT and SIGTERM back while PPO updates the network on a collected rollout
    (:func:`etc_gym.interrupts.deferred_interrupts`, from the rollout's end to the next one's
    start), so an interruption finds the model either inside a rollout (unchanged since its
    start: :attr:`collecting`) or right after an update, never half-way through one.

    :param state: the shared run state.
    :param path: checkpoint file.
    :param checkpoint_freq: environment steps between checkpoints.
    :param on_save: called after each checkpoint is written (the run's ``config.json``, which
        describes what the checkpoint holds, is written so: never ahead of it).
    """

    def __init__(
        self,
        state: RunState,
        path: Path,
        checkpoint_freq: int,
        session_start: float | None = None,
        on_save: Callable[[], Any] | None = None,
    ) -> None:
        super().__init__()
        self.on_save = on_save
        self.state = state
        self.path = Path(path)
        self.checkpoint_freq = checkpoint_freq
        self.session_start = time.perf_counter() if session_start is None else session_start
        self.seconds_before = state.train_seconds
        self.last_rollout_start = 0
        self.collecting = False  # True while a rollout is collected (the network is as at its start)
        self._held_signals: contextlib.AbstractContextManager[None] | None = None

    def _on_training_start(self) -> None:
        self.last_rollout_start = self.model.num_timesteps

    def _on_rollout_start(self) -> None:
        # A signal held back during the update arrives here, between rollouts: the network and
        # Adam are then those after the update, and every step counted so far was trained on.
        self.release_signals()
        # At the start of a rollout the model has been updated on every step counted so far.
        self.last_rollout_start = self.num_timesteps
        self.collecting = True
        if self.num_timesteps >= self.state.next_checkpoint:
            self.save()

    def _on_rollout_end(self) -> None:
        # The update on this rollout comes next: SIGINT / SIGTERM wait until it is done.
        self.collecting = False
        self._held_signals = deferred_interrupts()
        self._held_signals.__enter__()

    def _on_training_end(self) -> None:
        self.release_signals()

    def release_signals(self) -> None:
        """Deliver a signal held back during the last update (also called when ``learn`` stops)."""
        held, self._held_signals = self._held_signals, None
        if held is not None:
            held.__exit__(None, None, None)

    def _on_step(self) -> bool:
        check_interrupt()  # a safe point at every step: SIGTERM / Ctrl-C stop the rollout here
        return True

    def save(self) -> Path:
        """Write the checkpoint now."""
        self.state.train_seconds = self.seconds_before + (time.perf_counter() - self.session_start)
        while self.state.next_checkpoint <= self.num_timesteps:
            self.state.next_checkpoint += self.checkpoint_freq
        path = save_checkpoint(self.path, self.model, self.model.get_vec_normalize_env(), self.state)
        if self.on_save is not None:
            self.on_save()
        return path


def _finite(value: Any) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None
