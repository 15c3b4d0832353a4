"""One evaluator for every triggering policy: analytic rules, learned agents, anything with ``predict``.

Usage::

    from etc_gym.evaluation import evaluate
    from baselines import make_rule
    from etc_gym.plants import get_plant

    plant = get_plant("example1")
    result = evaluate(make_rule("sigma_sf", plant), plant, "paper")     # the paper's ten starts
    print(result.table())
    result.to_json("out/example1.json"); result.to_csv("out/example1.csv")
    result.aggregate["inter_event_mean"], result.episodes[0].updates

API (stable; other modules and scripts rely on it)
--------------------------------------------------
:func:`evaluate(policy, plant, initial_states, horizon=None, dt=None, env_kwargs=None, seed=0,
progress=False, reference=True, record_trajectory=False, deterministic=True, zeno_min_run=10)
<evaluate>` -> :class:`EvaluationResult`.

* ``policy``: any object with the Stable-Baselines3 signature
  ``predict(observation, state=None, episode_start=None, deterministic=True) -> (actions, state)``
  accepting a batch of raw observations ``(B, d)`` (float32, the layout of
  :mod:`etc_gym.envs.observation`) and returning ``B`` actions in {0, 1} (1 = update now).  SB3
  models work as they are (if trained behind ``VecNormalize``, normalize inside a wrapper).
  Recurrent state is passed through; its arrays are subset along the batch axis when episodes end.
* ``plant``: a :class:`~etc_gym.plants.numeric.Plant` or a plant name.
* ``initial_states``: an ``(N, n)`` array, the name of one of ``plant.spec.initial_sets``
  (``"paper"`` for every plant), or an int ``N``: ``N`` seeded draws from the plant's
  distribution (``plant.initial_state`` with ``numpy.random.default_rng(seed)``).
* ``horizon``, ``dt``: episode length and check period in seconds (plant defaults if None);
  ``env_kwargs``: further :class:`~etc_gym.envs.core.EnvConfig` settings (``substeps``, ...).
* ``reference``: also run an always-update policy from the same states to report the cost ratio.
* ``record_trajectory``: keep the states at check instants (for plots) in ``result.records``.

All ``N`` episodes run in lockstep through one :class:`~etc_gym.envs.core.EventTriggeredCore`
(one ``(B, d)`` observation array per check instant); an episode that fails leaves the batch.

Metrics (per episode in ``result.episodes``, :class:`EpisodeMetrics`; pooled in ``result.aggregate``)
-----------------------------------------------------------------------------------------------------
* ``updates``: control updates *including the initial one at t_0* (the environment always
  computes ``u = K(x_0)``; an action 1 at ``t_0`` is that same update, not a second one);
  ``updates_per_second`` = ``updates / duration``.
* inter-event times: differences of consecutive update instants (the open interval after the last
  update is not counted); ``inter_event_min/mean/median/max``, and a histogram
  (``result.aggregate["histogram"]``: common edges, pooled and per-episode counts).
* Zeno-like behaviour: ``zeno_run`` is the longest run of consecutive inter-event times at the
  *floor period*: the check period ``dt`` (the smallest interval possible at check instants,
  equality within ``1e-6 dt``), or in continuous monitoring at or below the ``zeno_floor`` of
  :mod:`etc_gym.exact_events`; ``zeno_like`` is ``zeno_run >= zeno_min_run`` (default 10).
* stability: ``violations`` counts the check periods over which ``V = |y| + sqrt(w'Pw)`` grew
  (the environment's ``stability_violation``, relative tolerance ``EnvConfig.violation_tolerance``),
  ``violation_rate = violations / steps``; ``failed`` is True when the state left the domain.
* ``cost`` ``J = int_0^T |x|^2 dt``; ``cost_ratio = J / J_always`` with ``J_always`` from an
  always-update run from the same initial state (NaN when ``reference=False``; a failed episode's
  ``J`` covers only its shorter duration).
* ``final_norm`` = ``|x(T)|`` (at the failure instant for a failed episode).

Writing: :meth:`EvaluationResult.to_json` and :meth:`EvaluationResult.to_csv` write atomically.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from etc_gym.atomic import atomic_write_text
from etc_gym.envs.core import EnvConfig, EventTriggeredCore
from etc_gym.plants import get_plant
from etc_gym.plants.numeric import Plant

__all__ = [
    "EpisodeRecord",
    "EpisodeMetrics",
    "EvaluationResult",
    "evaluate",
    "episode_metrics",
    "aggregate_metrics",
    "inter_event_stats",
    "resolve_initial_states",
    "policy_description",
    "ZENO_MIN_RUN",
]

ZENO_MIN_RUN = 10
"""Default run length of floor-period inter-event times from which an episode is Zeno-like."""
_FLOOR_RTOL = 1e-6
_HIST_BINS = 30


# ---------------------------------------------------------------------------------------------
# Records and metrics (pure functions of a record, so they can be checked by hand)
# ---------------------------------------------------------------------------------------------
@dataclass
class EpisodeRecord:
    """The raw outcome of one episode, from which :func:`episode_metrics` computes the metrics.

    :param initial_state: ``x_0``.
    :param event_times: instants of control updates, starting with ``t_0 = 0``.
    :param floor_period: the smallest possible inter-event time (check period ``dt``, or the
        dwell floor of continuous monitoring); inter-event times equal to it count as Zeno-like.
    :param duration: simulated time (horizon, or the failure instant).
    :param steps: number of check periods (intervals over which ``V`` was compared).
    :param violations: number of those intervals over which ``V`` grew.
    :param failed: the state left the domain.
    :param cost: ``int |x|^2 dt``.
    :param final_state: ``x`` at the end.
    :param trajectory: optional arrays for plots: ``time`` ``(K,)``, ``state`` ``(K, n)``,
        ``held_state`` ``(K, n)`` (before the decision at that instant).
    """

    initial_state: np.ndarray
    event_times: np.ndarray
    floor_period: float
    duration: float
    steps: int
    violations: int
    failed: bool
    cost: float
    final_state: np.ndarray
    trajectory: dict[str, np.ndarray] | None = None

    @property
    def inter_event_times(self) -> np.ndarray:
        """Differences of consecutive update instants."""
        return np.diff(np.asarray(self.event_times, dtype=float))


@dataclass
class EpisodeMetrics:
    """Metrics of one episode (see the module docstring for definitions)."""

    index: int
    initial_state: list[float]
    duration: float
    steps: int
    updates: int
    updates_per_second: float
    inter_event_count: int
    inter_event_min: float
    inter_event_mean: float
    inter_event_median: float
    inter_event_max: float
    zeno_run: int
    zeno_like: bool
    violations: int
    violation_rate: float
    failed: bool
    cost: float
    cost_ratio: float
    final_norm: float


def _longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for flag in np.asarray(mask, dtype=bool):
        run = run + 1 if flag else 0
        best = max(best, run)
    return best


def inter_event_stats(intervals: np.ndarray) -> dict[str, float]:
    """``count, min, mean, median, max`` of inter-event times (NaN when there are none)."""
    arr = np.asarray(intervals, dtype=float)
    if arr.size == 0:
        return {"count": 0, "min": math.nan, "mean": math.nan, "median": math.nan, "max": math.nan}
    return {
        "count": int(arr.size),
        "min": float(arr.min()),
        "mean": float(arr.mean()),
        "median": float(np.median(arr)),
        "max": float(arr.max()),
    }


def episode_metrics(
    record: EpisodeRecord, index: int = 0, reference_cost: float | None = None, zeno_min_run: int = ZENO_MIN_RUN
) -> EpisodeMetrics:
    """Metrics of one :class:`EpisodeRecord`.

    :param record: the raw episode.
    :param index: its position in the evaluation.
    :param reference_cost: ``J`` of the always-update run from the same state (None: ratio NaN).
    :param zeno_min_run: run length of floor-period inter-event times that makes the episode Zeno-like.
    """
    intervals = record.inter_event_times
    stats = inter_event_stats(intervals)
    # At check instants no interval is shorter than dt, so "<= floor" is "== dt".
    at_floor = intervals <= record.floor_period * (1.0 + _FLOOR_RTOL) + 1e-12
    zeno_run = _longest_run(at_floor)
    updates = int(len(record.event_times))
    ratio = math.nan
    if reference_cost is not None and reference_cost > 0:
        ratio = float(record.cost / reference_cost)
    return EpisodeMetrics(
        index=index,
        initial_state=[float(v) for v in record.initial_state],
        duration=float(record.duration),
        steps=int(record.steps),
        updates=updates,
        updates_per_second=updates / record.duration if record.duration > 0 else math.nan,
        inter_event_count=stats["count"],
        inter_event_min=stats["min"],
        inter_event_mean=stats["mean"],
        inter_event_median=stats["median"],
        inter_event_max=stats["max"],
        zeno_run=zeno_run,
        zeno_like=bool(zeno_run >= zeno_min_run),
        violations=int(record.violations),
        violation_rate=record.violations / record.steps if record.steps else math.nan,
        failed=bool(record.failed),
        cost=float(record.cost),
        cost_ratio=ratio,
        final_norm=float(np.linalg.norm(record.final_state)),
    )


def aggregate_metrics(
    records: list[EpisodeRecord], episodes: list[EpisodeMetrics], bins: int = _HIST_BINS
) -> dict[str, Any]:
    """Pooled metrics over episodes: totals, pooled inter-event statistics and a common histogram."""
    intervals = [r.inter_event_times for r in records]
    pooled = np.concatenate(intervals) if intervals else np.zeros(0)
    stats = inter_event_stats(pooled)
    duration = float(sum(e.duration for e in episodes))
    steps = int(sum(e.steps for e in episodes))
    updates = int(sum(e.updates for e in episodes))
    violations = int(sum(e.violations for e in episodes))
    if pooled.size:
        hi = float(pooled.max())
        lo = float(pooled.min())
        edges = np.linspace(lo, hi, bins + 1) if hi > lo else np.array([lo * (1 - 1e-9), hi * (1 + 1e-9) + 1e-15])
    else:
        edges = np.array([0.0, 1.0])
    ratios = np.array([e.cost_ratio for e in episodes], dtype=float)
    return {
        "episodes": len(episodes),
        "failures": int(sum(e.failed for e in episodes)),
        "failure_rate": float(np.mean([e.failed for e in episodes])) if episodes else math.nan,
        "duration": duration,
        "steps": steps,
        "updates": updates,
        "updates_mean": updates / len(episodes) if episodes else math.nan,
        "updates_per_second": updates / duration if duration > 0 else math.nan,
        "inter_event_count": stats["count"],
        "inter_event_min": stats["min"],
        "inter_event_mean": stats["mean"],
        "inter_event_median": stats["median"],
        "inter_event_max": stats["max"],
        "zeno_episodes": int(sum(e.zeno_like for e in episodes)),
        "zeno_run_max": int(max((e.zeno_run for e in episodes), default=0)),
        "violations": violations,
        "violation_rate": violations / steps if steps else math.nan,
        "cost_mean": float(np.mean([e.cost for e in episodes])) if episodes else math.nan,
        "cost_ratio_mean": float(np.nanmean(ratios)) if np.isfinite(ratios).any() else math.nan,
        "final_norm_max": float(max((e.final_norm for e in episodes), default=math.nan)),
        "histogram": {
            "edges": edges.tolist(),
            "counts": np.histogram(pooled, bins=edges)[0].tolist(),
            "per_episode": [np.histogram(iv, bins=edges)[0].tolist() for iv in intervals],
        },
    }


# ---------------------------------------------------------------------------------------------
# Result object
# ---------------------------------------------------------------------------------------------

def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


_TABLE_COLUMNS = (
    ("index", "ep", "{:>3}"),
    ("updates", "updates", "{:>8d}"),
    ("updates_per_second", "upd/s", "{:>8.2f}"),
    ("inter_event_min", "IET min [ms]", "{:>12.3f}"),
    ("inter_event_mean", "IET mean [ms]", "{:>13.3f}"),
    ("inter_event_median", "IET med [ms]", "{:>12.3f}"),
    ("zeno_run", "zeno run", "{:>8d}"),
    ("violations", "V grew", "{:>7d}"),
    ("failed", "failed", "{:>6}"),
    ("cost", "J", "{:>10.4g}"),
    ("cost_ratio", "J/J_always", "{:>10.4f}"),
    ("final_norm", "|x(T)|", "{:>10.3e}"),
)


@dataclass
class EvaluationResult:
    """Per-episode and pooled metrics of one evaluation.

    :param policy: description of the policy (name and parameters).
    :param plant: plant name.
    :param mode: ``"check_instants"`` (environment, period ``dt``) or ``"continuous"`` (exact events).
    :param dt: check period (in continuous mode: the sampling grid on which ``V`` growth is counted).
    :param horizon: episode length.
    :param episodes: :class:`EpisodeMetrics` per episode.
    :param aggregate: pooled metrics (see :func:`aggregate_metrics`).
    :param records: raw :class:`EpisodeRecord` per episode (event times, trajectories).
    :param settings: further settings (env kwargs, seed, ...).
    """

    policy: dict[str, Any]
    plant: str
    mode: str
    dt: float
    horizon: float
    episodes: list[EpisodeMetrics]
    aggregate: dict[str, Any]
    records: list[EpisodeRecord] = field(default_factory=list, repr=False)
    settings: dict[str, Any] = field(default_factory=dict)

    def table(self) -> str:
        """A printable table: one row per episode and a pooled row (times in ms)."""
        header = " ".join(
            title.rjust(len(fmt.format(0) if "d" in fmt else fmt.format(0.0))) for _, title, fmt in _TABLE_COLUMNS
        )
        lines = [
            f"{self.plant} | {self.policy} | {self.mode}, dt={self.dt:g} s, horizon={self.horizon:g} s",
            header,
        ]

        def row(values: dict[str, Any]) -> str:
            cells = []
            for key, _title, fmt in _TABLE_COLUMNS:
                value = values.get(key)
                if key.startswith("inter_event") and isinstance(value, float):
                    value = value * 1e3
                if value is None or (isinstance(value, float) and not math.isfinite(value)):
                    width = len(fmt.format(0) if "d" in fmt else fmt.format(0.0))
                    cells.append("-".rjust(width))
                elif isinstance(value, bool):
                    cells.append(fmt.format(str(value)))
                else:
                    cells.append(fmt.format(value))
            return " ".join(cells)

        for ep in self.episodes:
            lines.append(row(asdict(ep)))
        agg = dict(self.aggregate)
        agg["index"] = "all"
        agg["zeno_run"] = agg.get("zeno_run_max", 0)
        agg["failed"] = f"{agg['failures']}/{agg['episodes']}"
        agg["cost"] = agg.get("cost_mean")
        agg["cost_ratio"] = agg.get("cost_ratio_mean")
        agg["final_norm"] = agg.get("final_norm_max")
        lines.append(row(agg))
        return "\n".join(lines)

    def to_dict(self, include_events: bool = True) -> dict[str, Any]:
        """Everything as plain Python data (event times included unless ``include_events=False``)."""
        out = {
            "policy": self.policy,
            "plant": self.plant,
            "mode": self.mode,
            "dt": self.dt,
            "horizon": self.horizon,
            "settings": self.settings,
            "aggregate": self.aggregate,
            "episodes": [asdict(e) for e in self.episodes],
        }
        if include_events:
            out["event_times"] = [np.asarray(r.event_times).tolist() for r in self.records]
        return _jsonable(out)

    def to_json(self, path: str | os.PathLike, include_events: bool = True) -> Path:
        """Write :meth:`to_dict` as JSON, atomically."""
        return atomic_write_text(path, json.dumps(self.to_dict(include_events), indent=1))

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write one row per episode plus a pooled ``all`` row as CSV, atomically."""
        keys = [k for k in asdict(self.episodes[0]) if k != "initial_state"] if self.episodes else []
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(["plant", "policy", "mode", "initial_state", *keys])
        policy = json.dumps(_jsonable(self.policy))
        for ep in self.episodes:
            d = asdict(ep)
            writer.writerow(
                [self.plant, policy, self.mode, " ".join(f"{v:.6g}" for v in ep.initial_state)] + [d[k] for k in keys]
            )
        agg = {
            **self.aggregate,
            "index": "all",
            "zeno_run": self.aggregate.get("zeno_run_max"),
            "zeno_like": self.aggregate.get("zeno_episodes"),
            "failed": self.aggregate.get("failures"),
            "cost": self.aggregate.get("cost_mean"),
            "cost_ratio": self.aggregate.get("cost_ratio_mean"),
            "final_norm": self.aggregate.get("final_norm_max"),
            "updates": self.aggregate.get("updates"),
        }
        writer.writerow([self.plant, policy, self.mode, ""] + [agg.get(k, "") for k in keys])
        return atomic_write_text(path, buf.getvalue())


# ---------------------------------------------------------------------------------------------
# Running episodes
# ---------------------------------------------------------------------------------------------
def policy_description(policy: Any) -> dict[str, Any]:
    """``policy.describe()`` if it has one, else its class name."""
    if hasattr(policy, "describe"):
        try:
            return dict(policy.describe())
        except Exception:  # a user object with an unrelated describe()
            pass
    return {"policy": type(policy).__name__}


def _resolve_plant(plant: Plant | str) -> Plant:
    if isinstance(plant, Plant):
        return plant
    if isinstance(plant, str):
        return get_plant(plant)
    raise TypeError(f"plant must be a Plant or a plant name, got {type(plant)!r}")


def resolve_initial_states(plant: Plant, initial_states: np.ndarray | str | int, seed: int = 0) -> np.ndarray:
    """``initial_states`` as an ``(N, n)`` array (see :func:`evaluate`).

    :raises ValueError: unknown set name, non-positive count or wrong shape.
    """
    if isinstance(initial_states, str):
        sets = plant.spec.initial_sets
        if initial_states not in sets:
            raise ValueError(
                f"unknown initial set {initial_states!r} for plant {plant.name!r}; known sets: {sorted(sets)}"
            )
        return np.array(sets[initial_states], dtype=float)
    if isinstance(initial_states, (int, np.integer)) and not isinstance(initial_states, bool):
        if initial_states < 1:
            raise ValueError(f"the number of random initial states must be positive, got {initial_states}")
        rng = np.random.default_rng(seed)
        return np.array([plant.initial_state(rng) for _ in range(int(initial_states))], dtype=float)
    arr = np.asarray(initial_states, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != plant.n or arr.shape[0] == 0:
        raise ValueError(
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


def evaluate(
    policy: Any,
    plant: Plant | str,
    initial_states: np.ndarray | str | int,
    horizon: float | None = None,
    dt: float | None = None,
    env_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
    progress: bool = False,
    reference: bool = True,
    record_trajectory: bool = False,
    deterministic: bool = True,
    zeno_min_run: int = ZENO_MIN_RUN,
) -> EvaluationResult:
    """Run ``policy`` from every initial state in lockstep and measure it (see the module docstring).

    :param policy: object with ``predict(obs, state=None, episode_start=None, deterministic=True)``.
    :param plant: plant or plant name.
    :param initial_states: ``(N, n)`` array, initial-set name, or number of seeded random draws.
    :param horizon: episode length in seconds (plant default if None).
    :param dt: check period in seconds (plant default if None).
    :param env_kwargs: further :class:`EnvConfig` settings.
    :param seed: seed of the random initial states.
    :param progress: show a tqdm progress bar over check instants.
    :param reference: run an always-update policy too, for ``cost_ratio``.
    :param record_trajectory: keep states at check instants in ``result.records[i].trajectory``.
    :param deterministic: passed to ``policy.predict``.
    :param zeno_min_run: run length of check-period inter-event times that makes an episode Zeno-like.
    :raises ValueError: bad initial states, settings, or actions that are not 0/1.
    """
    if not hasattr(policy, "predict"):
        raise TypeError(f"policy must have a predict(observation, ...) method, got {type(policy)!r}")
    plant = _resolve_plant(plant)
    kwargs = dict(env_kwargs or {})
    for key in ("plant", "dt", "horizon"):
        if key in kwargs:
            raise ValueError(f"pass {key!r} as an argument of evaluate, not in env_kwargs")
    if plant.manifold_order != plant.spec.manifold_order:
        kwargs.setdefault("manifold_order", plant.manifold_order)
    core = EventTriggeredCore(EnvConfig(plant=plant.name, dt=dt, horizon=horizon, **kwargs))
    x0 = resolve_initial_states(plant, initial_states, seed)
    for row in x0:
        core.check_initial_state(row)
    records = _run_lockstep(policy, core, x0, progress, record_trajectory, deterministic)
    reference_costs: list[float | None] = [None] * len(records)
    if reference:
        from baselines.rules import AlwaysUpdate

        if isinstance(policy, AlwaysUpdate):
            reference_costs = [r.cost for r in records]
        else:
            ref = _run_lockstep(AlwaysUpdate(core.plant), core, x0, False, False, True)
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
        settings={"env_kwargs": kwargs, "seed": seed, "reference": reference, "zeno_min_run": zeno_min_run},
    )


def _run_lockstep(
    policy: Any,
    core: EventTriggeredCore,
    x0: np.ndarray,
    progress: bool,
    record_trajectory: bool,
    deterministic: bool,
) -> list[EpisodeRecord]:
    """Run every episode to its end through ``core``; episodes that end leave the batch."""
    n_episodes, n = x0.shape
    max_steps = core.max_steps
    dt = core.dt
    updated = np.zeros((n_episodes, max_steps), dtype=bool)
    violations = np.zeros(n_episodes, dtype=np.int64)
    cost = np.zeros(n_episodes)
    steps = np.zeros(n_episodes, dtype=np.int64)
    failed = np.zeros(n_episodes, dtype=bool)
    final_state = np.array(x0, dtype=float)
    if record_trajectory:
        traj_state = np.full((n_episodes, max_steps + 1, n), np.nan)
        traj_held = np.full((n_episodes, max_steps + 1, n), np.nan)
    batch = core.initial_batch(x0)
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
            actions, state = policy.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)
            out = core.step(batch, _as_actions(actions, ids.size))
            info = out.info
            updated[ids, k] = info["updated"]
            violations[ids] += info["stability_violation"]
            cost[ids] += info["state_cost"]
            steps[ids] += 1
            failed[ids] |= out.terminated
            done = out.terminated | out.truncated
            if done.any():
                final_state[ids[done]] = batch.state[done]
                keep = ~done
                batch_size = ids.size
                ids = ids[keep]
                for name in ("state", "held_state", "held_input", "time", "last_event_time", "steps"):
                    setattr(batch, name, getattr(batch, name)[keep])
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
                final_state=final_state[i].copy(),
                trajectory=trajectory,
            )
        )
    return records
