"""Continuous monitoring: exact event times (zero crossings of the triggering function).

The paper simulates its triggering rules by integrating the held-input ODE and stopping when
the rule's condition becomes true.  :func:`simulate_exact` does the same: between events it
integrates ``x' = f(x, K(x(t_i)))`` with DOP853 at tight tolerances and a terminal event on the
rule's triggering function ``rule.trigger_function(x, x(t_i), t - t_i)`` crossing zero upwards;
at the event the control is updated and a new segment starts.  Inter-event statistics therefore
do not depend on any check period.  A second terminal event stops the episode when the state
leaves the plant's domain.

Two solvers with the same semantics (``solver=``): ``"fast"`` (default,
:mod:`etc_gym.evaluation.fast_events`: scipy's DOP853 step sequence, dense output and ``brentq``
event location replayed in code generated for the plant, on Python floats; about 0.07 ms of CPU
per event on the MIP) and ``"solve_ivp"`` (the reference: :func:`scipy.integrate.solve_ivp`
with event functions, restarted at every event; about 1 ms per event).  Both take the same
steps, so their event times agree to about 1e-11 s (tested to 1e-9 s).

How a rule is monitored is its own declaration, ``rule.monitoring``: ``"event"`` (the triggering
function's zero crossings), ``"periodic"`` (segments of exactly ``rule.period``), ``"continuous"``
(the continuous controller ``u = K(x(t))``: no events, its record has the single update at
``t_0``) or ``"never"`` (``K(x_0)`` held to the horizon).

The result has the same structure as :func:`etc_gym.evaluation.evaluate` (an
:class:`~etc_gym.evaluation.results.EvaluationResult` with ``mode="continuous"``), so the same tables and
files come out.  Quantities the environment measures per check period are measured on a
sampling grid of period ``sample_period`` (default: the plant's check period) using the
solver's dense output: ``V`` growth (``violations``, ``steps`` = grid intervals) and, with
``record_trajectory``, the states for plots.  ``J = int |x|^2 dt`` is integrated as an extra ODE
state.  The Zeno floor is ``zeno_floor`` (default 1e-6 s): inter-event times at or below it count
towards ``zeno_run``; ``max_events`` bounds the number of events per episode (a Zeno-like rule
is stopped there and the record says so in ``truncated_by_max_events``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp
from tqdm.auto import tqdm

from etc_gym.checks import positive_number
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.evaluation.fast_events import simulate_fast
from etc_gym.evaluation.metrics import ZENO_MIN_RUN, EpisodeRecord, aggregate_metrics, episode_metrics
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.evaluation.runner import policy_description, policy_plant, resolve_initial_states
from etc_gym.plants.numeric import Plant

__all__ = ["simulate_exact", "evaluate_exact", "domain_margin", "monitoring_kind", "MONITORING_KINDS", "SOLVERS"]

MONITORING_KINDS = ("event", "periodic", "continuous", "never")
"""The ways a rule can be monitored continuously (its ``monitoring`` attribute)."""

SOLVERS = ("fast", "solve_ivp")
"""The solvers of :func:`simulate_exact` (same semantics; ``"solve_ivp"`` is the reference)."""

DEFAULT_MAX_EVENTS = 1_000_000
"""Default bound on the events of one episode (a 50 s MIP run at the paper's sigma has about 190k)."""


class _ContinuousController:
    """The reference of continuous monitoring: ``u = K(x(t))`` at every instant."""

    monitoring = "continuous"


def domain_margin(plant: Plant, x: np.ndarray) -> np.ndarray:
    """Signed distance-like margin to the edge of the plant's domain (positive inside), ``(B,)``."""
    x = np.atleast_2d(x)
    margin = np.minimum(np.min(x - plant.domain_low, axis=-1), np.min(plant.domain_high - x, axis=-1))
    if plant.spec.yw_domain is not None:
        y, w = plant.to_yw(x)
        margin = np.minimum(margin, plant.spec.yw_domain[0] - np.linalg.norm(y, axis=-1))
        margin = np.minimum(margin, plant.spec.yw_domain[1] - np.linalg.norm(w, axis=-1))
    return margin


def monitoring_kind(rule: Any) -> str:
    """How ``rule`` is monitored: its ``monitoring`` attribute, checked.

    :raises TypeError: a policy that declares no (known) monitoring, e.g. a learned trigger, or one
        that decides only at check instants (``monitoring = "check_instants"``: the shield and the
        certified rules of :mod:`etc_gym.baselines.certified`).
    """
    kind = getattr(rule, "monitoring", None)
    if kind == "check_instants":
        raise InvalidTypeError(
            f"{type(rule).__name__} decides only at check instants (monitoring = 'check_instants': a shield, the "
            "greedy certified rule or the dynamic rule predict or integrate over one check period), so it has no "
            "continuous monitoring; evaluate it with etc_gym.evaluation.evaluate"
        )
    if kind not in MONITORING_KINDS:
        raise InvalidTypeError(
            f"continuous monitoring needs a rule that declares monitoring in {MONITORING_KINDS} (the analytic "
            f"rules of etc_gym.baselines do); got {type(rule)!r} (use etc_gym.evaluation.evaluate for learned "
            "policies)"
        )
    if kind == "event" and not hasattr(rule, "trigger_function"):
        raise InvalidTypeError(f"{type(rule)!r} declares event monitoring but has no trigger_function(x, x_held, tau)")
    return str(kind)


def _terminal_event(fn: Callable[..., float], direction: int) -> Callable[..., float]:
    """Mark ``fn`` as a terminal ``solve_ivp`` event crossing in ``direction`` (options are attributes)."""
    event: Any = fn
    event.terminal = True
    event.direction = direction
    return event


def simulate_exact(
    rule: Any,
    plant: Plant,
    x0: np.ndarray,
    horizon: float,
    sample_period: float | None = None,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    zeno_floor: float = 1e-6,
    max_events: int = DEFAULT_MAX_EVENTS,
    violation_tolerance: float = 1e-6,
    record_trajectory: bool = False,
    solver: str = "fast",
) -> EpisodeRecord:
    """One episode of ``rule`` with exact event detection.

    :param rule: an analytic rule (see :mod:`etc_gym.baselines.rules`).
    :param plant: the numeric plant.
    :param x0: initial state ``(n,)``.
    :param horizon: episode length in seconds.
    :param sample_period: grid for ``V``-growth counts and trajectories (plant's ``dt`` if None).
    :param rtol: solver relative tolerance.
    :param atol: solver absolute tolerance.
    :param zeno_floor: inter-event times at or below this count as Zeno-like.
    :param max_events: stop the episode after this many events.
    :param violation_tolerance: relative tolerance of the ``V``-growth test (as the environment's).
    :param record_trajectory: keep the grid samples (``time``, ``state``, ``held_state``).
    :param solver: ``"fast"`` (generated DOP853 on floats) or ``"solve_ivp"`` (the reference);
        see the module docstring.
    """
    if solver not in SOLVERS:
        raise InvalidInputError(f"solver must be one of {SOLVERS}, got {solver!r}")
    kind = monitoring_kind(rule)
    x0 = np.asarray(x0, dtype=float)
    n = plant.n
    if x0.shape != (n,):
        raise InvalidInputError(f"x0 must have shape ({n},), got {x0.shape}")
    horizon = positive_number(horizon, "horizon [s]")
    sample_period = positive_number(plant.task.dt if sample_period is None else sample_period, "sample_period [s]")
    horizon = float(horizon)
    args = (rule, kind, plant, x0, horizon, sample_period, rtol, atol, zeno_floor, max_events)
    if solver == "fast":
        return simulate_fast(*args, violation_tolerance, record_trajectory)
    return _simulate_solve_ivp(*args, violation_tolerance, record_trajectory)


def _simulate_solve_ivp(
    rule: Any,
    kind: str,
    plant: Plant,
    x0: np.ndarray,
    horizon: float,
    sample_period: float,
    rtol: float,
    atol: float,
    zeno_floor: float,
    max_events: int,
    violation_tolerance: float,
    record_trajectory: bool,
) -> EpisodeRecord:
    """:func:`simulate_exact` with :func:`scipy.integrate.solve_ivp` (the reference solver)."""
    n = plant.n
    grid = np.arange(0.0, horizon + 0.5 * sample_period, sample_period)
    grid = grid[grid <= horizon + 1e-12]
    grid_states = np.full((grid.size, n), np.nan)
    grid_held = np.full((grid.size, n), np.nan)

    field = plant.scalar_vector_field
    out = np.empty(n + 1)

    def make_rhs(u: np.ndarray | None):
        if u is None:

            def rhs(_t: float, z: np.ndarray) -> np.ndarray:
                x = z[:n]
                out[:n] = field(*x, *plant.control(x[None, :])[0])
                out[n] = x @ x
                return out.copy()

        else:
            u_args = [float(v) for v in u]

            def rhs(_t: float, z: np.ndarray) -> np.ndarray:
                x = z[:n]
                out[:n] = field(*x.tolist(), *u_args)
                out[n] = x @ x
                return out.copy()

        return rhs

    def leave_domain(_t: float, z: np.ndarray) -> float:
        return float(domain_margin(plant, z[None, :n])[0])

    _terminal_event(leave_domain, -1)

    t = 0.0
    z = np.append(x0, 0.0)
    event_times = [0.0]
    next_sample = 0  # first grid point not yet sampled
    failed = False
    truncated = False
    while t < horizon:
        x_held = z[:n].copy()
        t_i = t
        events: list[Callable[..., float]]
        if kind == "continuous":
            rhs, t_end, events = make_rhs(None), horizon, [leave_domain]
        else:
            rhs = make_rhs(plant.control(x_held[None, :])[0])
            t_end = min(horizon, t_i + rule.period) if kind == "periodic" else horizon
            events = [leave_domain]
            if kind == "event":

                def trigger(tt: float, zz: np.ndarray, _xh=x_held, _ti=t_i) -> float:
                    return float(rule.trigger_function(zz[None, :n], _xh[None, :], np.array([tt - _ti]))[0])

                events = [_terminal_event(trigger, 1), leave_domain]
        sol = solve_ivp(rhs, (t, t_end), z, method="DOP853", rtol=rtol, atol=atol, events=events, dense_output=True)
        if sol.status == -1:
            raise RuntimeError(f"solve_ivp failed at t={t:.6g}: {sol.message}")
        t_stop = float(sol.t[-1])
        # grid samples inside this segment
        next_sample_end = int(np.searchsorted(grid, t_stop + 1e-12, side="right"))
        if next_sample_end > next_sample:
            times = np.clip(grid[next_sample:next_sample_end], t, t_stop)
            grid_states[next_sample:next_sample_end] = sol.sol(times)[:n].T
            grid_held[next_sample:next_sample_end] = x_held
            next_sample = next_sample_end
        z = sol.y[:, -1].copy()
        t = t_stop
        domain_hit = len(sol.t_events[-1]) > 0
        if domain_hit or not np.all(np.isfinite(z)):
            failed = True
            break
        if kind == "periodic" and t < horizon - 1e-12:
            event_times.append(t)
        elif kind == "event" and len(sol.t_events[0]) > 0:
            event_times.append(t)
        if len(event_times) > max_events:
            truncated = True
            break
        if kind in ("continuous", "never"):
            break
    duration = t
    valid = ~np.isnan(grid_states[:, 0])
    v = plant.lyapunov(grid_states[valid])
    growth = v[1:] > v[:-1] * (1.0 + violation_tolerance) + 1e-12
    trajectory = None
    if record_trajectory:
        trajectory = {"time": grid[valid], "state": grid_states[valid], "held_state": grid_held[valid]}
    return EpisodeRecord(
        initial_state=x0.copy(),
        event_times=np.array(event_times),
        floor_period=zeno_floor,
        duration=duration,
        steps=int(max(valid.sum() - 1, 0)),
        violations=int(growth.sum()),
        failed=failed,
        cost=float(z[n]),
        final_state=z[:n].copy(),
        trajectory=trajectory,
        truncated_by_max_events=truncated,
    )


def evaluate_exact(
    rule: Any,
    initial_states: np.ndarray | str | int = "reference",
    *,
    plant: Plant | None = None,
    horizon: float | None = None,
    sample_period: float | None = None,
    seed: int = 0,
    progress: bool = False,
    reference: bool = True,
    record_trajectory: bool = False,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    zeno_floor: float = 1e-6,
    max_events: int = DEFAULT_MAX_EVENTS,
    zeno_min_run: int = ZENO_MIN_RUN,
    solver: str = "fast",
) -> EvaluationResult:
    """:func:`etc_gym.evaluation.evaluate` with continuous monitoring (exact event times).

    ``plant`` defaults to ``rule.plant``; ``horizon`` and ``sample_period`` to the plant's task
    defaults.  ``reference`` runs the continuous controller from the same states for
    ``cost_ratio``.  Other parameters as in :func:`simulate_exact`.
    """
    plant = policy_plant(rule, plant)
    horizon = float(plant.task.horizon if horizon is None else horizon)
    sample_period = float(plant.task.dt if sample_period is None else sample_period)
    x0 = resolve_initial_states(plant, initial_states, seed)
    opts: dict[str, Any] = dict(
        sample_period=sample_period, rtol=rtol, atol=atol, zeno_floor=zeno_floor, max_events=max_events, solver=solver
    )
    records = []
    for row in tqdm(x0, disable=not progress, desc=f"{plant.name} exact", leave=False):
        if not plant.in_domain(row[None, :])[0]:
            raise InvalidInputError(f"initial state {row.tolist()} is outside the domain of {plant.name!r}")
        records.append(simulate_exact(rule, plant, row, horizon, record_trajectory=record_trajectory, **opts))
    ref_costs: list[float | None] = [None] * len(records)
    if reference:
        if monitoring_kind(rule) == "continuous":
            ref_costs = [r.cost for r in records]
        else:
            continuous = _ContinuousController()
            ref_costs = [simulate_exact(continuous, plant, row, horizon, **opts).cost for row in x0]
    episodes = [episode_metrics(r, i, ref_costs[i], zeno_min_run) for i, r in enumerate(records)]
    aggregate = aggregate_metrics(records, episodes)
    aggregate["truncated_by_max_events"] = int(sum(r.truncated_by_max_events for r in records))
    return EvaluationResult(
        policy=policy_description(rule),
        plant=plant.name,
        mode="continuous",
        dt=sample_period,
        horizon=horizon,
        episodes=episodes,
        aggregate=aggregate,
        records=records,
        settings={
            "rtol": rtol,
            "atol": atol,
            "zeno_floor": zeno_floor,
            "max_events": max_events,
            "sample_period": sample_period,
            "seed": seed,
            "reference": reference,
            "zeno_min_run": zeno_min_run,
            "solver": solver,
        },
    )
