"""Jobs of the reproduction: one evaluation each, run in this process or in a pool of workers."""

from __future__ import annotations

import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from etc_gym.envs.config import EnvConfig
from etc_gym.errors import InvalidInputError
from etc_gym.evaluation.continuous import evaluate_exact
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.evaluation.runner import evaluate
from etc_gym.interrupts import check_interrupt, completed_interruptibly
from etc_gym.protocols import Trigger

__all__ = ["Job", "run_job", "run_all"]


@dataclass(frozen=True)
class Job:
    """One evaluation of an analytic rule (objects pickle by value, so a job goes to a worker as it is).

    :param key: unique name of the run.
    :param rule: the rule (an :mod:`etc_gym.baselines` rule; its plant is the job's plant).
    :param initial: initial-set name or an ``(N, n)`` array of states.
    :param horizon: episode length.
    :param mode: ``"continuous"`` (exact events) or ``"check_instants"`` (environment).
    :param dt: check period (``check_instants``) or sampling grid (``continuous``); plant's if None.
    :param record_trajectory: keep states for plots.
    :param reference: compute the cost ratio against always-update / continuous control.
    :param weight: rough cost, for the progress bar.
    """

    key: str
    rule: Trigger
    initial: Any = "paper"
    horizon: float = 1.0
    mode: str = "continuous"
    dt: float | None = None
    record_trajectory: bool = False
    reference: bool = True
    weight: float = 1.0


def run_job(job: Job) -> EvaluationResult:
    """Run one :class:`Job` (in this process)."""
    start = time.perf_counter()
    initial = job.initial if isinstance(job.initial, str) else np.array(job.initial, dtype=float)
    with warnings.catch_warnings():
        # overflow in rejected solver trial steps, the MIP's Taylor-series notice
        warnings.filterwarnings("ignore", category=RuntimeWarning)
        warnings.filterwarnings("ignore", message=".*not polynomial.*")
        if job.mode == "continuous":
            result = evaluate_exact(
                job.rule,
                initial,
                horizon=job.horizon,
                sample_period=job.dt,
                reference=job.reference,
                record_trajectory=job.record_trajectory,
                max_events=2_000_000,
            )
        elif job.mode == "check_instants":
            result = evaluate(
                job.rule,
                initial,
                config=EnvConfig(dt=job.dt, horizon=job.horizon),
                reference=job.reference,
                record_trajectory=job.record_trajectory,
            )
        else:
            raise InvalidInputError(f"unknown mode {job.mode!r}; allowed: 'continuous', 'check_instants'")
    result.settings["wall_time_s"] = time.perf_counter() - start
    return result


def run_all(jobs: list[Job], workers: int, desc: str) -> dict[str, EvaluationResult]:
    """Run every job (``workers`` processes, heaviest first) with a progress bar; results by key."""
    results: dict[str, EvaluationResult] = {}
    total = sum(j.weight for j in jobs)
    with tqdm(total=total, desc=desc, unit="run-s", bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} [{elapsed}]") as bar:
        if workers <= 1:
            for job in jobs:
                check_interrupt()  # a safe point between jobs
                results[job.key] = run_job(job)
                bar.update(job.weight)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(run_job, job): job for job in sorted(jobs, key=lambda j: -j.weight)}
                for fut in completed_interruptibly(futures):
                    job = futures[fut]
                    results[job.key] = fut.result()
                    bar.update(job.weight)
    return results
