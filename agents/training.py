"""Train a PPO trigger for one plant: the function behind ``python train.py``.

Usage::

    from etc_gym.agents import TrainSettings, train_trigger
    from etc_gym.plants import get_plant

    result = train_trigger(get_plant("example1"), out_dir="runs/demo", seed=0)
    trigger = result.trigger()                          # a policy like any analytic rule
    short = train_trigger(get_plant("example1"), out_dir="runs/short", settings=TrainSettings(total_timesteps=50_000))

The settings are grouped (:mod:`etc_gym.agents.train_settings`): :class:`TrainSettings` (what to
train), :class:`TrainReporting` (progress bar, TensorBoard, verbosity, a callback) and
:class:`Resume` (``resume=True``, or ``Resume(allow_pickle=True)`` for an old checkpoint).

A run folder holds ``config.json``, ``checkpoint.zip`` (resumable, atomic), ``best_trigger.zip``
(best on the validation states), ``trigger.zip`` (last), ``learning_curve.csv`` and, when
``tensorboard`` is importable and asked for, ``tensorboard/``.

Held-out initial states: training draws its initial states from the plant's distribution with
the environments' seeds (``seed + i``); the validation states (best-model selection) and the
test states (the final comparison) are drawn from separate, fixed random streams
(``numpy.random.SeedSequence`` with a spawn key, which no integer training seed produces), and
the test states also include the plant's reference set (the paper's starts for its plants).  Validation and test states are
disjoint, so the reported comparison is not the one the best model was selected on.
"""

from __future__ import annotations

import contextlib
import json
import platform
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import configure as configure_logger
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from etc_gym.agents.callbacks import CheckpointCallback, EvaluationCallback, ProgressBarCallback, write_curve_csv
from etc_gym.agents.checkpoint import RunState, load_checkpoint, read_run_state
from etc_gym.agents.envs import make_training_env
from etc_gym.agents.events import EventLevelTrigger, event_env_settings, event_metadata, make_event_training_env
from etc_gym.agents.hyperparams import PPOHyperparams, hyperparams_for
from etc_gym.agents.learned import LearnedTrigger
from etc_gym.agents.scenario_mixture import check_training_scenarios
from etc_gym.agents.serialization import (
    DEFAULT_MAX_MEMBER_BYTES,
    MAX_ROLLOUT_BYTES,
    policy_parameter_count,
    rollout_buffer_bytes,
)
from etc_gym.agents.shielded import ShieldedTrigger
from etc_gym.agents.train_settings import Resume, TrainReporting, TrainSettings, refuse_moved
from etc_gym.agents.trigger import load_trigger
from etc_gym.atomic import atomic_write_bytes, remove_stale_temp_files
from etc_gym.envs.config import EnvConfig
from etc_gym.errors import EtcGymError, InvalidInputError, InvalidTypeError
from etc_gym.interrupts import deferred_interrupts, exit_code
from etc_gym.locks import FolderLock
from etc_gym.plants.numeric import Plant

__all__ = [
    "TrainResult",
    "ResumeError",
    "check_run_size",
    "check_train_settings",
    "train_trigger",
    "run_metadata",
    "validation_initial_states",
    "comparison_initial_states",
    "tensorboard_available",
    "VALIDATION_STREAM",
    "TEST_STREAM",
    "HELD_OUT_SEED",
]

HELD_OUT_SEED = 2026
"""Entropy of the held-out initial-state streams (the same states for every training seed)."""
VALIDATION_STREAM = 1
"""Spawn key of the validation stream."""
TEST_STREAM = 2
"""Spawn key of the test stream."""

CHECKPOINT_FILE = "checkpoint.zip"
BEST_FILE = "best_trigger.zip"
FINAL_FILE = "trigger.zip"
CURVE_FILE = "learning_curve.csv"
CONFIG_FILE = "config.json"


class ResumeError(EtcGymError, ValueError):
    """``resume=True`` but the run folder cannot be continued (no checkpoint, or another plant)."""


def _held_out_draws(plant: Plant, count: int, stream: int) -> np.ndarray:
    rng = np.random.default_rng(np.random.SeedSequence(HELD_OUT_SEED, spawn_key=(stream,)))
    return np.array([plant.initial_state(rng) for _ in range(count)], dtype=float).reshape(count, plant.n)


def validation_initial_states(plant: Plant, count: int) -> np.ndarray:
    """``count`` validation initial states of ``plant`` (for best-model selection), ``(count, n)``."""
    return _held_out_draws(plant, count, VALIDATION_STREAM)


def comparison_initial_states(plant: Plant, count: int) -> np.ndarray:
    """The test initial states of ``plant``: its reference set followed by ``count`` random draws."""
    reference = plant.initial_set("reference").reshape(-1, plant.n)
    return np.concatenate([reference, _held_out_draws(plant, count, TEST_STREAM)])


def tensorboard_available() -> bool:
    """True if ``tensorboard`` can be imported (TensorBoard logs are optional)."""
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class TrainResult:
    """What a training run produced.

    :param run_dir: the run folder.
    :param trigger_path: the last trigger.
    :param best_path: the best trigger on the validation states (the last one if never evaluated).
    :param timesteps: environment steps trained in total (all sessions).
    :param train_seconds: wall-clock training seconds in total (all sessions, evaluations included).
    :param curve: learning-curve points (see :data:`etc_gym.agents.callbacks.CURVE_FIELDS`).
    :param hyperparams: the settings of the run.
    :param interrupted: training stopped early (KeyboardInterrupt, or SIGTERM under the command
        line); the checkpoint is current.
    :param interrupt_signal: the signal that stopped it (``signal.SIGINT`` for Ctrl-C or a plain
        ``KeyboardInterrupt``, ``signal.SIGTERM``), None when it was not interrupted.
    """

    run_dir: Path
    trigger_path: Path
    best_path: Path
    timesteps: int
    train_seconds: float
    curve: list[dict[str, Any]] = field(default_factory=list)
    hyperparams: PPOHyperparams | None = None
    interrupted: bool = False
    interrupt_signal: int | None = None

    def trigger(
        self, best: bool = True, plant: Plant | None = None
    ) -> LearnedTrigger | ShieldedTrigger | EventLevelTrigger:
        """Load the best (or last) trigger (for ``plant``; the trained plant's name if None);
        behind its shield when trained shielded."""
        return load_trigger(self.best_path if best else self.trigger_path, plant=plant)


def _env_settings(hp: PPOHyperparams) -> dict[str, Any]:
    return {"update_cost": hp.update_cost, **hp.train_env}


def _score_weights(hp: PPOHyperparams) -> dict[str, float]:
    defaults = EnvConfig(**hp.train_env)
    return {
        "update_cost": hp.update_cost,
        "state_cost": defaults.state_cost,
        "failure_penalty": defaults.failure_penalty,
        "error_cost": defaults.error_cost,
    }


def _build_env(hp: PPOHyperparams, plant: Plant, seed: int) -> Any:
    if hp.decisions == "event":
        venv: Any = VecMonitor(make_event_training_env(plant, hp.n_envs, seed, **event_env_settings(hp)))
    else:
        venv = make_training_env(
            plant,
            hp.n_envs,
            seed,
            shield_rho=hp.shield_rho,
            scenarios=hp.train_scenarios,
            scenario_scale=hp.train_scenario_scale,
            **_env_settings(hp),
        )
    if hp.normalize_observation or hp.normalize_reward:
        venv = VecNormalize(
            venv,
            norm_obs=hp.normalize_observation,
            norm_reward=hp.normalize_reward,
            clip_obs=hp.clip_observation,
            gamma=hp.gamma,
        )
    return venv


def _new_model(hp: PPOHyperparams, venv: Any, seed: int, tensorboard_dir: str | None, verbose: int) -> Any:
    return PPO(
        "MlpPolicy",
        venv,
        learning_rate=hp.learning_rate,
        n_steps=hp.n_steps,
        batch_size=hp.batch_size,
        n_epochs=hp.n_epochs,
        gamma=hp.gamma,
        gae_lambda=hp.gae_lambda,
        clip_range=hp.clip_range,
        ent_coef=hp.ent_coef,
        vf_coef=hp.vf_coef,
        max_grad_norm=hp.max_grad_norm,
        policy_kwargs={"net_arch": list(hp.net_arch), "activation_fn": torch.nn.Tanh},
        tensorboard_log=tensorboard_dir,
        seed=seed,
        device="cpu",
        verbose=verbose,
    )


def _write_config(run_dir: Path, hp: PPOHyperparams, seed: int, extra: dict[str, Any]) -> None:
    config = {
        "plant": hp.plant,
        "seed": seed,
        "hyperparams": hp.to_dict(),
        "held_out": {"seed": HELD_OUT_SEED, "validation_stream": VALIDATION_STREAM, "test_stream": TEST_STREAM},
        "versions": {
            "python": platform.python_version(),
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
        },
        **extra,
    }
    atomic_write_bytes(run_dir / CONFIG_FILE, json.dumps(config, indent=2).encode())


@contextlib.contextmanager
def _holding(lock: FolderLock, release: bool) -> Iterator[None]:
    """``lock`` held inside the block (taken if it is not held yet); released after only if ``release``."""
    if not lock.held:
        lock.__enter__()  # acquire, with the note about a stale lock taken over
    try:
        yield
    finally:
        if release:
            lock.release()


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise InvalidInputError(f"seed must be an integer from 0 to 2**32 - 1, got {seed!r}")
    return int(seed)


def run_metadata(plant: Plant, seed: int, hp: PPOHyperparams) -> dict[str, Any]:
    """The metadata every trigger file of a run starts with: the plant, the seed, the update cost,
    the training env's settings and its check period, the shield's ``rho``."""
    train_dt = float(EnvConfig(**hp.train_env).resolved(plant).dt)  # type: ignore[arg-type]
    return {
        "plant": plant.name,
        "seed": seed,
        "update_cost": hp.update_cost,
        "train_env": hp.train_env,
        "train_dt": train_dt,
        "shield_rho": hp.shield_rho,
    }


def check_run_size(hp: PPOHyperparams, plant: Plant) -> None:
    """Refuse settings whose network cannot be saved in a trigger file or whose rollout buffer is too large.

    :raises ValueError: naming the sizes and the limits.
    """
    d = 2 * plant.n + 4
    parameters = policy_parameter_count(d, 2, list(hp.net_arch))
    if 4 * parameters > DEFAULT_MAX_MEMBER_BYTES:
        raise InvalidInputError(
            f"net_arch {list(hp.net_arch)} has {parameters} parameters: its weights ({4 * parameters} bytes) would not "
            f"fit a trigger file ({DEFAULT_MAX_MEMBER_BYTES} bytes per member)"
        )
    buffer = rollout_buffer_bytes(hp.n_steps, hp.n_envs, d)
    if buffer > MAX_ROLLOUT_BYTES:
        raise InvalidInputError(
            f"n_steps {hp.n_steps} x n_envs {hp.n_envs} needs a rollout buffer of {buffer} bytes, more than "
            f"{MAX_ROLLOUT_BYTES}; use fewer steps per rollout or fewer environments"
        )


def _session(
    plant: Plant, run_dir: Path, resume: Resume | None, settings: TrainSettings, seed: int
) -> tuple[RunState, PPOHyperparams, int]:
    """The run state, hyperparameters and seed of this session, every one checked (nothing is written).

    :raises ResumeError: ``resume`` without a usable checkpoint, or a change a resumed run cannot take.
    :raises ValueError: bad settings.
    """
    seed = _check_seed(seed)
    changes = {**settings.overrides(), "train_scenarios": check_training_scenarios(settings.train_scenarios, plant)}
    checkpoint_path = run_dir / CHECKPOINT_FILE
    if resume is not None:
        if not checkpoint_path.exists():
            raise ResumeError(f"cannot resume: no checkpoint at {checkpoint_path} (train without --resume first)")
        # The whole file is vetted (no pickled member, sizes, schema, hyperparameters) before any work.
        state = read_run_state(checkpoint_path, allow_pickle=resume.allow_pickle)
        if state.plant != plant.name:
            raise ResumeError(
                f"cannot resume: {checkpoint_path} is a run for plant {state.plant!r}, not {plant.name!r}"
            )
        hp = PPOHyperparams.from_dict(state.hyperparams).with_overrides(total_timesteps=changes.pop("total_timesteps"))
        for name, value in changes.items():
            if value is not None and value != getattr(hp, name):
                raise ResumeError(
                    f"cannot resume with {name}={value!r}: the run in {run_dir} was started with "
                    f"{name}={getattr(hp, name)!r} (only the number of timesteps can change)"
                )
        if seed not in (0, state.seed):  # 0 is the default: resuming keeps the run's seed
            raise ResumeError(f"cannot resume with seed={seed}: the run in {run_dir} has seed {state.seed}")
        seed = state.seed
        state.sessions += 1
    else:
        hp = (settings.hyperparams or hyperparams_for(plant)).with_overrides(**changes)
        # "robust" in a hyperparameter file: the plant's own scenarios, stored expanded
        hp = hp.with_overrides(train_scenarios=check_training_scenarios(hp.train_scenarios, plant))
        if hp.plant != plant.name:
            raise InvalidInputError(f"hyperparameters are for plant {hp.plant!r}, not {plant.name!r}")
        if hp.batch_size > hp.n_steps * hp.n_envs:
            hp = hp.with_overrides(batch_size=hp.n_steps * hp.n_envs)
        state = RunState(plant=plant.name, seed=seed, hyperparams=hp.to_dict(), next_eval=hp.eval_freq)
        state.next_checkpoint = hp.checkpoint_freq
    check_run_size(hp, plant)
    EnvConfig(**hp.train_env).resolved(plant)  # the training env's settings for this plant
    return state, hp, seed


def _check_plant(plant: Any) -> None:
    if not isinstance(plant, Plant):
        raise InvalidTypeError(
            f"plant must be an etc_gym Plant (e.g. etc_gym.plants.get_plant(name)), got {type(plant)!r}"
        )


def _check_settings(settings: Any) -> TrainSettings:
    if settings is None:
        return TrainSettings()
    if not isinstance(settings, TrainSettings):
        raise InvalidTypeError(f"settings must be a TrainSettings, got {type(settings).__name__}")
    return settings


def check_train_settings(
    plant: Plant,
    out_dir: Path | str,
    *,
    seed: int = 0,
    settings: TrainSettings | None = None,
    resume: bool | Resume = False,
    **moved: Any,
) -> PPOHyperparams:
    """Every setting :func:`train_trigger` would take checked (with ``resume``, the checkpoint read and
    vetted whole), nothing written; the hyperparameters of the run.

    A caller that runs several trainings (``etc-gym train``: the per-check trigger, then the
    event-level one) checks them all first, so a bad setting of the second is refused before the
    first writes anything.  The arguments are those of :func:`train_trigger`.

    :raises ValueError: bad settings; :raises ResumeError: ``resume`` without a usable checkpoint.
    """
    refuse_moved("check_train_settings", moved)
    _check_plant(plant)
    return _session(plant, Path(out_dir), Resume.of(resume), _check_settings(settings), seed)[1]


def train_trigger(
    plant: Plant,
    out_dir: Path | str = "runs/example1",
    *,
    seed: int = 0,
    settings: TrainSettings | None = None,
    resume: bool | Resume = False,
    report: TrainReporting | None = None,
    folder_lock: FolderLock | None = None,
    initialize: Callable[[Any], None] | None = None,
    **moved: Any,
) -> TrainResult:
    """Train (or continue training) a PPO trigger for ``plant``.

    The run folder is locked while the run writes to it (:class:`etc_gym.locks.FolderLock`): a
    second run on the same folder refuses at once instead of mixing its files with this one's.
    Every setting (and a checkpoint to resume) is checked before the lock is taken, so a refused
    run creates nothing.

    An interruption (``KeyboardInterrupt``, or :class:`etc_gym.interrupts.Interrupted` for SIGTERM
    under the command line) at any moment leaves the last good checkpoint on disk: during
    training the run is checkpointed where it stopped (at the start of the unfinished rollout;
    an update in progress is finished first), during the final validation it is checkpointed
    unscored, and the final files are written with signals held back
    (:func:`etc_gym.interrupts.deferred_interrupts`).  The result then has
    ``interrupted=True`` and ``interrupt_signal`` set; continue with ``resume=True``.

    :param plant: the plant (its hyperparameters come from :func:`etc_gym.agents.hyperparams.hyperparams_for`
        unless ``settings.hyperparams`` is given).
    :param out_dir: run folder.
    :param seed: training seed (network initialization, sampling, training initial states), an
        integer from 0 to ``2**32 - 1``; resuming keeps the run's (0, the default, or the same).
    :param settings: what to train (:class:`~etc_gym.agents.train_settings.TrainSettings`: the
        hyperparameters, ``total_timesteps``, ``update_cost``, ``n_envs``, ``shield_rho``, robust
        training); None: the plant's hyperparameters as they are.
    :param resume: continue from ``out_dir/checkpoint.zip`` (True, or a
        :class:`~etc_gym.agents.train_settings.Resume` to accept an old pickled checkpoint): the step
        count, the learning curve, the best score and the normalization statistics continue; the
        hyperparameters of the checkpoint are kept (only ``settings.total_timesteps`` may change).
    :param report: how the run reports (:class:`~etc_gym.agents.train_settings.TrainReporting`:
        progress bar, TensorBoard logs, SB3's verbosity, an extra callback); None: a progress bar.
    :param folder_lock: a :class:`~etc_gym.locks.FolderLock` of ``out_dir`` that this function takes
        after the settings are checked (if it is not held yet) and leaves held for the caller to
        release: the command line holds the run folder so from training through the comparison.
        None: a lock taken and released here.
    :param initialize: called with a new PPO model (not on ``resume``) before training, e.g. to load
        a cloned network (:func:`etc_gym.agents.imitation.train_imitation`); the initial network is
        then validated first, at the first step, so the best trigger is never worse than it.
    :raises ValueError: unknown plant or bad settings (also ``shield_rho`` outside ``[0, 1)``, an
        unknown training scenario, a non-positive scenario scale, a negative seed, a network too
        large for a trigger file or a rollout buffer above ``MAX_ROLLOUT_BYTES``).
    :raises TypeError: a keyword of the old flat signature (``total_timesteps=``, ``progress_bar=``,
        ...): the message names the settings object it moved to.
    :raises ResumeError: ``resume`` without a usable checkpoint.
    :raises etc_gym.locks.FolderLockedError: another process (a run or a sweep) is writing to ``out_dir``.
    """
    refuse_moved("train_trigger", moved)
    _check_plant(plant)
    run_dir = Path(out_dir)
    if folder_lock is not None and not folder_lock.is_lock_of(run_dir):
        raise InvalidInputError(f"folder_lock must be the lock of {run_dir}, got the one of {folder_lock.folder}")
    settings = _check_settings(settings)
    resumed = Resume.of(resume)
    if report is None:
        report = TrainReporting()
    elif not isinstance(report, TrainReporting):
        raise InvalidTypeError(f"report must be a TrainReporting, got {type(report).__name__}")
    resuming = resumed is not None
    allow_pickle = resumed is not None and resumed.allow_pickle
    # Every setting (and a checkpoint to resume, vetted whole) is checked before the lock creates
    # anything: a refused run leaves the folder as it was.
    _session(plant, run_dir, resumed, settings, seed)
    with _holding(folder_lock or FolderLock(run_dir, "training run"), release=folder_lock is None):
        remove_stale_temp_files(run_dir)  # left by writes a kill -9 interrupted; we hold the lock
        torch.set_num_threads(1)  # the machine is shared; small networks gain nothing from threads
        checkpoint_path = run_dir / CHECKPOINT_FILE
        state, hp, seed = _session(plant, run_dir, resumed, settings, seed)  # again, under the lock
        if not resuming and checkpoint_path.exists():
            print(
                f"note: starting a new run in {run_dir}; its previous checkpoint is replaced (use resume to continue)"
            )
        run_dir.mkdir(parents=True, exist_ok=True)

        tensorboard_dir = None
        if report.tensorboard:
            if tensorboard_available():
                tensorboard_dir = str(run_dir / "tensorboard")
            else:
                print("tensorboard is not installed: no TensorBoard logs (pip install tensorboard)")

        venv = _build_env(hp, plant, seed)
        if resuming:
            model = load_checkpoint(
                checkpoint_path,
                venv,
                allow_pickle=allow_pickle,
                tensorboard_log=tensorboard_dir,
                verbose=report.verbose,
            ).model
        else:
            model = _new_model(hp, venv, seed, tensorboard_dir, report.verbose)
            if initialize is not None:
                initialize(model)
                state.next_eval = 0  # the initial network is scored first

        session_start = time.perf_counter()
        metadata = run_metadata(plant, seed, hp)
        if hp.decisions == "event":  # one decision per update: the holds the actions stand for
            metadata.update(event_metadata(hp, venv))
        if hp.train_scenarios is not None:  # robust training (nominal runs keep their metadata as before)
            metadata["train_scenarios"] = list(hp.train_scenarios)
            metadata["train_scenario_scale"] = hp.train_scenario_scale
        # config.json describes the run its checkpoint holds: written after each checkpoint (a refused write,
        # e.g. a full disk, leaves the previous config.json beside the previous checkpoint)
        checkpointer = CheckpointCallback(
            state,
            checkpoint_path,
            hp.checkpoint_freq,
            session_start,
            on_save=lambda: _write_config(run_dir, hp, seed, {"sessions": state.sessions}),
        )
        evaluator = EvaluationCallback(
            state,
            plant,
            validation_initial_states(plant, hp.n_validation_states),
            hp.eval_freq,
            _score_weights(hp),
            run_dir / BEST_FILE,
            run_dir / CURVE_FILE,
            metadata,
            session_start=session_start,
            horizon=hp.eval_horizon,
        )
        callbacks = [checkpointer, evaluator]
        if report.progress_bar:
            callbacks.append(ProgressBarCallback(hp.total_timesteps))
        if report.callback is not None:
            callbacks.append(report.callback)

        remaining = hp.total_timesteps - model.num_timesteps
        interrupt: KeyboardInterrupt | None = None
        if remaining > 0:
            try:
                try:
                    model.learn(
                        total_timesteps=remaining,
                        callback=CallbackList(callbacks),
                        reset_num_timesteps=not resuming,
                        tb_log_name="ppo",
                        progress_bar=False,
                    )
                finally:
                    checkpointer.release_signals()  # a signal held during the last update arrives here
            except KeyboardInterrupt as exc:
                interrupt = exc
                if checkpointer.collecting:
                    # The steps of the unfinished rollout were never trained on: the run continues
                    # from the start of that rollout (network and optimizer are as they were there).
                    steps = checkpointer.last_rollout_start
                    model.num_timesteps = steps
                    state.curve = [p for p in state.curve if p["timesteps"] <= steps]
                # else: between an update and the next rollout (signals wait for updates to finish):
                # every step counted was trained on.
                steps = model.num_timesteps
                state.next_eval = (steps // hp.eval_freq + 1) * hp.eval_freq
        if remaining <= 0:  # nothing to train: callbacks still need the model and a logger
            model.set_logger(configure_logger(None, []))
            for cb in (checkpointer, evaluator):
                cb.init_callback(model)
        for cb in (checkpointer, evaluator):  # the step count the final score and checkpoint are for
            cb.num_timesteps = model.num_timesteps
        # A final evaluation so the last trigger is scored too (skipped if this step was just evaluated).
        if interrupt is None and (not state.curve or state.curve[-1]["timesteps"] != model.num_timesteps):
            scored = len(state.curve)
            try:
                evaluator.evaluate_now()
            except KeyboardInterrupt as exc:  # the run is trained; only its last score is missing
                interrupt = exc
                del state.curve[scored:]
                state.next_eval = model.num_timesteps  # resume scores it first
        with deferred_interrupts():  # the checkpoint and the triggers are written whole, signals or not
            checkpointer.save()  # and config.json after it
            final = LearnedTrigger.from_model(
                model, plant, model.get_vec_normalize_env(), {**metadata, "timesteps": int(model.num_timesteps)}
            )
            final.save(run_dir / FINAL_FILE)
            best_path = run_dir / BEST_FILE
            if not best_path.exists():
                final.save(best_path)
            write_curve_csv(run_dir / CURVE_FILE, state.curve)
        venv.close()
        return TrainResult(
            run_dir=run_dir,
            trigger_path=run_dir / FINAL_FILE,
            best_path=best_path,
            timesteps=int(model.num_timesteps),
            train_seconds=float(state.train_seconds),
            curve=list(state.curve),
            hyperparams=hp,
            interrupted=interrupt is not None,
            interrupt_signal=None if interrupt is None else exit_code(interrupt) - 128,
        )
