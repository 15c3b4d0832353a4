"""Learning an event-level trigger from a planner: behaviour cloning, DAgger, then PPO behind the shield.

The planner (:mod:`etc_gym.baselines.planner`) finds few updates by searching the model at every
event; a network decides in microseconds.  :func:`train_imitation` amortises the one into the other:

1. **Expert data** (:func:`etc_gym.agents.expert.collect_expert_data`): episodes of the event-level
   env the learner trains in, each decision labelled with the action nearest the planner's hold.
2. **Behaviour cloning** (:func:`clone_policy`): the SB3 PPO policy's own network
   (``ActorCriticPolicy``, the architecture PPO trains) fitted by cross-entropy to the labels, on
   observations normalised by the data's statistics (as ``VecNormalize`` does; they become its
   initial statistics); the value network fitted to the data's discounted returns
   (:func:`fit_value`), so PPO starts with a critic of the clone's returns.  The ``imitation``
   package does this too, but pins old Gymnasium and SB3 releases; the loop is twenty lines.
3. **DAgger** (``dagger_rounds``): the clone runs episodes, the expert labels the decisions it
   meets, the clone is fitted again to all data.
4. **PPO fine-tuning** (``finetune``): :func:`etc_gym.agents.train_trigger` from the clone
   (``initialize``), behind the shield; the clone is validated first, so the best trigger is
   never worse than it on the validation states.

A run folder holds ``expert/`` (the cached expert data), ``clone_trigger.zip`` (the clone),
``imitation.json`` (settings, data sizes, seconds per stage) and what
:func:`~etc_gym.agents.train_trigger` writes (``best_trigger.zip``, ``trigger.zip``, the
checkpoint; without fine-tuning both files are the clone).  Every file loads with
:func:`etc_gym.agents.load_trigger`.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from etc_gym.agents.events import event_env_settings, event_metadata
from etc_gym.agents.expert import (
    DAGGER_STREAM,
    EXPERT_STREAM,
    FIRST_STREAM,
    ExpertDataset,
    ExpertError,
    collect_expert_data,
    make_expert,
)
from etc_gym.agents.hyperparams import declares_imitation, imitation_settings_for
from etc_gym.agents.hyperparams.base import PPOHyperparams
from etc_gym.agents.hyperparams.imitation import ImitationSettings
from etc_gym.agents.learned import LearnedTrigger
from etc_gym.agents.serialization.sb3_codec import build_policy, inference_ppo
from etc_gym.agents.train_settings import TrainReporting, TrainSettings
from etc_gym.agents.training import BEST_FILE, CHECKPOINT_FILE, FINAL_FILE, run_metadata, train_trigger
from etc_gym.atomic import atomic_write_text
from etc_gym.envs.event_env import EventLevelVectorEnv
from etc_gym.errors import InvalidTypeError
from etc_gym.locks import FolderLock
from etc_gym.plants.numeric import Plant

__all__ = [
    "CLONE_FILE",
    "SUMMARY_FILE",
    "ImitationResult",
    "Normalization",
    "new_policy",
    "clone_policy",
    "fit_value",
    "discounted_returns",
    "clone_trigger",
    "imitation_plan",
    "train_imitation",
]

CLONE_FILE = "clone_trigger.zip"
SUMMARY_FILE = "imitation.json"
EPSILON = 1e-8
"""``VecNormalize``'s epsilon (the observation statistics' floor)."""


@dataclass(frozen=True)
class Normalization:
    """Observation statistics as ``VecNormalize`` keeps them (mean, variance, sample count, clip)."""

    mean: np.ndarray
    var: np.ndarray
    count: float
    clip: float = 10.0

    @classmethod
    def of(cls, observations: np.ndarray, clip: float = 10.0) -> Normalization:
        obs = np.asarray(observations, dtype=np.float64)
        return cls(obs.mean(axis=0), obs.var(axis=0), float(obs.shape[0]), float(clip))

    def apply(self, observations: np.ndarray) -> np.ndarray:
        obs = (np.asarray(observations, dtype=np.float64) - self.mean) / np.sqrt(self.var + EPSILON)
        return np.clip(obs, -self.clip, self.clip).astype(np.float32)


def new_policy(hp: PPOHyperparams, observation_space: Any, action_space: Any, seed: int) -> Any:
    """A fresh SB3 ``ActorCriticPolicy`` as PPO builds it for ``hp`` (its ``net_arch``, tanh), seeded."""
    torch.manual_seed(seed)
    return build_policy(
        observation_space, action_space, {"net_arch": list(hp.net_arch), "activation_fn": torch.nn.Tanh}
    )


def _actor_parameters(policy: Any) -> list[torch.nn.Parameter]:
    return [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]


def _critic_parameters(policy: Any) -> list[torch.nn.Parameter]:
    return [*policy.mlp_extractor.value_net.parameters(), *policy.value_net.parameters()]


def _minibatches(size: int, batch_size: int, rng: np.random.Generator) -> list[np.ndarray]:
    order = rng.permutation(size)
    return [order[i : i + batch_size] for i in range(0, size, batch_size)]


def clone_policy(
    policy: Any,
    observations: np.ndarray,
    actions: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    epochs: int = 40,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, float]:
    """Behaviour cloning: fit the policy's action distribution (``policy.get_distribution``) to
    ``actions`` by weighted cross-entropy, Adam on the actor's parameters only; deterministic for a
    seed (minibatch order from ``numpy``, one torch thread).  ``observations`` are as the network
    sees them (normalised).  Returns the last epoch's mean loss and the accuracy of the arg-max.

    :raises ExpertError: no rows, or observations and actions of different lengths.
    """
    obs = torch.as_tensor(np.asarray(observations, dtype=np.float32))
    act = torch.as_tensor(np.asarray(actions, dtype=np.int64))
    if obs.shape[0] == 0 or obs.shape[0] != act.shape[0]:
        raise ExpertError(
            f"cloning needs as many actions as observations, at least one; got {obs.shape[0]} and {act.shape[0]}"
        )
    w = torch.ones(obs.shape[0]) if weights is None else torch.as_tensor(np.asarray(weights, dtype=np.float32))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    optimizer = torch.optim.Adam(_actor_parameters(policy), lr=learning_rate)
    policy.set_training_mode(True)
    loss_value = float("nan")
    for _ in tqdm(range(epochs), desc="cloning", unit="epoch", disable=not progress, leave=False):
        total, weight = 0.0, 0.0
        for idx in _minibatches(obs.shape[0], batch_size, rng):
            batch_w = w[idx]
            loss = -(policy.get_distribution(obs[idx]).log_prob(act[idx]) * batch_w).sum() / batch_w.sum().clamp_min(
                1e-12
            )
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * float(batch_w.sum())
            weight += float(batch_w.sum())
        loss_value = total / max(weight, 1e-12)
    policy.set_training_mode(False)
    with torch.no_grad():
        picks = policy.get_distribution(obs).distribution.probs.argmax(dim=1)
    return {"loss": loss_value, "accuracy": float((picks == act).float().mean())}


def discounted_returns(data: ExpertDataset, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Per row of the whole episodes of ``data`` (first-decision-only rows left out): the discounted
    return from that decision to the episode's end.  ``(rows, returns)``."""
    rows, returns = [], []
    single = np.bincount(data.episodes) == 1 if len(data) else np.zeros(0, dtype=bool)
    for episode in np.unique(data.episodes):
        idx = np.flatnonzero(data.episodes == episode)
        if single[episode] and data.taken[idx[0]] == 0:
            continue  # a first decision alone (its episode was not run)
        running = 0.0
        out = np.empty(idx.size)
        for k in range(idx.size - 1, -1, -1):
            running = data.rewards[idx[k]] + gamma * running
            out[k] = running
        rows.append(idx)
        returns.append(out)
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    return np.concatenate(rows), np.concatenate(returns)


def fit_value(
    policy: Any, observations: np.ndarray, returns: np.ndarray, *, epochs: int = 40, batch_size: int = 256,
    learning_rate: float = 1e-3, seed: int = 0,
) -> float:  # fmt: skip
    """Fit the policy's value network (``policy.predict_values``) to ``returns`` by squared error,
    Adam on the critic's parameters only; returns the last epoch's mean loss."""
    if not len(returns) or not epochs:
        return float("nan")
    obs = torch.as_tensor(np.asarray(observations, dtype=np.float32))
    target = torch.as_tensor(np.asarray(returns, dtype=np.float32))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    optimizer = torch.optim.Adam(_critic_parameters(policy), lr=learning_rate)
    loss_value = float("nan")
    for _ in range(epochs):
        total = 0.0
        for idx in _minibatches(obs.shape[0], batch_size, rng):
            loss = torch.nn.functional.mse_loss(policy.predict_values(obs[idx]).flatten(), target[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * idx.size
        loss_value = total / obs.shape[0]
    return loss_value


def clone_trigger(policy: Any, plant: Plant, normalization: Normalization, metadata: dict[str, Any]) -> LearnedTrigger:
    """The cloned network as a trigger (its file reads back with :func:`etc_gym.agents.load_trigger`)."""
    norm = normalization
    return LearnedTrigger(inference_ppo(policy), plant, norm.mean, norm.var, EPSILON, norm.clip, metadata)


def _weights_key(policy: Any, normalization: Normalization) -> str:
    digest = hashlib.sha256()
    for name, tensor in sorted(policy.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().numpy().tobytes())
    digest.update(normalization.mean.tobytes())
    digest.update(normalization.var.tobytes())
    return digest.hexdigest()[:16]


@dataclass
class ImitationResult:
    """What :func:`train_imitation` produced: the run folder, its trigger files, the seconds per
    stage (``expert``, ``cloning``, ``dagger``, ``finetune``), the data's size and the settings."""

    run_dir: Path
    best_path: Path
    clone_path: Path
    seconds: dict[str, float]
    decisions: int
    expert_episodes: int
    settings: ImitationSettings
    clone_fit: list[dict[str, float]] = field(default_factory=list)
    interrupted: bool = False
    interrupt_signal: int | None = None


def _fit(
    settings: ImitationSettings, hp: PPOHyperparams, venv: EventLevelVectorEnv, data: ExpertDataset, seed: int,
    progress: bool,
) -> tuple[Any, Normalization, dict[str, float]]:  # fmt: skip
    """A new policy cloned on ``data`` (and its value fitted): the policy, its normalization, the fit."""
    data.check(int(venv.single_action_space.n))  # type: ignore[attr-defined]
    norm = Normalization.of(data.observations, hp.clip_observation)
    policy = new_policy(hp, venv.single_observation_space, venv.single_action_space, seed)
    obs = norm.apply(data.observations)
    weights = np.where(data.first, settings.first_weight, 1.0)
    fit = clone_policy(
        policy, obs, data.actions, weights=weights, epochs=settings.epochs, batch_size=settings.batch_size,
        learning_rate=settings.learning_rate, seed=seed, progress=progress,
    )  # fmt: skip
    rows, returns = discounted_returns(data, hp.gamma)
    fit["value_loss"] = fit_value(
        policy, obs[rows], returns, epochs=settings.value_epochs, batch_size=settings.batch_size,
        learning_rate=settings.learning_rate, seed=seed,
    )  # fmt: skip
    fit["rows"] = float(len(data))
    return policy, norm, fit


def imitation_plan(
    plant: Plant, imitate: str, episodes: int | None = None, finetune_timesteps: int | None = None
) -> ImitationSettings | None:
    """The imitation settings a command line asks for: ``imitate`` ``"none"`` (None: PPO alone),
    ``"auto"`` (the plant's settings where its module declares them, else None), ``"planner"`` (the
    plant's settings) or the rule name of the expert (the plant's settings with that expert; a
    planner's own defaults); ``episodes`` and ``finetune_timesteps`` override the settings.

    :raises ExpertError: a rule that is not a hold trigger.
    """
    if imitate == "none" or (imitate == "auto" and not declares_imitation(plant)):
        return None
    settings = imitation_settings_for(plant)
    if imitate not in ("auto", "planner"):
        same = imitate == settings.expert
        settings = settings.with_overrides(expert=imitate, expert_settings=settings.expert_settings if same else {})
    make_expert(settings.expert, plant, **settings.expert_settings)  # refused here, before any work
    ppo = None if finetune_timesteps is None else {"total_timesteps": finetune_timesteps}
    return settings.with_overrides(episodes=episodes, ppo=ppo)


def train_imitation(
    plant: Plant,
    out_dir: Path | str,
    *,
    seed: int = 0,
    settings: ImitationSettings | None = None,
    progress: bool = True,
    expert_dir: Path | str | None = None,
    folder_lock: FolderLock | None = None,
    resume: bool = False,
) -> ImitationResult:
    """Learn an event-level trigger for ``plant`` from its planner (see the module docstring).

    :param out_dir: the run folder.
    :param resume: continue the PPO fine-tuning from the folder's checkpoint (the expert data come
        from their cache, the clone is fitted again: deterministic).
    :param seed: the expert data's starts, the network's initialization and minibatches, PPO's seed.
    :param settings: :class:`~etc_gym.agents.hyperparams.imitation.ImitationSettings` (None: the
        plant's, :func:`~etc_gym.agents.hyperparams.imitation_settings_for`).
    :param expert_dir: where the expert data are cached (None: ``out_dir/expert``; a shared folder
        lets runs of the same seed and settings reuse them).
    :param folder_lock: a held lock of ``out_dir`` (None: one is taken here).
    :raises ExpertError: a bad expert or expert data (e.g. a rule that is not a hold trigger).
    """
    if not isinstance(plant, Plant):
        raise InvalidTypeError(f"plant must be an etc_gym Plant, got {type(plant).__name__}")
    settings = imitation_settings_for(plant) if settings is None else settings
    if not isinstance(settings, ImitationSettings) or settings.plant != plant.name:
        raise ExpertError(f"settings must be ImitationSettings for plant {plant.name!r}, got {settings!r}")
    hp = settings.ppo
    expert = make_expert(settings.expert, plant, **settings.expert_settings)
    run_dir = Path(out_dir)
    lock = folder_lock or FolderLock(run_dir, "imitation run")
    own_lock = folder_lock is None
    if own_lock:
        lock.__enter__()
    try:
        torch.set_num_threads(1)
        return _train(plant, run_dir, seed, settings, hp, expert, progress, expert_dir, lock, resume)
    finally:
        if own_lock:
            lock.release()


def _train(
    plant: Plant, run_dir: Path, seed: int, settings: ImitationSettings, hp: PPOHyperparams, expert: Any,
    progress: bool, expert_dir: Path | str | None, lock: FolderLock, resume: bool,
) -> ImitationResult:  # fmt: skip
    env_settings = event_env_settings(hp)
    venv = EventLevelVectorEnv(plant, num_envs=1, **env_settings)
    cache = run_dir / "expert" if expert_dir is None else Path(expert_dir)
    seconds: dict[str, float] = {}
    resume = resume and (run_dir / CHECKPOINT_FILE).exists()
    fits: list[dict[str, float]] = []
    started = time.perf_counter()
    data = collect_expert_data(
        plant, expert, env_settings, settings.episodes, seed=seed, stream=(EXPERT_STREAM,), directory=cache,
        progress=progress, description="expert",
    )  # fmt: skip
    parts = [data]
    if settings.first_decisions:
        parts.append(
            collect_expert_data(
                plant,
                expert,
                env_settings,
                settings.first_decisions,
                seed=seed,
                stream=(FIRST_STREAM,),
                first_only=True,
                directory=cache,
                progress=progress,
                description="first",
            )  # fmt: skip
        )
    seconds["expert"] = round(sum(float(p.info["seconds"]) for p in parts), 2)
    seconds["expert_wall"] = round(time.perf_counter() - started, 2)
    started = time.perf_counter()
    aggregate = ExpertDataset.concatenate(parts)
    policy, norm, fit = _fit(settings, hp, venv, aggregate, seed, progress)
    fits.append(fit)
    seconds["cloning"] = round(time.perf_counter() - started, 2)
    base_meta = _metadata(plant, hp, venv, seed, settings)
    started = time.perf_counter()
    for round_ in range(1, settings.dagger_rounds + 1):
        learner = clone_trigger(policy, plant, norm, base_meta)

        def act(obs: np.ndarray, trigger: Any = learner) -> np.ndarray:
            return np.argmax(trigger.action_probabilities(obs), axis=1)

        visited = collect_expert_data(
            plant, expert, env_settings, settings.dagger_episodes, seed=seed, stream=(DAGGER_STREAM, round_),
            learner=act,
            learner_key=_weights_key(policy, norm), directory=cache, progress=progress, description=f"dagger{round_}",
        )  # fmt: skip
        parts.append(visited)
        aggregate = ExpertDataset.concatenate(parts)
        policy, norm, fit = _fit(settings, hp, venv, aggregate, seed, progress)
        fits.append(
            {
                **fit,
                "round": float(round_),
                "learner_updates": float(np.mean([e["decisions"] for e in visited.info["episodes"]])),
            }
        )
    seconds["dagger"] = round(time.perf_counter() - started, 2)
    clone = clone_trigger(policy, plant, norm, {**base_meta, "timesteps": 0})
    clone_path = clone.save(run_dir / CLONE_FILE)
    summary: dict[str, Any] = {
        "plant": plant.name,
        "seed": seed,
        "settings": settings.to_dict(),
        "expert": expert.describe(),
        "decisions": len(aggregate),
        "expert_episodes": settings.episodes,
        "fits": fits,
        "seconds": seconds,
    }
    best_path = run_dir / BEST_FILE
    interrupted, signum = False, None
    if settings.finetune:
        started = time.perf_counter()

        def initialize(model: Any) -> None:  # the clone's weights and statistics in PPO's model
            model.policy.load_state_dict(policy.state_dict())
            vec_normalize = model.get_vec_normalize_env()
            if vec_normalize is not None and vec_normalize.norm_obs:
                vec_normalize.obs_rms.mean = norm.mean.copy()
                vec_normalize.obs_rms.var = norm.var.copy()
                vec_normalize.obs_rms.count = norm.count

        result = train_trigger(
            plant, out_dir=run_dir, seed=seed, settings=TrainSettings(hyperparams=hp),
            report=TrainReporting(progress_bar=progress), folder_lock=lock, resume=resume, initialize=initialize,
        )  # fmt: skip
        interrupted, signum = result.interrupted, result.interrupt_signal
        seconds["finetune"] = round(time.perf_counter() - started, 2)
        summary["finetune_timesteps"] = result.timesteps
        summary["finetune_train_seconds"] = round(result.train_seconds, 2)
        best_path = result.best_path
    else:
        clone.save(best_path)
        clone.save(run_dir / FINAL_FILE)
    summary["seconds"] = seconds
    atomic_write_text(run_dir / SUMMARY_FILE, json.dumps(summary, indent=1, default=float))
    return ImitationResult(
        run_dir=run_dir, best_path=best_path, clone_path=clone_path, seconds=seconds, decisions=len(aggregate),
        expert_episodes=settings.episodes, settings=settings, clone_fit=fits, interrupted=interrupted,
        interrupt_signal=signum,
    )  # fmt: skip


def _metadata(
    plant: Plant, hp: PPOHyperparams, venv: EventLevelVectorEnv, seed: int, settings: ImitationSettings
) -> dict[str, Any]:
    """The clone's trigger metadata: what :func:`~etc_gym.agents.train_trigger` records for an
    event-level run, and how it was learned."""
    return {
        **run_metadata(plant, seed, hp),
        **event_metadata(hp, venv),
        "imitation": {
            "expert": settings.expert,
            "expert_settings": settings.expert_settings,
            "episodes": settings.episodes,
            "first_decisions": settings.first_decisions,
            "dagger_rounds": settings.dagger_rounds,
        },
    }
