"""Expert data for event-level learning: a planner's holds as labels in the event-level env's actions.

An *expert* is a :class:`~etc_gym.baselines.planner.HoldTrigger` (``robust_planner``,
``certified_planner``, or any trigger that chooses a hold at each update): at an update instant it
maps the per-check observation to a hold in check periods.  :func:`collect_expert_data` runs
episodes of the event-level environment (:class:`~etc_gym.envs.event_env.EventLevelEnv`, the very
env the learner trains in) and at each decision asks the expert for its hold from the env's
per-check observation (:attr:`~etc_gym.envs.event_env.EventLevelVectorEnv.decision_observations`);
the label is the action whose hold there
(:attr:`~etc_gym.envs.event_env.EventLevelVectorEnv.decision_holds`) is nearest the expert's
(ties to the shorter hold), and the env is stepped with it.  So a label is an action of the env's
own space, and replaying the labels in the env reproduces the recorded episode; on a grid that
holds every length (``hold_mode="steps"``, holds ``1, 2, ...``) the episode is the expert's own.

With a ``learner`` (DAgger), the learner's action is executed and the expert's label recorded:
the expert's answers on the states the learner visits.

The data are seeded (episode ``k`` starts from ``plant.initial_state`` of its own stream,
``SeedSequence(seed, spawn_key=(stream, k))``, disjoint from the training env's and the held-out
streams), cached on disk in chunks of episodes written atomically, under a folder named by a hash
of everything the data depend on (plant, expert, env settings, seed, stream, learner), and
resumable: an interrupted collection keeps its finished chunks and continues from there.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from etc_gym.atomic import atomic_write_bytes, atomic_write_text
from etc_gym.baselines import make_rule
from etc_gym.baselines.planner import HoldTrigger
from etc_gym.checks import integer
from etc_gym.envs.event_env import EventLevelEnv
from etc_gym.errors import EtcGymError
from etc_gym.interrupts import check_interrupt
from etc_gym.plants.numeric import Plant

__all__ = [
    "EXPERT_STREAM",
    "FIRST_STREAM",
    "DAGGER_STREAM",
    "ExpertError",
    "ExpertDataset",
    "check_expert",
    "make_expert",
    "label_actions",
    "episode_starts",
    "collect_expert_data",
]

EXPERT_STREAM = 31
"""Spawn key of the expert episodes' starts (``SeedSequence(seed, spawn_key=(EXPERT_STREAM, k))``)."""
FIRST_STREAM = 32
"""Spawn key of the extra first decisions' starts (one decision per start: where ``D`` is decided)."""
DAGGER_STREAM = 33
"""Spawn key of the DAgger rounds' starts (``(DAGGER_STREAM, round, k)``)."""

DATA_FORMAT = 2
"""Version of the cached chunks' columns (part of the cache key: chunks of another version are not read)."""
_ARRAYS = (
    "observations",
    "raw_observations",
    "actions",
    "expert_holds",
    "holds",
    "taken",
    "rewards",
    "episodes",
    "first",
)


class ExpertError(EtcGymError, ValueError):
    """A bad expert, expert dataset or imitation setting (one line, naming what to change)."""


def check_expert(expert: Any, plant: Plant | None = None) -> HoldTrigger:
    """``expert`` if it is a hold trigger (for ``plant``, if given).

    :raises ExpertError: anything that does not choose a hold at each update.
    """
    if not isinstance(expert, HoldTrigger):
        raise ExpertError(
            f"the expert must be a hold trigger (a HoldTrigger such as make_rule('robust_planner', plant)), "
            f"got {type(expert).__name__}"
        )
    if plant is not None and expert.plant.name != plant.name:
        raise ExpertError(f"the expert is for plant {expert.plant.name!r}, not {plant.name!r}")
    return expert


def make_expert(name: str, plant: Plant, **settings: Any) -> HoldTrigger:
    """The rule ``name`` (:func:`~etc_gym.baselines.registry.make_rule`) as an expert.

    :raises ExpertError: a rule that is not a hold trigger (e.g. ``greedy_certified`` decides
        per check instant; use ``robust_planner`` or ``certified_planner``).
    """
    try:
        return check_expert(make_rule(name, plant, **settings), plant)
    except ExpertError:
        raise ExpertError(
            f"expert {name!r} is not a hold trigger: use 'robust_planner' or 'certified_planner'"
        ) from None


def label_actions(holds_table: np.ndarray, expert_holds: np.ndarray) -> np.ndarray:
    """Per row, the action whose hold (``holds_table[r]``, increasing, ``(B, K)``) is nearest the
    expert's hold ``expert_holds[r]`` (ties to the shorter hold)."""
    table = np.asarray(holds_table, dtype=np.int64)
    wanted = np.asarray(expert_holds, dtype=np.int64).reshape(-1, 1)
    return np.argmin(np.abs(table - wanted), axis=1).astype(np.int64)


def episode_starts(plant: Plant, count: int, seed: int, stream: int, *keys: int) -> np.ndarray:
    """``count`` starts from the plant's distribution: start ``k`` from ``SeedSequence(seed,
    spawn_key=(stream, *keys, k))`` (the same start for ``k`` whatever ``count``), ``(count, n)``."""
    rows = [
        plant.initial_state(np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(stream, *keys, k))))
        for k in range(count)
    ]
    return np.asarray(rows, dtype=float).reshape(count, plant.n)


@dataclass
class ExpertDataset:
    """Decisions of event-level episodes with the expert's labels (one row per decision).

    :param observations: what the learner sees (the env's agent observation), ``(N, d)`` float32.
    :param raw_observations: the per-check observation at the decision, ``(N, d0)`` float32.
    :param actions: the expert's label, an action of the env, ``(N,)``.
    :param expert_holds: the expert's own hold [check periods]; :param holds: the label's hold;
        :param taken: the hold executed (shorter where the shield updated early or the episode ended).
    :param rewards: the reward of the executed step; :param episodes: the episode of each row
        (numbered in collection order); :param first: the episode's first decision.
    :param info: what the data were made with, and per-episode summaries (``updates``).
    """

    observations: np.ndarray
    raw_observations: np.ndarray
    actions: np.ndarray
    expert_holds: np.ndarray
    holds: np.ndarray
    taken: np.ndarray
    rewards: np.ndarray
    episodes: np.ndarray
    first: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @classmethod
    def empty(cls, obs_dim: int, raw_dim: int) -> ExpertDataset:
        ints = np.zeros(0, dtype=np.int64)
        return cls(
            np.zeros((0, obs_dim), np.float32), np.zeros((0, raw_dim), np.float32), ints, ints, ints, ints,
            np.zeros(0), ints, np.zeros(0, dtype=bool), {},
        )  # fmt: skip

    @classmethod
    def concatenate(cls, parts: list[ExpertDataset]) -> ExpertDataset:
        """The rows of ``parts`` in order (episode numbers renumbered to stay distinct).

        :raises ExpertError: no parts, or parts of different observation sizes.
        """
        if not parts:
            raise ExpertError("no expert data to join")
        dims = {p.observations.shape[1] for p in parts}
        if len(dims) != 1:
            raise ExpertError(f"expert data of different observation sizes cannot be joined: {sorted(dims)}")
        arrays: dict[str, list[np.ndarray]] = {name: [] for name in _ARRAYS}
        offset = 0
        for part in parts:
            for name in _ARRAYS:
                value = getattr(part, name)
                arrays[name].append(value + offset if name == "episodes" else value)
            offset += int(part.episodes.max()) + 1 if len(part) else 0
        info = {"parts": [p.info for p in parts]}
        return cls(**{name: np.concatenate(values) for name, values in arrays.items()}, info=info)

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        np.savez(buffer, **{name: getattr(self, name) for name in _ARRAYS}, info=np.array(json.dumps(self.info)))
        return buffer.getvalue()

    @classmethod
    def from_file(cls, path: Path) -> ExpertDataset:
        with np.load(path, allow_pickle=False) as data:
            return cls(**{name: data[name] for name in _ARRAYS}, info=json.loads(str(data["info"])))

    def save(self, path: Path | str) -> Path:
        """Write the dataset to one ``.npz`` file, atomically."""
        return atomic_write_bytes(path, self.to_bytes())

    def check(self, action_count: int | None = None) -> ExpertDataset:
        """``self`` if it can train a learner (rows, finite observations, actions in range).

        :raises ExpertError: an empty dataset, non-finite observations or an action outside ``[0, K)``.
        """
        if len(self) == 0:
            raise ExpertError("the expert dataset is empty: collect at least one episode (episodes >= 1)")
        if not np.all(np.isfinite(self.observations)):
            raise ExpertError("the expert dataset has non-finite observations")
        if action_count is not None and (self.actions.min() < 0 or self.actions.max() >= action_count):
            raise ExpertError(
                f"the expert dataset's actions lie in [{self.actions.min()}, {self.actions.max()}], "
                f"outside the env's [0, {action_count}): collected with another action grid"
            )
        return self


def _recipe_key(recipe: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(recipe, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _run_episode(
    env: EventLevelEnv, expert: HoldTrigger, start: np.ndarray, learner: Callable[[np.ndarray], np.ndarray] | None,
    first_only: bool,
) -> tuple[dict[str, list[Any]], dict[str, Any]]:  # fmt: skip
    """One episode from ``start``: per decision the expert's label (executed unless ``learner``)."""
    obs, _ = env.reset(options={"initial_state": start})
    rows: dict[str, list[Any]] = {name: [] for name in _ARRAYS if name != "episodes"}
    forced = 0
    total = 0.0
    elapsed = 0
    while True:
        raw = env.vector.decision_observations
        table = env.vector.decision_holds
        # the check periods left in the episode, as the expert's own per-check run tells it
        # (HoldTrigger.predict): a horizon-aware planner shortens its window near the end
        expert.remaining = np.array([max(1, int(env.vector.max_steps) - elapsed)], dtype=np.int64)
        expert_hold, _ = expert.choose_holds(raw)
        label = int(label_actions(table, expert_hold)[0])
        action = label if learner is None else int(np.asarray(learner(obs[None, :])).reshape(-1)[0])
        rows["observations"].append(obs.copy())
        rows["raw_observations"].append(raw[0].copy())
        rows["actions"].append(label)
        rows["expert_holds"].append(int(expert_hold[0]))
        rows["holds"].append(int(table[0, label]))
        rows["first"].append(not rows["first"])
        if first_only:
            rows["rewards"].append(0.0)
            rows["taken"].append(0)
            break
        obs, reward, terminated, truncated, info = env.step(action)
        rows["rewards"].append(reward)
        rows["taken"].append(int(info["hold"]))
        elapsed += int(info["hold"])
        total += reward
        forced += int(info["forced"])
        if terminated or truncated:
            break
    summary = {"decisions": len(rows["actions"]), "forced": forced, "return": total}
    if not first_only:
        summary["failed"] = bool(terminated)
    return rows, summary


def collect_expert_data(
    plant: Plant,
    expert: HoldTrigger,
    env_settings: dict[str, Any],
    episodes: int,
    *,
    seed: int = 0,
    stream: tuple[int, ...] = (EXPERT_STREAM,),
    first_only: bool = False,
    learner: Callable[[np.ndarray], np.ndarray] | None = None,
    learner_key: str | None = None,
    directory: Path | str | None = None,
    chunk: int = 20,
    progress: bool = True,
    description: str = "expert",
) -> ExpertDataset:
    """``episodes`` event-level episodes labelled by ``expert`` (see the module docstring).

    :param env_settings: the :class:`~etc_gym.envs.event_env.EventLevelEnv` keywords (its action
        grid, features, shield and :class:`~etc_gym.envs.config.EnvConfig` settings): the env the
        learner trains in.
    :param episodes: episodes (or, with ``first_only``, first decisions) to collect.
    :param seed: the starts' seed; :param stream: their spawn key prefix.
    :param first_only: record only each episode's first decision (one expert call per start).
    :param learner: DAgger: ``learner(observations (1, d)) -> actions`` is executed instead of
        the label; ``learner_key`` names it in the cache (required with a ``directory``).
    :param directory: cache folder (None: nothing cached); chunks of ``chunk`` episodes.
    :param progress: a tqdm bar over episodes.
    :returns: the dataset; ``info`` holds the recipe, per-episode summaries and the seconds spent.
    :raises ExpertError: a bad expert, ``episodes < 1`` or a learner without its cache key.
    """
    check_expert(expert, plant)
    integer(episodes, "episodes", minimum=1, error=ExpertError)
    integer(chunk, "chunk", minimum=1, error=ExpertError)
    if learner is not None and directory is not None and not learner_key:
        raise ExpertError("a learner's data are cached under its key: give learner_key (e.g. a hash of its weights)")
    env = EventLevelEnv(plant, **env_settings)
    recipe = {
        "format": DATA_FORMAT,
        "plant": plant.name,
        "expert": expert.describe(),
        "env": env_settings,
        "seed": int(seed),
        "stream": list(stream),
        "first_only": bool(first_only),
        "learner": learner_key,
        "chunk": int(chunk),
    }
    folder = None
    if directory is not None:
        folder = Path(directory) / f"{description}-{_recipe_key(recipe)}"
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "recipe.json", json.dumps(recipe, indent=1, default=str))
    starts = episode_starts(plant, episodes, seed, *stream)
    parts: list[ExpertDataset] = []
    seconds = 0.0
    bar = tqdm(total=episodes, desc=f"{description} ({plant.name})", unit="episode", disable=not progress)
    try:
        for lo in range(0, episodes, chunk):
            hi = min(episodes, lo + chunk)
            path = None if folder is None else folder / f"episodes_{lo:06d}_{hi:06d}.npz"
            if path is not None and path.exists():
                part = ExpertDataset.from_file(path)
            else:
                began = time.perf_counter()
                part = _collect_chunk(env, expert, starts[lo:hi], learner, first_only)
                part.info["seconds"] = time.perf_counter() - began
                if path is not None:
                    part.save(path)
            seconds += float(part.info.get("seconds", 0.0))
            parts.append(part)
            bar.update(hi - lo)
            bar.set_postfix(decisions=sum(len(p) for p in parts))
            check_interrupt()
    finally:
        bar.close()
    data = ExpertDataset.concatenate(parts)
    summaries = [s for p in parts for s in p.info["episodes"]]
    data.info = {"recipe": recipe, "episodes": summaries, "seconds": seconds, "folder": str(folder or "")}
    return data


def _collect_chunk(
    env: EventLevelEnv, expert: HoldTrigger, starts: np.ndarray, learner: Any, first_only: bool
) -> ExpertDataset:
    columns: dict[str, list[Any]] = {name: [] for name in _ARRAYS}
    summaries = []
    for k, start in enumerate(starts):
        rows, summary = _run_episode(env, expert, start, learner, first_only)
        for name, values in rows.items():
            columns[name].extend(values)
        columns["episodes"].extend([k] * len(rows["actions"]))
        summaries.append({"start": start.tolist(), **summary})
    return ExpertDataset(
        observations=np.asarray(columns["observations"], dtype=np.float32),
        raw_observations=np.asarray(columns["raw_observations"], dtype=np.float32),
        actions=np.asarray(columns["actions"], dtype=np.int64),
        expert_holds=np.asarray(columns["expert_holds"], dtype=np.int64),
        holds=np.asarray(columns["holds"], dtype=np.int64),
        taken=np.asarray(columns["taken"], dtype=np.int64),
        rewards=np.asarray(columns["rewards"], dtype=float),
        episodes=np.asarray(columns["episodes"], dtype=np.int64),
        first=np.asarray(columns["first"], dtype=bool),
        info={"episodes": summaries},
    )
