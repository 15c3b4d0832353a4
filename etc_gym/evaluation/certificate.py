"""The certificate measured on the exact states, and the longest certified time-triggered period.

The certificate of :mod:`etc_gym.baselines.certified` is
``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))`` at check instants.  Here it is measured on
the environment's float64 states (the shield itself decides on float32 observations):

* a check period is an **avoidable breach** when the control was held, ``V`` after the period
  broke the certificate, and updating at that check instant would have kept it;
* a check instant is an **unavoidable breach** when holding and updating both break it (``V``
  is only a local Lyapunov function), whatever the policy did.

:func:`evaluate_certified` is :func:`etc_gym.evaluation.evaluate` with these counts (per episode
``breaches_avoidable`` / ``breaches_unavoidable``; pooled in ``aggregate``) and, for a shield, its
counters (``settings["shield"]``: checks, the wrapped policy's own updates, forced updates,
unavoidable instants).  :func:`longest_certified_period` searches the longest time-triggered
period ``k dt`` with no avoidable breach from given starts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etc_gym.baselines.nominal import certificate
from etc_gym.baselines.rules import TimeTriggered
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.rollouts import CertifiedModel, check_rho
from etc_gym.errors import InvalidInputError
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.evaluation.runner import evaluate, reset_policy_counters, resolve_initial_states
from etc_gym.plants.numeric import Plant
from etc_gym.protocols import Trigger

__all__ = ["CertifiedPeriod", "evaluate_certified", "longest_certified_period", "periodic_avoidable_breaches"]


def evaluate_certified(
    policy: Trigger,
    initial_states: np.ndarray | str | int = "reference",
    *,
    rho: float = 0.0,
    plant: Plant | None = None,
    config: EnvConfig | None = None,
    seed: int = 0,
    reference: bool = True,
    deviation: bool = True,
    rtol: float = 0.0,
    record_trajectory: bool = False,
) -> EvaluationResult:
    """:func:`etc_gym.evaluation.evaluate` counting avoidable and unavoidable breaches of the
    certificate with ``rho`` (see the module docstring).

    :raises ShieldError: ``rho`` outside ``[0, 1)`` (a ``ValueError``).
    """
    rho = check_rho(rho)
    reset_policy_counters(policy)
    result = evaluate(
        policy,
        initial_states,
        plant=plant,
        config=config,
        seed=seed,
        reference=reference,
        deviation=deviation,
        certificate_rho=rho,
        certificate_rtol=rtol,
        record_trajectory=record_trajectory,
    )
    counters = getattr(policy, "counters", None)
    if isinstance(counters, dict):
        result.settings["shield"] = dict(counters)
    return result


@dataclass
class CertifiedPeriod:
    """Outcome of :func:`longest_certified_period`.

    :param k: the longest period in check periods (0: even ``dt`` breaks it avoidably).
    :param period: ``k dt`` in seconds.
    :param result: the evaluation at ``k`` (None for ``k = 0``).
    :param next_fails: ``k + 1`` has an avoidable breach (False when ``k`` hit ``k_max``).
    :param probes: avoidable breaches per probed ``k``.
    """

    k: int
    period: float
    result: EvaluationResult | None
    next_fails: bool
    probes: dict[int, int] = field(default_factory=dict)


def longest_certified_period(
    plant: Plant,
    initial_states: np.ndarray | str | int = "reference",
    *,
    rho: float = 0.0,
    config: EnvConfig | None = None,
    seed: int = 0,
    k_max: int | None = None,
    verbose: bool = False,
) -> CertifiedPeriod:
    """Longest time-triggered period ``k dt`` with no avoidable breach from ``initial_states``.

    Grows ``k`` geometrically to the first failing value, then bisects: this assumes that "no
    avoidable breach" is monotone in ``k`` (checked: ``k + 1`` is probed and reported in
    ``next_fails``).  ``k_max`` defaults to the number of check periods of the horizon.  Each
    probe simulates the starts side by side with the environment's step on the nominal model
    (:func:`periodic_avoidable_breaches`, no evaluator); the period found is then evaluated with
    :func:`evaluate_certified`, whose count must be the probe's (else ``RuntimeError``).
    """
    rho = check_rho(rho)
    config = EnvConfig() if config is None else config
    resolved = config.resolved(plant)
    dt = float(resolved.dt)  # type: ignore[arg-type]
    k_max = resolved.max_steps if k_max is None else int(k_max)
    if k_max < 1:
        raise InvalidInputError(f"k_max must be a positive integer, got {k_max!r}")
    x0 = resolve_initial_states(plant, initial_states, seed)
    model = CertifiedModel(plant, config, rho=rho)
    probed: dict[int, int] = {}

    def avoidable(k: int) -> int:
        if k not in probed:
            probed[k] = periodic_avoidable_breaches(model, x0, k, k_max_steps)
            if verbose:
                print(f"  k={k} period={k * dt * 1e3:.1f} ms avoidable={probed[k]}", flush=True)
        return probed[k]

    k_max_steps = int(resolved.max_steps)
    if avoidable(1):
        return CertifiedPeriod(0, 0.0, None, True, dict(sorted(probed.items())))
    lo, k = 1, 2
    while k < k_max and not avoidable(k):
        lo, k = k, 2 * k
    hi = min(k, k_max)
    if not avoidable(hi):
        lo = hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if avoidable(mid):
            hi = mid
        else:
            lo = mid
    next_fails = bool(avoidable(lo + 1)) if lo < k_max else False
    result = evaluate_certified(
        TimeTriggered(plant, period=lo * dt), x0, rho=rho, config=config, seed=seed, reference=False, deviation=False
    )
    if int(result.aggregate["breaches_avoidable"]) != probed[lo]:
        raise RuntimeError(
            f"the probe of period {lo} counted {probed[lo]} avoidable breaches, the evaluation "
            f"{result.aggregate['breaches_avoidable']}: the probe's simulation is not the environment's"
        )
    return CertifiedPeriod(lo, lo * dt, result, next_fails, dict(sorted(probed.items())))


def periodic_avoidable_breaches(
    model: CertifiedModel, x0: np.ndarray, k: int, max_steps: int, rtol: float = 0.0
) -> int:
    """Avoidable breaches of time-triggered control every ``k`` check periods from the starts
    ``x0``, counted as :func:`evaluate_certified` counts them (a held check period where ``V`` broke
    the certificate and updating would have kept it, on the exact states, tolerance ``rtol``),
    with the environment's step on the nominal model, all starts side by side; episodes that
    leave the domain stop there."""
    x = np.array(x0, dtype=float)
    held = x.copy()
    alive = np.ones(x.shape[0], dtype=bool)
    count = 0
    for step in range(max_steps):
        rows = np.flatnonzero(alive)
        if not rows.size:
            break
        if step % k == 0:
            held[rows] = x[rows]
        else:
            cert = certificate(model.plant, x[rows], held[rows], model.config, rho=model.rho, rtol=rtol)
            count += int(np.count_nonzero(~cert["hold_ok"] & cert["update_ok"]))
        x[rows], failed = model.step(x[rows], model.control(held[rows]))
        alive[rows[failed]] = False
    return count


def breach_summary(result: EvaluationResult) -> dict[str, Any]:
    """Updates, ``D``, avoidable / unavoidable breaches and failures of one certified evaluation."""
    agg = result.aggregate
    return {
        "updates_mean": agg["updates_mean"],
        "deviation_mean": agg.get("deviation_mean", math.nan),
        "breaches_avoidable": agg.get("breaches_avoidable"),
        "breaches_unavoidable": agg.get("breaches_unavoidable"),
        "failures": agg["failures"],
    }
