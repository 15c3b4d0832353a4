"""Running one trial, the same function in every backend, and its record on disk."""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from etc_gym.agents import PPOHyperparams, comparison_initial_states, hyperparams_for, train_trigger
from etc_gym.agents.train_settings import TrainReporting, TrainSettings
from etc_gym.atomic import atomic_write_text, read_regular_file
from etc_gym.baselines import make_rule
from etc_gym.envs.config import EnvConfig
from etc_gym.errors import EtcGymWarning, InvalidInputError
from etc_gym.evaluation.robustness import Perturbation, check_robustness
from etc_gym.evaluation.runner import evaluate
from etc_gym.evaluation.schedule import search_certified_schedules
from etc_gym.experiments.sweep.grid import EXACT_SCHEDULE, Trial
from etc_gym.messages import one_line
from etc_gym.plants.numeric import Plant

__all__ = [
    "METRICS",
    "ROBUSTNESS_METRICS",
    "SWEEP_ROBUSTNESS",
    "RUNNERS",
    "run_trial",
    "record_path",
    "read_record",
    "record_problem",
    "RecordWarning",
    "SWEEP_CERTIFICATE_RHO",
    "write_record",
    "failure_record",
    "load_records",
    "json_safe",
]


RECORD_VERSION = 3
"""2: the certificate metrics (``deviation_mean``, breaches) joined :data:`METRICS`; 3: strict
counting (breaches at updates, the smallest certificate margin) and the robustness metrics."""


ROBUSTNESS_METRICS: tuple[str, ...] = (
    "perturbed_updates_mean",
    "perturbed_breaches_avoidable",
    "perturbed_failures",
    "finer_updates_mean",
    "finer_breaches_avoidable",
    "finer_failures",
)
"""The robustness column of a certified trial (a rule of ``CERTIFIED_RULES`` or a PPO trial behind
the shield): the same trigger from :data:`SWEEP_ROBUSTNESS`'s perturbed copies of the evaluation
starts and with its finer integrator (:func:`etc_gym.evaluation.check_robustness`); null for
the other trials."""

SWEEP_ROBUSTNESS = Perturbation()
"""The robustness check's settings: 8 copies per start at ``eps = 1e-6``, 2x the substeps."""

METRICS: tuple[str, ...] = (
    "updates_mean",
    "updates_per_second",
    "inter_event_min",
    "inter_event_mean",
    "violation_rate",
    "zeno_episodes",
    "failures",
    "cost_mean",
    "cost_ratio_mean",
    "final_norm_max",
    "deviation_mean",
    "breaches_avoidable",
    "breaches_unavoidable",
    "breaches_at_updates",
    "certificate_margin_min",
    *ROBUSTNESS_METRICS,
)
"""Metrics a trial reports: keys of ``etc_gym.evaluation.EvaluationResult.aggregate`` (pooled over
the trial's evaluation episodes; see :mod:`etc_gym.evaluation` for their definitions), and the
:data:`ROBUSTNESS_METRICS`.  ``D`` (``deviation_mean``) is measured against the continuous
controller from the same start, the breaches (strictly: any growth of ``V``) against the
certificate with :data:`SWEEP_CERTIFICATE_RHO`."""

SWEEP_CERTIFICATE_RHO = 0.0
"""The certificate every trial's breaches are counted against (``V`` non-increasing at checks)."""


def _evaluate(policy: Any, plant: Plant, trial: Trial, trial_dir: Path | None) -> dict[str, float]:
    """Evaluate ``policy`` on the trial's held-out test states with the project's one evaluator
    (and, for a certified trial on the nominal model, its robustness check)."""
    states = comparison_initial_states(plant, trial.eval_states)
    config = (
        EnvConfig(horizon=trial.horizon)
        if trial.eval_scenario is None
        else EnvConfig(horizon=trial.horizon, scenario=trial.eval_scenario)
    )
    result = evaluate(policy, states, plant=plant, config=config, certificate_rho=SWEEP_CERTIFICATE_RHO)
    if trial_dir is not None:
        trial_dir.mkdir(parents=True, exist_ok=True)
        result.to_json(trial_dir / "evaluation.json", include_events=False)
    metrics = {name: result.aggregate[name] for name in METRICS if name not in ROBUSTNESS_METRICS}
    robust = {name: math.nan for name in ROBUSTNESS_METRICS}
    certified = trial.rho is not None or trial.shield_rho is not None
    if certified and trial.eval_scenario is None:
        check = check_robustness(
            policy, plant, states, rho=SWEEP_CERTIFICATE_RHO, config=config, perturbation=SWEEP_ROBUSTNESS
        )
        summary = check.summary()
        for name in ("perturbed", "finer"):
            robust[f"{name}_updates_mean"] = summary[name]["updates_mean"]
            robust[f"{name}_breaches_avoidable"] = summary[name]["breaches_avoidable"]
            robust[f"{name}_failures"] = summary[name]["failures"]
    return {**metrics, **robust}


def _run_analytic(trial: Trial, plant: Plant, trial_dir: Path | None) -> dict[str, float]:
    """The rule ``trial.rule`` at threshold ``trial.sigma`` (a certified rule: at ``trial.rho``), evaluated."""
    if trial.rule is None:
        raise InvalidInputError(f"trial {trial.trial_id} is not an analytic trial: it has no rule")
    if trial.rule == EXACT_SCHEDULE:  # searched from the trial's own evaluation starts, then replayed
        if trial.eval_scenario is not None:
            raise InvalidInputError("the open-loop schedule is searched on the nominal model: no eval_scenario")
        states = comparison_initial_states(plant, trial.eval_states)
        found = search_certified_schedules(
            plant,
            states,
            rho=trial.rho or 0.0,
            config=EnvConfig(horizon=trial.horizon),
            validation=None,  # the robustness metrics replay it perturbed
            progress=False,
        )
        metrics = _evaluate(found.trigger(plant, EnvConfig(horizon=trial.horizon)), plant, trial, trial_dir)
        return {**metrics, "search_seconds": found.seconds, "verified": float(found.verified)}
    if trial.rho is not None:
        return _evaluate(make_rule(trial.rule, plant, rho=trial.rho), plant, trial, trial_dir)
    return _evaluate(make_rule(trial.rule, plant, sigma=trial.sigma), plant, trial, trial_dir)


def _run_ppo(trial: Trial, plant: Plant, trial_dir: Path | None) -> dict[str, float]:
    """Train a PPO trigger with the trial's seed and update cost (behind the shield with
    ``trial.shield_rho``), then evaluate its best model (behind the same shield)."""
    if trial.seed is None:
        raise InvalidInputError(f"trial {trial.trial_id} is not a PPO trial: it has no seed")
    settings = {**hyperparams_for(plant, trial.hyperparams.get("decisions", "check")).to_dict(), **trial.hyperparams}
    settings.update(plant=trial.plant, update_cost=trial.update_cost, total_timesteps=trial.timesteps)
    settings["train_scenarios"] = None if trial.scenarios is None else list(trial.scenarios)

    with tempfile.TemporaryDirectory() as scratch:  # no out_dir: keep nothing
        run_dir = trial_dir / "run" if trial_dir is not None else Path(scratch)
        if trial_dir is not None and run_dir.exists():
            shutil.rmtree(run_dir)  # an earlier, unfinished attempt: its best model must not be reused
        trained = train_trigger(
            plant,
            out_dir=run_dir,
            seed=trial.seed,
            settings=TrainSettings(
                hyperparams=PPOHyperparams.from_dict(settings),
                total_timesteps=trial.timesteps,
                update_cost=trial.update_cost,
                shield_rho=trial.shield_rho,
            ),
            report=TrainReporting(progress_bar=False),
        )
        if trained.interrupted:  # not a finished trial: the next run of the sweep does it again
            raise RuntimeError(
                f"training was interrupted (signal {trained.interrupt_signal}) at step {trained.timesteps}"
            )
        trigger = trained.trigger(best=True, plant=plant)
    metrics = _evaluate(trigger, plant, trial, trial_dir)
    return {**metrics, "timesteps_trained": trained.timesteps, "train_seconds": trained.train_seconds}


RUNNERS: dict[str, Callable[[Trial, Plant, Path | None], dict[str, float]]] = {
    "analytic": _run_analytic,
    "ppo": _run_ppo,
}


def record_path(out_dir: Path | str, trial: Trial) -> Path:
    """Where the record of ``trial`` lives under ``out_dir``."""
    return Path(out_dir) / "trials" / f"{trial.trial_id}.json"


def failure_record(trial: Trial, error: str, trace: str = "", wall_time: float = 0.0) -> dict[str, Any]:
    return {
        "version": RECORD_VERSION,
        "trial_id": trial.trial_id,
        "trial": trial.to_dict(),
        "status": "failed",
        "error": error,
        "traceback": trace,
        "metrics": {},
        "details": {},
        "wall_time_s": wall_time,
        "host": os.uname().nodename,
    }


def json_safe(value: Any) -> Any:
    """``value`` with NaN and infinities as None, so the JSON is standard (readable by any tool)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def write_record(out_dir: Path | str, record: dict[str, Any]) -> Path:
    """Write a trial record atomically (NaN metrics as null); returns its path."""
    path = record_path(out_dir, Trial.from_dict(record["trial"]))
    atomic_write_text(path, json.dumps(json_safe(record), indent=2, sort_keys=True, allow_nan=False) + "\n")
    return path


def run_trial(trial: Trial | dict[str, Any], plant: Plant, out_dir: Path | str | None = None) -> dict[str, Any]:
    """Run one trial and return its record; never raises for a failure of the trial itself.

    The record holds the trial, ``status`` (``"ok"`` or ``"failed"``), ``metrics`` (see
    :data:`METRICS`; an undefined one, such as the minimum inter-event time without two updates, is
    None), ``error`` and ``traceback`` on failure, and the wall time. With
    ``out_dir``, the record is also written atomically to ``<out_dir>/trials/<trial_id>.json``
    and trial artefacts (a PPO model) go to ``<out_dir>/trials/<trial_id>/``.

    :param trial: the trial, or its :meth:`Trial.to_dict`.
    :param plant: the trial's plant (it travels with the work: pickled by value to worker processes).
    :param out_dir: sweep folder (absolute paths are safest: Ray changes the working directory).
    """
    if isinstance(trial, dict):
        trial = Trial.from_dict(trial)
    _limit_threads()
    trial_dir = Path(out_dir) / "trials" / trial.trial_id if out_dir is not None else None
    start = time.perf_counter()
    try:
        if plant.name != trial.plant or (trial.model and plant.fingerprint != trial.model):
            raise InvalidInputError(
                f"trial {trial.trial_id} is for plant {trial.plant!r} ({trial.model}), not {plant!r}"
            )
        metrics = RUNNERS[trial.kind](trial, plant, trial_dir)
        missing = [name for name in METRICS if name not in metrics]
        if missing:
            raise RuntimeError(f"trial runner for {trial.kind!r} did not report {missing}")
        record = {
            "version": RECORD_VERSION,
            "trial_id": trial.trial_id,
            "trial": trial.to_dict(),
            "status": "ok",
            "error": None,
            "traceback": "",
            "metrics": {name: float(metrics[name]) for name in METRICS},
            "details": {k: v for k, v in metrics.items() if k not in METRICS},
            "wall_time_s": time.perf_counter() - start,
            "host": os.uname().nodename,
        }
    except Exception as exc:  # noqa: BLE001 - a failed trial must not stop the sweep
        record = failure_record(
            trial, f"{type(exc).__name__}: {exc}", traceback.format_exc(), time.perf_counter() - start
        )
    record = json_safe(record)  # the same record in memory, on disk and through Ray
    if out_dir is not None:
        write_record(out_dir, record)
    return record


THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _limit_threads() -> None:
    """One torch thread per trial: the workers already use every core."""
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


MAX_RECORD_BYTES = 16 * 1024**2
"""Largest trial record read (records are a few KB)."""


class RecordWarning(EtcGymWarning):
    """A trial record on disk is not a valid record: it is ignored and its trial runs again."""


def read_record(path: Path) -> dict[str, Any] | None:
    """The trial record at ``path``, or None when it is missing, unreadable or not a valid record.

    A record that does not parse (not JSON, nested too deeply, not a regular file, larger than
    :data:`MAX_RECORD_BYTES`) or fails :func:`record_problem` (a hand-edited or truncated file, a
    record of another trial, a non-finite or unknown metric) is ignored with a
    :class:`RecordWarning` naming the file, so the sweep runs the trial again instead of crashing
    in the merge or trusting made-up metrics.
    """
    try:
        data = read_regular_file(path, MAX_RECORD_BYTES)
        if data is None:
            return None  # not run yet
        record = json.loads(data)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        # unreadable (an interrupted non-atomic copy, a planted FIFO, nested past the parser): run it again
        reason = "nested too deeply" if isinstance(exc, RecursionError) else one_line(str(exc), 200)
        warnings.warn(f"ignoring trial record {path}: {reason}; the trial will run again", RecordWarning, stacklevel=2)
        return None
    problem = record_problem(record, expected_id=path.stem)
    if problem is not None:
        warnings.warn(f"ignoring trial record {path}: {problem}; the trial will run again", RecordWarning, stacklevel=2)
        return None
    return record


def record_problem(record: Any, expected_id: str | None = None) -> str | None:
    """Why ``record`` is not a valid trial record (None when it is one).

    Checks the schema :func:`run_trial` writes: a JSON object of this record version, whose
    ``trial`` parses and has the record's ``trial_id`` (and the file's name), ``status`` ``"ok"`` or
    ``"failed"``, no metric outside :data:`METRICS`, and for ``"ok"`` a finite number or null for
    every metric of :data:`METRICS`.
    """
    if not isinstance(record, dict):
        return f"a record is a JSON object, got {type(record).__name__}"
    if record.get("version") != RECORD_VERSION:
        return f"record version {record.get('version')!r} is not {RECORD_VERSION}"
    if record.get("status") not in ("ok", "failed"):
        return f"status must be 'ok' or 'failed', got {record.get('status')!r}"
    if not isinstance(record.get("trial"), dict):
        return "it has no 'trial' object"
    try:
        trial = Trial.from_dict(record["trial"])
    except Exception as exc:  # noqa: BLE001 - any malformed trial makes the record invalid
        return f"its 'trial' does not parse ({type(exc).__name__}: {exc})"
    if record.get("trial_id") != trial.trial_id or (expected_id is not None and expected_id != trial.trial_id):
        return f"trial_id {record.get('trial_id')!r} does not match its trial ({trial.trial_id})"
    metrics = record.get("metrics")
    if not isinstance(metrics, dict):
        return "it has no 'metrics' object"
    unknown = sorted(map(str, set(metrics) - set(METRICS)))
    if unknown:
        return f"metrics {unknown[:8]} are not metrics of a trial (known: {list(METRICS)})"
    if record["status"] == "ok":
        bad = [
            name
            for name in METRICS
            if name not in metrics
            or not (
                metrics[name] is None
                or (
                    isinstance(metrics[name], (int, float))
                    and not isinstance(metrics[name], bool)
                    and math.isfinite(metrics[name])
                )
            )
        ]
        if bad:
            return f"metrics {bad} are missing or not numbers (finite numbers; null where undefined)"
    return None


def load_records(out_dir: Path | str) -> list[dict[str, Any]]:
    """Every readable trial record under ``out_dir`` (sorted by trial id)."""
    paths = sorted((Path(out_dir) / "trials").glob("*.json"))
    return [r for r in (read_record(p) for p in paths) if r is not None]
