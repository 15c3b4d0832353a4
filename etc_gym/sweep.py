"""Sweeps over plants, seeds, update costs (PPO) and thresholds sigma (analytic rules).

A sweep is a list of :class:`Trial` s (built by :func:`expand_grid`). Every trial runs through
one function, :func:`run_trial`, whichever backend runs it:

* ``local`` (default): worker processes of a :class:`~concurrent.futures.ProcessPoolExecutor`,
  one per core;
* ``ray``: Ray Tune trials (a function trainable that calls :func:`run_trial`) on a running Ray
  cluster (``address``) or on a Ray instance started on this machine.

Each trial writes its own record ``<out>/trials/<trial_id>.json`` atomically. A trial that raises
is recorded with ``status = "failed"`` and its error; the others go on. Running the same sweep
again skips every trial whose record says ``status = "ok"`` (failed trials are run again).
:func:`merge_records` turns the records into one table (mean and standard deviation over
seeds), written as CSV and JSON and printed; :func:`plot_pareto` draws updates against cost per
plant, learned and analytic.

Command line: ``python train.py sweep ...`` or ``python -m etc_gym.sweep ...`` (see
``docs/sweeps.md``).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import io
import json
import math
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

__all__ = [
    "KINDS",
    "METRICS",
    "Trial",
    "SweepResult",
    "expand_grid",
    "run_trial",
    "run_trials",
    "load_records",
    "merge_records",
    "format_table",
    "write_table",
    "plot_pareto",
    "add_sweep_arguments",
    "run_sweep",
    "main",
]

KINDS = ("analytic", "ppo")
"""Trial kinds: an analytic rule at a threshold sigma, or a PPO trigger trained at an update cost."""

RECORD_VERSION = 1


# --------------------------------------------------------------------------------------------
# Trials
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trial:
    """One point of a sweep: everything needed to run it, and nothing else.

    :param kind: ``"analytic"`` (evaluate ``rule`` at ``sigma``) or ``"ppo"`` (train PPO with
        ``update_cost`` and ``seed`` for ``timesteps`` steps, then evaluate it).
    :param plant: plant name.
    :param seed: training seed (PPO); ``None`` for analytic rules, which are deterministic.
    :param rule: analytic rule name (``baselines.make_rule``); ``None`` for PPO.
    :param sigma: threshold of the analytic rule (absolute value); ``None`` for PPO.
    :param update_cost: reward cost of one update during PPO training; ``None`` for analytic rules.
    :param timesteps: PPO training budget; ``None`` for analytic rules.
    :param eval_states: number of random test states added to the plant's ``"paper"`` set: every
        trial is evaluated on ``agents.comparison_initial_states(plant, eval_states)``, the PPO pipeline's test
        states (never used in training or model selection), so every point of a Pareto plot is
        measured on the same episodes.
    :param horizon: evaluation episode length in seconds (plant default if None); PPO training
        episodes follow the plant's hyperparameter file.
    :param hyperparams: PPO only: :class:`agents.PPOHyperparams` fields that replace the plant's
        hyperparameter file (``{"n_envs": 4}``; ``plant``, ``update_cost`` and ``total_timesteps``
        are trial fields of their own). :func:`expand_grid` stores every field, resolved, so the
        id changes when the file does and a Ray worker trains exactly what the driver planned.
    """

    kind: str
    plant: str
    seed: int | None = None
    rule: str | None = None
    sigma: float | None = None
    update_cost: float | None = None
    timesteps: int | None = None
    eval_states: int = 10
    horizon: float | None = None
    hyperparams: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"trial kind must be one of {KINDS}, got {self.kind!r}")
        if not isinstance(self.plant, str) or not self.plant:
            raise ValueError(f"plant must be a plant name, got {self.plant!r}")
        if self.kind == "analytic":
            if self.rule is None or self.sigma is None:
                raise ValueError("an analytic trial needs a rule and a sigma")
            if self.update_cost is not None or self.timesteps is not None or self.seed is not None:
                raise ValueError("an analytic trial takes no seed, update_cost or timesteps")
        else:
            if self.update_cost is None or self.timesteps is None or self.seed is None:
                raise ValueError("a PPO trial needs a seed, an update_cost and timesteps")
            if self.rule is not None or self.sigma is not None:
                raise ValueError("a PPO trial takes no rule or sigma")
            forbidden = {"plant", "update_cost", "total_timesteps"} & set(self.hyperparams)
            if forbidden:
                raise ValueError(f"hyperparams must not set {sorted(forbidden)}: they are trial fields of their own")
        if self.kind == "analytic" and self.hyperparams:
            raise ValueError("an analytic trial takes no PPO hyperparams")
        if isinstance(self.eval_states, bool) or not isinstance(self.eval_states, int) or self.eval_states < 0:
            raise ValueError(
                f"eval_states must be a non-negative number of random test states, got {self.eval_states!r}"
            )
        if self.horizon is not None and not (
            isinstance(self.horizon, (int, float)) and math.isfinite(self.horizon) and self.horizon > 0
        ):
            raise ValueError(f"horizon must be a positive number of seconds or None, got {self.horizon!r}")

    # Trials go to worker processes and Ray as plain dicts.
    def to_dict(self) -> dict[str, Any]:
        """The trial as a JSON-ready dict (inverse of :meth:`from_dict`)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Trial:
        """A trial from :meth:`to_dict` output; unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown trial fields {sorted(unknown)}; allowed: {sorted(names)}")
        return cls(**data)

    @property
    def policy(self) -> str:
        """Label of the trigger: the rule name or ``"ppo"``."""
        return self.rule if self.kind == "analytic" else "ppo"

    @property
    def trial_id(self) -> str:
        """Readable, stable id; the hash covers every field, so a changed budget is a new trial."""
        canonical = json.dumps(self.to_dict(), sort_keys=True)
        digest = hashlib.sha1(canonical.encode()).hexdigest()[:8]
        if self.kind == "analytic":
            point = f"{self.rule}-sigma{self.sigma:.6g}"
        else:
            point = f"ppo-cost{self.update_cost:.6g}-seed{self.seed}"
        return f"{self.plant}-{point}-{digest}"

    @property
    def group(self) -> str:
        """Key of the merged-table row: every setting but the seed."""
        return json.dumps({k: v for k, v in self.to_dict().items() if k != "seed"}, sort_keys=True)


_TRIAL_OWN_HYPERPARAMS = ("plant", "update_cost", "total_timesteps", "notes")
"""PPO hyperparameters a trial does not carry: its own fields, and free text."""


def _tidy(value: float) -> float:
    """``value`` to 12 significant digits (0.3 * 0.01 is 0.003, not 0.0030000000000000005)."""
    return float(f"{float(value):.12g}")


def expand_grid(
    plants: Sequence[str],
    seeds: Sequence[int] = (0,),
    update_costs: Sequence[float] = (),
    update_cost_factors: Sequence[float] = (),
    rules: Sequence[str] = (),
    sigma_factors: Sequence[float] = (),
    sigmas: Sequence[float] = (),
    timesteps: int | None = None,
    eval_states: int = 10,
    horizon: float | None = None,
    hyperparams: dict[str, Any] | None = None,
) -> list[Trial]:
    """The trials of a grid: plants x seeds x update costs (PPO) and plants x rules x sigma.

    :param plants: plant names.
    :param seeds: PPO training seeds.
    :param update_costs: absolute PPO update costs, for every plant.
    :param update_cost_factors: PPO update costs as multiples of each plant's hyperparameter-file
        cost (no costs at all: no PPO trials).
    :param rules: analytic rule names (empty: no analytic trials).
    :param sigma_factors: thresholds as multiples of each plant's paper sigma.
    :param sigmas: absolute thresholds, used for every plant (besides ``sigma_factors``).
    :param timesteps: PPO training budget per trial (the plant's hyperparameter file if None).
    :param eval_states: random test states added to each plant's paper set for evaluation.
    :param horizon: evaluation episode length in seconds (plant default if None).
    :param hyperparams: overrides of PPO hyperparameters for every PPO trial.
    :raises ValueError: on an unknown plant, an empty grid or a non-positive number.
    """
    from etc_gym.plants import get_spec

    if not plants:
        raise ValueError("a sweep needs at least one plant")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {list(seeds)}")
    for name, values in (
        ("update_costs", update_costs),
        ("update_cost_factors", update_cost_factors),
        ("sigma_factors", sigma_factors),
        ("sigmas", sigmas),
    ):
        bad = [v for v in values if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0)]
        if bad or (name.startswith("sigma") and any(v == 0 for v in values)):
            allowed = "positive" if name.startswith("sigma") else "non-negative"
            raise ValueError(f"{name} must be {allowed} finite numbers, got {list(values)}")
    if horizon is not None and not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be a positive number of seconds or None, got {horizon!r}")
    if rules and not (sigma_factors or sigmas):
        raise ValueError("analytic rules need thresholds: give sigma_factors or sigmas")
    ppo = bool(update_costs or update_cost_factors)
    if ppo and not seeds:
        raise ValueError("PPO trials need at least one seed")
    if (
        ppo
        and timesteps is not None
        and (isinstance(timesteps, bool) or not isinstance(timesteps, int) or timesteps < 1)
    ):
        raise ValueError(f"timesteps must be a positive integer or None, got {timesteps!r}")
    if ppo:
        from agents.hyperparams import get_hyperparams

    common = {"eval_states": eval_states, "horizon": horizon}
    trials: list[Trial] = []
    for plant in plants:
        spec = get_spec(plant)  # unknown plant -> ValueError naming the known ones
        paper_sigma = spec.paper_sigma
        if sigma_factors and paper_sigma is None:
            from etc_gym.plants import get_plant

            paper_sigma = get_plant(plant).paper_sigma
        plant_sigmas = sorted({_tidy(f * paper_sigma) for f in sigma_factors} | {_tidy(s) for s in sigmas})
        for rule in rules:
            for sigma in plant_sigmas:
                trials.append(Trial("analytic", plant, rule=rule, sigma=sigma, **common))
        if not ppo:
            continue
        # the plant's own file: the default budget, the scale of its update cost, every setting
        file = get_hyperparams(plant).with_overrides(**(hyperparams or {}))  # unknown names -> ValueError
        budget = int(timesteps if timesteps is not None else file.total_timesteps)
        resolved = {k: v for k, v in file.to_dict().items() if k not in _TRIAL_OWN_HYPERPARAMS}
        costs = sorted({_tidy(f * file.update_cost) for f in update_cost_factors} | {_tidy(c) for c in update_costs})
        for cost in costs:
            for seed in seeds:
                trials.append(
                    Trial(
                        "ppo",
                        plant,
                        seed=int(seed),
                        update_cost=cost,
                        timesteps=budget,
                        hyperparams=resolved,
                        **common,
                    )
                )
    if not trials:
        raise ValueError("the grid is empty: give update costs (PPO) and/or rules with sigmas (analytic)")
    ids = [t.trial_id for t in trials]
    if len(set(ids)) != len(ids):
        raise ValueError("the grid has duplicate trials (repeated rules, costs or sigmas)")
    return trials


# --------------------------------------------------------------------------------------------
# Running one trial (the same function in every backend)
# --------------------------------------------------------------------------------------------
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
)
"""Metrics a trial reports: keys of ``etc_gym.evaluation.EvaluationResult.aggregate`` (pooled over
the trial's evaluation episodes; see :mod:`etc_gym.evaluation` for their definitions)."""


def _evaluate(policy: Any, plant: Any, trial: Trial, trial_dir: Path | None) -> dict[str, float]:
    """Evaluate ``policy`` on the trial's held-out test states with the project's one evaluator."""
    from agents import comparison_initial_states
    from etc_gym.evaluation import evaluate

    states = comparison_initial_states(plant.name, trial.eval_states)
    result = evaluate(policy, plant, states, horizon=trial.horizon)
    if trial_dir is not None:
        trial_dir.mkdir(parents=True, exist_ok=True)
        result.to_json(trial_dir / "evaluation.json", include_events=False)
    return {name: result.aggregate[name] for name in METRICS}


def _run_analytic(trial: Trial, trial_dir: Path | None) -> dict[str, float]:
    """The paper's rule ``trial.rule`` at threshold ``trial.sigma``, evaluated."""
    from baselines import make_rule
    from etc_gym.plants import get_plant

    plant = get_plant(trial.plant)
    return _evaluate(make_rule(trial.rule, plant, sigma=trial.sigma), plant, trial, trial_dir)


def _run_ppo(trial: Trial, trial_dir: Path | None) -> dict[str, float]:
    """Train a PPO trigger with the trial's seed and update cost, then evaluate its best model."""
    from agents import PPOHyperparams, get_hyperparams, train_trigger
    from etc_gym.plants import get_plant

    settings = {**get_hyperparams(trial.plant).to_dict(), **trial.hyperparams}
    settings.update(plant=trial.plant, update_cost=trial.update_cost, total_timesteps=trial.timesteps)

    with tempfile.TemporaryDirectory() as scratch:  # no out_dir: keep nothing
        run_dir = trial_dir / "run" if trial_dir is not None else Path(scratch)
        if trial_dir is not None and run_dir.exists():
            shutil.rmtree(run_dir)  # an earlier, unfinished attempt: its best model must not be reused
        trained = train_trigger(
            trial.plant,
            out_dir=run_dir,
            total_timesteps=trial.timesteps,
            seed=trial.seed,
            update_cost=trial.update_cost,
            hyperparams=PPOHyperparams.from_dict(settings),
            progress_bar=False,
        )
        trigger = trained.trigger(best=True)
    metrics = _evaluate(trigger, get_plant(trial.plant), trial, trial_dir)
    return {**metrics, "timesteps_trained": trained.timesteps, "train_seconds": trained.train_seconds}


RUNNERS: dict[str, Callable[[Trial, Path | None], dict[str, float]]] = {
    "analytic": _run_analytic,
    "ppo": _run_ppo,
}


def _atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def record_path(out_dir: Path | str, trial: Trial) -> Path:
    """Where the record of ``trial`` lives under ``out_dir``."""
    return Path(out_dir) / "trials" / f"{trial.trial_id}.json"


def _failure_record(trial: Trial, error: str, trace: str = "", wall_time: float = 0.0) -> dict[str, Any]:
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


def _json_safe(value: Any) -> Any:
    """``value`` with NaN and infinities as None, so the JSON is standard (readable by any tool)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def write_record(out_dir: Path | str, record: dict[str, Any]) -> Path:
    """Write a trial record atomically (NaN metrics as null); returns its path."""
    path = record_path(out_dir, Trial.from_dict(record["trial"]))
    _atomic_write_text(path, json.dumps(_json_safe(record), indent=2, sort_keys=True, allow_nan=False) + "\n")
    return path


def run_trial(trial: Trial | dict[str, Any], out_dir: Path | str | None = None) -> dict[str, Any]:
    """Run one trial and return its record; never raises for a failure of the trial itself.

    The record holds the trial, ``status`` (``"ok"`` or ``"failed"``), ``metrics`` (see
    :data:`METRICS`; an undefined one, such as the minimum inter-event time without two updates, is
    None), ``error`` and ``traceback`` on failure, and the wall time. With
    ``out_dir``, the record is also written atomically to ``<out_dir>/trials/<trial_id>.json``
    and trial artefacts (a PPO model) go to ``<out_dir>/trials/<trial_id>/``.

    :param trial: the trial, or its :meth:`Trial.to_dict`.
    :param out_dir: sweep folder (absolute paths are safest: Ray changes the working directory).
    """
    if isinstance(trial, dict):
        trial = Trial.from_dict(trial)
    _limit_threads()
    trial_dir = Path(out_dir) / "trials" / trial.trial_id if out_dir is not None else None
    start = time.perf_counter()
    try:
        metrics = RUNNERS[trial.kind](trial, trial_dir)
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
        record = _failure_record(
            trial, f"{type(exc).__name__}: {exc}", traceback.format_exc(), time.perf_counter() - start
        )
    record = _json_safe(record)  # the same record in memory, on disk and through Ray
    if out_dir is not None:
        write_record(out_dir, record)
    return record


_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _limit_threads() -> None:
    """One torch thread per trial: the workers already use every core."""
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


# --------------------------------------------------------------------------------------------
# Backends
# --------------------------------------------------------------------------------------------
def _progress(total: int, desc: str) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="trial", disable=total == 0)


def _run_local(trials: Sequence[Trial], out_dir: Path, handle: Callable[[dict[str, Any]], None], workers: int) -> None:
    """Run ``trials`` in ``workers`` spawned processes and ``handle`` each record as it arrives."""
    context = multiprocessing.get_context("spawn")  # no state (torch threads, plants) shared with us
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context)
    try:
        with _single_threaded_children():  # workers start on submit
            futures = {pool.submit(run_trial, trial.to_dict(), str(out_dir)): trial for trial in trials}
        for future in as_completed(futures):
            try:
                record = future.result()
            except Exception as exc:  # noqa: BLE001 - the worker died (crash, killed): record it
                record = _failure_record(futures[future], f"worker process failed: {type(exc).__name__}: {exc}")
                write_record(out_dir, record)
            handle(record)
    except BaseException:
        # Ctrl-C: drop the queued trials and stop the running ones (their records are not written,
        # so the next run does them again) instead of waiting for the whole queue.
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
        raise
    pool.shutdown(wait=True)


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Children started inside inherit one BLAS/OpenMP thread (set before they import numpy)."""
    saved = {var: os.environ.get(var) for var in _THREAD_VARS}
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def _tune_trainable(config: dict[str, Any]) -> None:
    """Ray Tune function trainable: :func:`run_trial` and one report of its record."""
    from ray import tune

    record = run_trial(config["trial"], config["out_dir"])
    # The record travels back as one JSON string so Tune does not flatten or alter it; the
    # driver writes it too, so it lands in ``out_dir`` even when this node cannot see that folder.
    tune.report({"record": json.dumps(_json_safe(record)), "ok": record["status"] == "ok"})


def _run_ray(
    trials: Sequence[Trial],
    out_dir: Path,
    handle: Callable[[dict[str, Any]], None],
    address: str | None,
    cpus_per_trial: float,
) -> None:
    """Run ``trials`` as Ray Tune trials and ``handle`` each record as it arrives.

    Uses the running Ray session if there is one, else connects to ``address`` (or starts Ray on
    this machine when ``address`` is None) and shuts it down at the end.
    """
    try:
        import ray
        from ray import tune
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError('the ray backend needs Ray Tune: pip install "etc-gym[ray]"') from exc

    done: set[str] = set()

    class WriteRecords(tune.Callback):
        """Writes each record on the driver the moment Tune reports it (resumable on interrupt)."""

        def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict, **info: Any) -> None:
            record = json.loads(result["record"])
            if record["trial_id"] not in done:
                done.add(record["trial_id"])
                write_record(out_dir, record)
                handle(record)

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False)
    try:
        tuner = tune.Tuner(
            tune.with_resources(_tune_trainable, {"cpu": cpus_per_trial}),
            param_space={
                "trial": tune.grid_search([trial.to_dict() for trial in trials]),
                "out_dir": str(out_dir),
            },
            tune_config=tune.TuneConfig(
                trial_dirname_creator=lambda t: Trial.from_dict(t.config["trial"]).trial_id,
                reuse_actors=True,
            ),
            run_config=tune.RunConfig(
                name=f"sweep-{time.strftime('%Y%m%d-%H%M%S')}",
                storage_path=str(out_dir / "ray_results"),
                failure_config=tune.FailureConfig(max_failures=0),
                callbacks=[WriteRecords()],
                verbose=0,
            ),
        )
        for result in tuner.fit():  # a trial with neither record nor error was stopped (Ctrl-C): run it next time
            trial = Trial.from_dict(result.config["trial"])
            if trial.trial_id not in done and result.error is not None:  # the worker died: Tune's error
                done.add(trial.trial_id)
                record = _failure_record(trial, f"ray trial failed: {result.error}")
                write_record(out_dir, record)
                handle(record)
    finally:
        if started_here:
            ray.shutdown()


@dataclass
class SweepResult:
    """What :func:`run_trials` did.

    :param records: the record of every trial of the sweep (run now or earlier), in grid order
        (without trials stopped before they finished).
    :param ran: ids of the trials run now.
    :param skipped: ids of the trials skipped because an ``ok`` record already existed.
    :param wall_time_s: wall time of this call.
    """

    records: list[dict[str, Any]]
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    wall_time_s: float = 0.0

    @property
    def failed(self) -> list[dict[str, Any]]:
        """Records of the failed trials."""
        return [r for r in self.records if r["status"] != "ok"]


def _read_record(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # missing or unreadable (an interrupted non-atomic copy): run it again


def run_trials(
    trials: Sequence[Trial],
    out_dir: Path | str,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    cpus_per_trial: float = 1.0,
    progress: bool = True,
) -> SweepResult:
    """Run every trial that has no ``ok`` record under ``out_dir`` yet.

    :param trials: trials to run (:func:`expand_grid`).
    :param out_dir: sweep folder; records go to ``<out_dir>/trials/``.
    :param backend: ``"local"`` (worker processes) or ``"ray"`` (Ray Tune trials).
    :param workers: local worker processes (default: one per core, at most one per trial).
    :param address: Ray cluster address (``"auto"``, ``"ray://host:10001"``, ...); None starts
        Ray on this machine unless a Ray session is already initialized.
    :param cpus_per_trial: CPUs Ray reserves for each trial.
    :param progress: show a progress bar.
    :raises ValueError: on an unknown backend or a bad number of workers.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if not cpus_per_trial > 0:
        raise ValueError(f"cpus_per_trial must be positive, got {cpus_per_trial!r}")
    ids = [t.trial_id for t in trials]
    if len(set(ids)) != len(ids):
        raise ValueError("duplicate trials in the sweep")
    start = time.perf_counter()
    out_dir = Path(out_dir).resolve()
    (out_dir / "trials").mkdir(parents=True, exist_ok=True)

    records: dict[str, dict[str, Any]] = {}
    todo: list[Trial] = []
    for trial in trials:
        previous = _read_record(record_path(out_dir, trial))
        if previous is not None and previous.get("status") == "ok":
            records[trial.trial_id] = previous
        else:
            todo.append(trial)
    skipped = [t for t in ids if t in records]

    if todo:
        bar = _progress(len(todo), f"sweep ({backend})") if progress else None

        def handle(record: dict[str, Any]) -> None:
            records[record["trial_id"]] = record
            if bar is not None:
                bar.update(1)
                if record["status"] != "ok":
                    bar.write(f"trial {record['trial_id']} failed: {record['error']}")

        try:
            if backend == "local":
                _run_local(todo, out_dir, handle, workers or min(os.cpu_count() or 1, len(todo)))
            else:
                _run_ray(todo, out_dir, handle, address, cpus_per_trial)
        finally:
            if bar is not None:
                bar.close()
    return SweepResult(
        records=[records[i] for i in ids if i in records],  # a trial stopped by Ctrl-C under Ray has none
        ran=[t.trial_id for t in todo],
        skipped=skipped,
        wall_time_s=time.perf_counter() - start,
    )


def load_records(out_dir: Path | str) -> list[dict[str, Any]]:
    """Every readable trial record under ``out_dir`` (sorted by trial id)."""
    paths = sorted((Path(out_dir) / "trials").glob("*.json"))
    return [r for r in (_read_record(p) for p in paths) if r is not None]


# --------------------------------------------------------------------------------------------
# Merged table and plots
# --------------------------------------------------------------------------------------------
KEY_COLUMNS = ("kind", "plant", "policy", "sigma", "update_cost", "timesteps", "eval_states", "horizon")


def merge_records(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per trial without its seed: counts, and mean and std over seeds of each metric.

    Rows are sorted by plant, kind, policy, sigma and update cost. A row has the
    :data:`KEY_COLUMNS`, ``trials``, ``ok``, ``failed``, ``seeds`` (of the ``ok`` trials) and,
    for every metric ``m`` of :data:`METRICS`, ``m_mean`` and ``m_std`` over the ``ok`` trials
    (sample standard deviation, ``ddof=1``; NaN with fewer than two, the mean NaN with none).
    """
    import numpy as np

    groups: dict[str, list[dict[str, Any]]] = {}
    for record in records:
        groups.setdefault(Trial.from_dict(record["trial"]).group, []).append(record)
    rows = []
    for members in groups.values():
        ok = [r for r in members if r["status"] == "ok"]
        first = Trial.from_dict(members[0]["trial"])
        row: dict[str, Any] = {
            name: (first.policy if name == "policy" else getattr(first, name)) for name in KEY_COLUMNS
        }
        row.update(
            trials=len(members),
            ok=len(ok),
            failed=len(members) - len(ok),
            seeds=" ".join(str(r["trial"]["seed"]) for r in ok if r["trial"]["seed"] is not None),
        )
        for name in METRICS:
            values = np.array([r["metrics"][name] for r in ok], dtype=float)  # null -> NaN
            row[f"{name}_mean"] = float(values.mean()) if values.size else math.nan
            row[f"{name}_std"] = float(values.std(ddof=1)) if values.size > 1 else math.nan
        rows.append(row)

    def order(row: dict[str, Any]) -> tuple:
        return (
            row["plant"],
            KINDS.index(row["kind"]),
            row["policy"],
            row["sigma"] if row["sigma"] is not None else -1.0,
            row["update_cost"] if row["update_cost"] is not None else -1.0,
        )

    return sorted(rows, key=order)


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


TABLE_METRICS = (
    "updates_mean",
    "inter_event_mean",
    "inter_event_min",
    "violation_rate",
    "failures",
    "cost_ratio_mean",
)


def format_table(rows: Sequence[dict[str, Any]], metrics: Sequence[str] = TABLE_METRICS) -> str:
    """The merged table as aligned text; each metric as ``mean ± std`` (std over seeds)."""
    header = ["plant", "policy", "sigma", "cost/update", "seeds ok", "failed", *metrics]
    lines = []
    for row in rows:
        cells = [
            row["plant"],
            row["policy"],
            _cell(row["sigma"]),
            _cell(row["update_cost"]),
            f"{row['ok']}/{row['trials']}",
            str(row["failed"]),
        ]
        for name in metrics:
            mean, std = row[f"{name}_mean"], row[f"{name}_std"]
            cells.append(_cell(mean) if row["ok"] < 2 else f"{_cell(mean)} ± {_cell(std)}")
        lines.append(cells)
    widths = [max(len(h), *(len(c[i]) for c in lines)) if lines else len(h) for i, h in enumerate(header)]
    text = ["  ".join(h.ljust(w) for h, w in zip(header, widths))]
    text.append("  ".join("-" * w for w in widths))
    text += ["  ".join(c.ljust(w) for c, w in zip(cells, widths)) for cells in lines]
    return "\n".join(text)


def write_table(rows: Sequence[dict[str, Any]], out_dir: Path | str, stem: str = "merged") -> tuple[Path, Path]:
    """Write the merged table as ``<stem>.csv`` and ``<stem>.json`` (atomically); returns both paths."""
    out_dir = Path(out_dir)
    columns = list(rows[0]) if rows else list(KEY_COLUMNS)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    csv_path, json_path = out_dir / f"{stem}.csv", out_dir / f"{stem}.json"
    _atomic_write_text(csv_path, buffer.getvalue())
    _atomic_write_text(json_path, json.dumps(_json_safe(list(rows)), indent=2, allow_nan=False) + "\n")
    return csv_path, json_path


def _zero_if_nan(value: float) -> float:
    return 0.0 if math.isnan(value) else value


_AXIS_LABELS = {
    "updates_mean": "control updates per episode",
    "updates_per_second": "control updates per second",
    "cost_ratio_mean": "cost ratio J / J(always update)",
    "cost_mean": "cost J = integral of |x|^2 dt",
}


def plot_pareto(
    rows: Sequence[dict[str, Any]],
    out_dir: Path | str,
    x_metric: str = "updates_mean",
    y_metric: str = "cost_ratio_mean",
) -> list[Path]:
    """One plot per plant of ``x_metric`` against ``y_metric``: analytic rules over sigma and
    PPO over update costs, with error bars of one std over seeds. Returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for plant in sorted({r["plant"] for r in rows}):
        fig, ax = plt.subplots(figsize=(6, 4.5))
        plant_rows = [r for r in rows if r["plant"] == plant and r["ok"] > 0]
        for policy in sorted({r["policy"] for r in plant_rows}):
            series = [r for r in plant_rows if r["policy"] == policy]
            learned = series[0]["kind"] == "ppo"
            series.sort(key=lambda r: r["update_cost"] if learned else r["sigma"])
            xs = [r[f"{x_metric}_mean"] for r in series]
            ys = [r[f"{y_metric}_mean"] for r in series]
            ax.errorbar(
                xs,
                ys,
                xerr=[_zero_if_nan(r[f"{x_metric}_std"]) for r in series],
                yerr=[_zero_if_nan(r[f"{y_metric}_std"]) for r in series],
                marker="o" if learned else "s",
                linestyle="-" if learned else "--",
                capsize=3,
                label="PPO (over update cost)" if learned else f"{policy} (over sigma)",
            )
            for r, x, y in zip(series, xs, ys):
                note = f"c={r['update_cost']:.3g}" if learned else f"σ={r['sigma']:.3g}"
                if r["failures_mean"]:  # a low cost can come from episodes cut short by failure
                    note += f", {r['failures_mean']:.3g} failed"
                ax.annotate(note, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xlabel(_AXIS_LABELS.get(x_metric, x_metric))
        ax.set_ylabel(_AXIS_LABELS.get(y_metric, y_metric))
        ax.set_title(f"{plant}: updates against cost (error bars: std over seeds)")
        ax.grid(True, alpha=0.3)
        if plant_rows:
            ax.legend(fontsize=8)
        fig.tight_layout()
        path = Path(out_dir) / f"pareto_{plant}.png"
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".png")
        os.close(fd)
        fig.savefig(tmp, dpi=120)
        plt.close(fig)
        os.replace(tmp, path)
        paths.append(path)
    return paths


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
def add_sweep_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the sweep options to ``parser`` (used by ``train.py sweep`` and ``python -m etc_gym.sweep``)."""
    grid = parser.add_argument_group("grid")
    grid.add_argument("--plants", nargs="+", default=["example1"], help="plant names (default: example1)")
    grid.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="PPO training seeds (default: 0 1 2)")
    grid.add_argument(
        "--update-cost-factors",
        nargs="*",
        type=float,
        default=[0.3, 1.0, 3.0],
        help="PPO update costs as multiples of each plant's hyperparameter-file cost; the flag with no value: "
        "none (default: 0.3 1 3)",
    )
    grid.add_argument("--update-costs", nargs="*", type=float, default=[], help="absolute PPO update costs")
    grid.add_argument(
        "--timesteps", type=int, default=None, help="PPO training steps per trial (default: the plant's file)"
    )
    grid.add_argument(
        "--ppo-set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a PPO hyperparameter for every PPO trial, e.g. --ppo-set n_envs=4 (repeatable)",
    )
    grid.add_argument(
        "--rules",
        nargs="*",
        default=["sigma_sf"],
        help="analytic rules; the flag with no value: no analytic trials (default: sigma_sf)",
    )
    grid.add_argument(
        "--sigma-factors",
        nargs="*",
        type=float,
        default=[0.25, 0.5, 1.0, 2.0, 4.0],
        help="thresholds as multiples of each plant's paper sigma (default: 0.25 0.5 1 2 4)",
    )
    grid.add_argument("--sigmas", nargs="*", type=float, default=[], help="absolute thresholds, for every plant")
    grid.add_argument(
        "--eval-states",
        type=int,
        default=10,
        help="random test states added to the paper's set for every evaluation (default: 10)",
    )
    grid.add_argument("--horizon", type=float, default=None, help="evaluation episode length in s (plant default)")
    run = parser.add_argument_group("execution")
    run.add_argument("--backend", choices=["local", "ray"], default="local", help="local processes or Ray Tune")
    run.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    run.add_argument("--address", default=None, help="Ray cluster address, e.g. auto or ray://head:10001")
    run.add_argument("--cpus-per-trial", type=float, default=1.0, help="CPUs Ray reserves per trial (default: 1)")
    run.add_argument("--out", default="runs/sweep", help="sweep folder (default: runs/sweep)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--dry-run", action="store_true", help="list the trials (and whether done) and exit")
    return parser


def _parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["n_envs=4", "net_arch=[32, 32]"]`` -> ``{"n_envs": 4, "net_arch": [32, 32]}`` (JSON values, else text)."""
    overrides: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--ppo-set takes NAME=VALUE, got {item!r}")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        overrides[name.strip()] = value
    return overrides


def run_sweep(args: argparse.Namespace) -> int:
    """Run the sweep described by parsed :func:`add_sweep_arguments` options; returns an exit code
    (0 when every trial is ``ok``, 1 when some failed, 2 on bad input)."""
    if args.backend != "ray" and args.address is not None:
        print("error: --address is only used with --backend ray", file=sys.stderr)
        return 2
    try:
        trials = expand_grid(
            plants=args.plants,
            seeds=args.seeds,
            update_costs=args.update_costs,
            update_cost_factors=args.update_cost_factors,
            hyperparams=_parse_overrides(args.ppo_set),
            rules=args.rules,
            sigma_factors=args.sigma_factors,
            sigmas=args.sigmas,
            timesteps=args.timesteps,
            eval_states=args.eval_states,
            horizon=args.horizon,
        )
        _check_rules(args.rules)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out_dir = Path(args.out)
    print(f"sweep: {len(trials)} trials -> {out_dir.resolve()} (backend {args.backend})")
    if args.dry_run:
        for trial in trials:
            previous = _read_record(record_path(out_dir, trial))
            print(f"{trial.trial_id}  {previous['status'] if previous else 'to run'}")
        return 0
    try:
        result = run_trials(
            trials,
            out_dir,
            backend=args.backend,
            workers=args.workers,
            address=args.address,
            cpus_per_trial=args.cpus_per_trial,
            progress=not args.no_progress,
        )
    except (ValueError, RuntimeError, ConnectionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        done = sum(1 for t in trials if (_read_record(record_path(out_dir, t)) or {}).get("status") == "ok")
        print(f"\ninterrupted: {done}/{len(trials)} trials done; run the same command to continue", file=sys.stderr)
        return 130
    rows = merge_records(result.records)
    csv_path, json_path = write_table(rows, out_dir)
    plots = plot_pareto(rows, out_dir)
    print(format_table(rows))
    print(
        f"\n{len(result.ran)} trials run, {len(result.skipped)} skipped (already done), "
        f"{len(result.failed)} failed; wall time {result.wall_time_s:.1f} s"
    )
    for record in result.failed:
        print(f"  FAILED {record['trial_id']}: {record['error']}")
    print(f"table: {csv_path}, {json_path}")
    print("plots: " + ", ".join(str(p) for p in plots))
    return 1 if result.failed else 0


def _check_rules(rules: Sequence[str]) -> None:
    """Unknown rule names fail before any trial runs."""
    if not rules:
        return
    try:
        import baselines
    except ImportError:  # pragma: no cover
        return
    sweepable = sorted(name for name, cls in baselines.RULE_CLASSES.items() if issubclass(cls, baselines.ThresholdRule))
    unknown = [r for r in rules if r not in sweepable]
    if unknown:
        raise ValueError(f"rules {unknown} cannot be swept over sigma; rules with a threshold sigma: {sweepable}")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m etc_gym.sweep``: parse ``argv`` and :func:`run_sweep`."""
    prog = "train.py sweep" if Path(sys.argv[0]).name == "train.py" else "python -m etc_gym.sweep"
    parser = add_sweep_arguments(argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0]))
    return run_sweep(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
