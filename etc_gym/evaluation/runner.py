"""One evaluator for every triggering policy: analytic rules, learned agents, anything with ``predict``.

Usage::

    from etc_gym.baselines import make_rule
    from etc_gym.evaluation import evaluate
    from etc_gym.plants import get_plant

    rule = make_rule("sigma_sf", get_plant("example1"))
    result = evaluate(rule, "paper")                 # the paper's ten starts; the plant is the rule's
    print(result.table())
    result.to_json("out/example1.json"); result.to_csv("out/example1.csv")
    result.aggregate["inter_event_mean"], result.episodes[0].updates

:func:`evaluate(policy, initial_states="reference", *, plant=None, config=None, seed=0, progress=False,
reference=True, record_trajectory=False, deterministic=True, zeno_min_run=10) <evaluate>` ->
:class:`~etc_gym.evaluation.results.EvaluationResult`.

* ``policy``: any :class:`~etc_gym.protocols.Trigger`: the Stable-Baselines3 signature
  ``predict(observation, state=None, episode_start=None, deterministic=True) -> (actions, state)``
  on a batch of raw observations ``(B, d)`` (float32, the layout of
  :mod:`etc_gym.envs.observation`), returning ``B`` actions in {0, 1} (1 = update now).  SB3
  models work as they are (if trained behind ``VecNormalize``, normalize inside a wrapper).
  Recurrent state is passed through; its arrays are subset along the batch axis when episodes end.
* ``plant``: the :class:`~etc_gym.plants.numeric.Plant`; by default the policy's own
  ``policy.plant`` (every rule and learned trigger of etc-gym has one).
* ``initial_states``: an ``(N, n)`` array, the name of one of the plant's initial sets
  (``"reference"`` for every plant, ``"paper"`` for the paper's), or an int ``N``: ``N`` seeded
  draws from the plant's distribution (``plant.initial_state`` with ``default_rng(seed)``).
* ``config``: an :class:`~etc_gym.envs.config.EnvConfig` (check period, horizon, substeps, ...;
  the plant's task defaults where None).
* ``reference``: also run an always-update policy from the same states to report the cost ratio.
* ``record_trajectory``: keep the states at check instants (for plots) in ``result.records``.
* ``deviation``: measure ``D`` against the continuous-control trajectory from the same start
  (:mod:`etc_gym.evaluation.metrics`; one closed-loop RK4 step per check period and episode).
* ``certificate_rho``: also count avoidable and unavoidable breaches of the certificate
  ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))`` on the exact states
  (:func:`etc_gym.evaluation.certificate.evaluate_certified` is the named entry point), strictly
  by default (``certificate_rtol=0``).

``result.settings["trigger_seconds"]`` is the wall time spent in the policy's ``predict`` (all
episodes, batched): the trigger's cost, over ``aggregate["updates"]`` the cost per update.

All ``N`` episodes run in lockstep through one :class:`~etc_gym.envs.core.EventTriggeredCore`
(one ``(B, d)`` observation array per check instant); an episode that fails leaves the batch.
The metrics are defined in :mod:`etc_gym.evaluation.metrics`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from etc_gym.baselines.nominal import certificate
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.rollouts import check_rho
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.evaluation.metrics import ZENO_MIN_RUN, EpisodeRecord, aggregate_metrics, episode_metrics
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.plants.numeric import Plant
from etc_gym.protocols import Trigger

__all__ = ["evaluate", "resolve_initial_states", "policy_description", "policy_plant", "reset_policy_counters"]


def policy_description(policy: Any) -> dict[str, Any]:
    """``policy.describe()`` if it has one, else its class name."""
    if hasattr(policy, "describe"):
        try:
            return dict(policy.describe())
        except Exception:  # a user object with an unrelated describe()
            pass
    return {"policy": type(policy).__name__}


def reset_policy_counters(policy: Any) -> None:
    """``policy.reset_counters()`` where the policy keeps counters (a planner's planning time, a
    shield's breaches), so that one evaluation's figures are its own."""
    if callable(getattr(policy, "reset_counters", None)):
        policy.reset_counters()


def policy_plant(policy: Any, plant: Plant | None) -> Plant:
    """The plant an evaluation runs: ``plant``, else the policy's own ``policy.plant``.

    :raises ValueError: neither is given, or they are different plants.
    """
    own = getattr(policy, "plant", None)
    if plant is None:
        if not isinstance(own, Plant):
            raise InvalidInputError(
                f"say which plant to evaluate {type(policy).__name__} on (plant=...): it has no .plant of its own"
            )
        return own
    if not isinstance(plant, Plant):
        raise InvalidTypeError(f"plant must be an etc_gym Plant, got {type(plant).__name__}")
    if isinstance(own, Plant) and not own.same_model(plant):
        raise InvalidInputError(f"the policy acts on plant {own!r}, not on {plant!r}")
    return plant


def resolve_initial_states(plant: Plant, initial_states: np.ndarray | str | int, seed: int = 0) -> np.ndarray:
    """``initial_states`` as an ``(N, n)`` array (see :func:`evaluate`).

    :raises ValueError: unknown set name, non-positive count or wrong shape.
    """
    if isinstance(initial_states, str):
        return plant.initial_set(initial_states)
    if isinstance(initial_states, (int, np.integer)) and not isinstance(initial_states, bool):
        if initial_states < 1:
            raise InvalidInputError(f"the number of random initial states must be positive, got {initial_states}")
        rng = np.random.default_rng(seed)
        return np.array([plant.initial_state(rng) for _ in range(int(initial_states))], dtype=float)
    arr = np.asarray(initial_states, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != plant.n or arr.shape[0] == 0:
        raise InvalidInputError(
            f"initial_states for plant {plant.name!r} must be an (N, {plant.n}) array, a set name or a count, "
            f"got shape {arr.shape}"
        )
    return arr


def _subset_state(state: Any, keep: np.ndarray, batch: int) -> Any:
    """Recurrent policy state restricted to the kept episodes (first axis of length ``batch``)."""
    if state is None:
        return None
    if isinstance(state, tuple):
        return tuple(_subset_state(s, keep, batch) for s in state)
    if isinstance(state, list):
        return [_subset_state(s, keep, batch) for s in state]
    if isinstance(state, np.ndarray):
        for axis, size in enumerate(state.shape):
            if size == batch:
                return np.take(state, np.flatnonzero(keep), axis=axis)
    return state


def _as_actions(actions: Any, batch: int) -> np.ndarray:
    arr = np.asarray(actions)
    if arr.shape == (batch, 1):
        arr = arr[:, 0]
    if arr.shape == () and batch == 1:
        arr = arr.reshape(1)
    return arr


class _AlwaysUpdate:
    """The evaluator's own reference policy: update at every check instant."""

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ):
        return np.ones(len(observation), dtype=np.int64), state


def evaluate(
    policy: Trigger,
    initial_states: np.ndarray | str | int = "reference",
    *,
    plant: Plant | None = None,
    config: EnvConfig | None = None,
    seed: int = 0,
    progress: bool = False,
    reference: bool = True,
    record_trajectory: bool = False,
    deterministic: bool = True,
    zeno_min_run: int = ZENO_MIN_RUN,
    deviation: bool = True,
    certificate_rho: float | None = None,
    certificate_rtol: float = 0.0,
) -> EvaluationResult:
    """Run ``policy`` from every initial state in lockstep and measure it (see the module docstring).

    :param policy: object with ``predict(obs, state=None, episode_start=None, deterministic=True)``.
    :param initial_states: ``(N, n)`` array, initial-set name, or number of seeded random draws.
    :param plant: the plant (default: ``policy.plant``).
    :param config: environment settings (check period, horizon, ...; the plant's defaults where None).
    :param seed: seed of the random initial states and of the scenario's random draws (the same
        seed gives every policy the same disturbance and noise realisation).
    :param progress: show a tqdm progress bar over check instants.
    :param reference: run an always-update policy too, for ``cost_ratio``.
    :param record_trajectory: keep states at check instants in ``result.records[i].trajectory``.
    :param deterministic: passed to ``policy.predict``.
    :param zeno_min_run: run length of check-period inter-event times that makes an episode Zeno-like.
    :param deviation: measure ``D`` against the continuous-control trajectory from the same start.
    :param certificate_rho: count breaches of the certificate with this ``rho`` (None: not measured).
    :param certificate_rtol: relative tolerance of a breach (``V_next > target + rtol |V|``; 0, the
        default, counts strictly).
    :raises ValueError: bad initial states, settings, a plant other than the policy's, actions
        that are not 0/1, or ``certificate_rho`` outside ``[0, 1)``.
    :raises TypeError: a policy without ``predict``.
    """
    if not callable(getattr(policy, "predict", None)):
        raise InvalidTypeError(f"policy must have a predict(observation, ...) method, got {type(policy)!r}")
    plant = policy_plant(policy, plant)
    config = EnvConfig() if config is None else config
    core = EventTriggeredCore(plant, config)
    x0 = resolve_initial_states(plant, initial_states, seed)
    for row in x0:
        core.check_initial_state(row)
    rho = None if certificate_rho is None else check_rho(certificate_rho)
    measure = _Measure(deviation, rho, float(certificate_rtol))
    records = _run_lockstep(policy, core, x0, progress, record_trajectory, deterministic, measure, seed)
    reference_costs: list[float | None] = [None] * len(records)
    if reference:
        if getattr(policy, "monitoring", None) == "continuous":  # always-update: its own reference
            reference_costs = [r.cost for r in records]
        else:
            ref = _run_lockstep(_AlwaysUpdate(), core, x0, False, False, True, seed=seed)
            reference_costs = [r.cost for r in ref]
    episodes = [episode_metrics(r, i, reference_costs[i], zeno_min_run) for i, r in enumerate(records)]
    return EvaluationResult(
        policy=policy_description(policy),
        plant=plant.name,
        mode="check_instants",
        dt=core.dt,
        horizon=core.horizon,
        episodes=episodes,
        aggregate=aggregate_metrics(records, episodes),
        records=records,
        settings={
            "config": asdict(config),
            "seed": seed,
            "reference": reference,
            "zeno_min_run": zeno_min_run,
            "certificate_rho": rho,
            "trigger_seconds": measure.trigger_seconds,
        },
    )


class _Measure:
    """What the lockstep run measures besides the environment's own info: ``D`` and breaches."""

    def __init__(self, deviation: bool = False, rho: float | None = None, rtol: float = 0.0) -> None:
        self.deviation = deviation
        self.rho = rho
        self.rtol = rtol
        self.trigger_seconds = 0.0  # wall time in the policy's predict (the trigger's cost)


def _continuous_reference(core: EventTriggeredCore, x: np.ndarray, disturbance: np.ndarray | None) -> np.ndarray:
    """One check period of the continuous controller ``u = K(x(t))`` (plus the scenario's
    disturbance, on the integrated plant): the reference of ``D`` (:func:`etc_gym.envs.step.continuous_reference`)."""
    x = np.ascontiguousarray(x, dtype=float)
    d = np.zeros((x.shape[0], core.plant.m)) if disturbance is None else np.ascontiguousarray(disturbance)
    out = np.empty_like(x)
    core.loops.reference_rows(x, d, core.settings, out)
    return out


def _run_lockstep(
    policy: Trigger,
    core: EventTriggeredCore,
    x0: np.ndarray,
    progress: bool,
    record_trajectory: bool,
    deterministic: bool,
    measure: _Measure | None = None,
    seed: int = 0,
) -> list[EpisodeRecord]:
    """Run every episode to its end through ``core``; episodes that end leave the batch."""
    measure = _Measure() if measure is None else measure
    n_episodes, n = x0.shape
    plant = core.plant
    if measure.deviation:
        x_cont = np.array(x0, dtype=float)
        dev_num = np.zeros(n_episodes)
        dev_den = np.zeros(n_episodes)
    if measure.rho is not None:
        avoidable = np.zeros(n_episodes, dtype=np.int64)
        unavoidable = np.zeros(n_episodes, dtype=np.int64)
        at_updates = np.zeros(n_episodes, dtype=np.int64)
        margin = np.full(n_episodes, np.nan)
    max_steps = core.max_steps
    dt = core.dt
    late_from = int(np.ceil(0.75 * max_steps))  # the last quarter of the horizon: the ultimate bound
    late_max = np.full(n_episodes, np.nan)
    updated = np.zeros((n_episodes, max_steps), dtype=bool)
    violations = np.zeros(n_episodes, dtype=np.int64)
    cost = np.zeros(n_episodes)
    hold_error = np.zeros(n_episodes)
    steps = np.zeros(n_episodes, dtype=np.int64)
    failed = np.zeros(n_episodes, dtype=bool)
    final_state = np.array(x0, dtype=float)
    if record_trajectory:
        traj_state = np.full((n_episodes, max_steps + 1, n), np.nan)
        traj_held = np.full((n_episodes, max_steps + 1, n), np.nan)
    # Under a random scenario, episode i draws from its own generator seeded by (seed, i): every
    # policy evaluated with the same seed meets the same disturbance realisation.
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n_episodes)]
    batch = core.initial_batch(x0, rngs if not core.nominal else None)
    ids = np.arange(n_episodes)
    obs = core.observe(batch)
    episode_start = np.ones(n_episodes, dtype=bool)
    state = None
    bar = tqdm(total=max_steps, disable=not progress, desc=f"{core.plant.name}", leave=False)
    try:
        while ids.size:
            k = int(batch.steps[0])  # lockstep: every live episode is at the same step
            if record_trajectory:
                traj_state[ids, k] = batch.state
                traj_held[ids, k] = batch.held_state
            began = time.perf_counter()
            actions, state = policy.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)
            measure.trigger_seconds += time.perf_counter() - began
            if measure.rho is not None:
                cert = certificate(
                    plant, batch.state, batch.held_state, core.config, rho=measure.rho, rtol=measure.rtol
                )
            if measure.deviation:
                x_before = batch.state
                cont_before = x_cont[ids]
            out = core.step(batch, _as_actions(actions, ids.size))
            info = out.info
            if measure.rho is not None:
                with np.errstate(invalid="ignore"):
                    kept = np.asarray(info["lyapunov_after"]) <= cert["target"] + measure.rtol * np.abs(cert["V"])
                held = ~np.asarray(info["updated"], dtype=bool)
                avoidable[ids] += ~kept & held & cert["update_ok"]
                unavoidable[ids] += ~cert["update_ok"] & ~cert["hold_ok"]
                at_updates[ids] += ~kept & ~held
                with np.errstate(invalid="ignore", divide="ignore"):
                    relative = (cert["target"] - np.asarray(info["lyapunov_after"])) / np.abs(cert["V"])
                margin[ids] = np.fmin(margin[ids], np.where(held, relative, np.nan))
            late = k + 1 >= late_from
            if late:
                norms = np.linalg.norm(batch.state, axis=-1)
                late_max[ids] = np.fmax(late_max[ids], norms)
            if measure.deviation:
                # under a scenario: the continuous controller under the same disturbance, on the integrated plant
                cont_after = _continuous_reference(core, cont_before, info.get("disturbance"))  # type: ignore[arg-type]
                x_cont[ids] = cont_after
                e0 = np.einsum("bi,bi->b", x_before - cont_before, x_before - cont_before)
                e1 = np.einsum("bi,bi->b", batch.state - cont_after, batch.state - cont_after)
                dev_num[ids] += 0.5 * dt * (e0 + e1)
                dev_den[ids] += (
                    0.5
                    * dt
                    * (np.einsum("bi,bi->b", cont_before, cont_before) + np.einsum("bi,bi->b", cont_after, cont_after))
                )
            updated[ids, k] = info["updated"]
            violations[ids] += np.asarray(info["stability_violation"])
            cost[ids] += np.asarray(info["state_cost"])
            hold_error[ids] += (
                np.where(out.terminated, 0.0, np.square(np.nan_to_num(np.asarray(info["error_norm"])))) * dt
            )
            steps[ids] += 1
            failed[ids] |= out.terminated
            done = out.terminated | out.truncated
            if done.any():
                final_state[ids[done]] = batch.state[done]
                keep = ~done
                batch_size = ids.size
                ids = ids[keep]
                batch.select(keep)
                obs = out.observation[keep]
                state = _subset_state(state, keep, batch_size)
            else:
                obs = out.observation
            episode_start = np.zeros(ids.size, dtype=bool)
            bar.update(1)
    finally:
        bar.close()
    records = []
    for i in range(n_episodes):
        k_events = np.flatnonzero(updated[i, : steps[i]])
        k_events = k_events[k_events > 0]
        event_times = np.concatenate([[0.0], k_events * dt])
        trajectory = None
        if record_trajectory:
            s = steps[i] + 1
            trajectory = {
                "time": np.arange(s) * dt,
                "state": traj_state[i, :s].copy(),
                "held_state": traj_held[i, :s].copy(),
            }
            trajectory["state"][-1] = final_state[i]
            trajectory["held_state"][-1] = np.nan
        records.append(
            EpisodeRecord(
                initial_state=x0[i].copy(),
                event_times=event_times,
                floor_period=dt,
                duration=float(steps[i] * dt),
                steps=int(steps[i]),
                violations=int(violations[i]),
                failed=bool(failed[i]),
                cost=float(cost[i]),
                hold_error=float(hold_error[i]),
                final_state=final_state[i].copy(),
                trajectory=trajectory,
                deviation=float(dev_num[i] / dev_den[i]) if measure.deviation and dev_den[i] > 0 else float("nan"),
                breaches_avoidable=int(avoidable[i]) if measure.rho is not None else None,
                breaches_unavoidable=int(unavoidable[i]) if measure.rho is not None else None,
                breaches_at_updates=int(at_updates[i]) if measure.rho is not None else None,
                certificate_margin=float(margin[i]) if measure.rho is not None else math.nan,
                ultimate_bound=float(late_max[i]),
            )
        )
    return records
