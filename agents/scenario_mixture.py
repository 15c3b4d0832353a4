"""Robust training: every training episode under a scenario drawn at random (domain randomisation).

A robust trigger is trained with ``train_scenarios`` (``python train.py --robust`` or
``--scenarios disturbed noisy ...``): each training episode draws, from a seeded stream, one of
the named scenarios (:data:`etc_gym.envs.scenario.NAMED_SCENARIOS`, the plant's own magnitudes)
uniformly, and then its magnitude uniformly in ``[0, scale x the named magnitude]``:

* ``disturbed``: the disturbance amplitude (switching rate as named);
* ``noisy``: one factor on the noise standard deviation of every state;
* ``mismatched``: every parameter factor ``1 + u (f - 1)`` for the named factor ``f``, with ``u``
  on a grid of :data:`MISMATCH_LEVELS` steps (each level is a model of its own, built once per
  sub-env and reused).  A level whose model the environment refuses is left out of the draws,
  with a warning (none of the built-in plants' levels is: the integrated model of a mismatch
  keeps the nominal analysis, see :meth:`etc_gym.plants.numeric.Plant.integrating`);
* ``delayed``: a delay on the grid of the training integration step (the delayed episodes
  integrate with :func:`delay_substeps` RK4 steps per training check period, so the named delay,
  one check period of the *evaluation*, is representable at the coarser training check period);
* ``lossy``: the loss probability;
* ``nominal``: the nominal model.

Why in this layer, and how: a scenario is a property of an environment's step function (the
mismatched model, the delay's integration grid, the random streams), fixed when the environment is
built, so drawing one per episode inside the batched env would change
:mod:`etc_gym.envs.core`.  :class:`ScenarioMixtureVecEnv` is instead an SB3 ``VecEnv`` of
``n_envs`` *slots*, each a batch-of-one etc-gym env (the same step function as every other env)
built for its episode's scenario; when a slot's episode ends it draws the next scenario and
starts the next episode in an env built for it.  This costs the batching of the nominal training
env (a step of 16 slots is about 16 batch-of-one steps: roughly 1.5x the wall time of a nominal
training run at the hyperparameter files' budgets) and buys per-episode draws of both the
scenario and its magnitude.

Seeds: slot ``i`` draws from its own stream ``SeedSequence(seed, spawn_key=(SCENARIO_STREAM,
i))``: the scenario, the magnitude and the seed of the episode's env (initial state and the
scenario's own random streams), in that order, so the same seed gives the same run.
"""

from __future__ import annotations

import warnings
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from etc_gym.checks import positive_integer, positive_number, short_repr
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.sb3_adapter import EventTriggeredSB3VecEnv, make_sb3_vec_env
from etc_gym.envs.scenario import NAMED_SCENARIOS, Scenario, named_scenario
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant

__all__ = [
    "ROBUST",
    "SCENARIO_STREAM",
    "MISMATCH_LEVELS",
    "EpisodeDraw",
    "ScenarioSampler",
    "ScenarioMixtureVecEnv",
    "check_training_scenarios",
    "check_scenario_scale",
    "robust_scenarios",
    "delay_substeps",
]

ROBUST = "robust"
"""Shorthand for every named scenario the plant has (:func:`robust_scenarios`)."""
SCENARIO_STREAM = 11
"""Spawn key of the scenario draws (slot ``i``: ``SeedSequence(seed, spawn_key=(11, i))``)."""
MISMATCH_LEVELS = 4
"""Magnitude grid of the mismatched episodes (each level is a plant model of its own)."""


def robust_scenarios(plant: Plant) -> tuple[str, ...]:
    """Every named scenario of ``plant``: :data:`NAMED_SCENARIOS`, without ``mismatched`` for a
    plant that declares no parameters."""
    return tuple(s for s in NAMED_SCENARIOS if s != "mismatched" or plant.spec.parameters)


def check_training_scenarios(names: Sequence[str] | str | None, plant: Plant | None = None) -> tuple[str, ...] | None:
    """``names`` as a tuple of named scenarios (``"robust"`` expanded; None stays None), or a clear error.

    :param names: scenario names, ``"robust"`` (alone), or None (nominal training).
    :param plant: with a plant, also check that each scenario exists for it (``mismatched`` needs parameters)
        and expand ``"robust"``; without, ``"robust"`` is kept as it is.
    :raises ValueError: for an unknown or repeated name, an empty list, ``robust`` mixed with names,
        or ``mismatched`` for a plant without parameters.
    """
    if names is None:
        return None
    items = (names,) if isinstance(names, str) else tuple(names)
    if not items or not all(isinstance(n, str) for n in items):
        raise InvalidInputError(
            f"train_scenarios must be a non-empty list of scenario names or {ROBUST!r}; "
            f"allowed: {list(NAMED_SCENARIOS)} or {ROBUST!r}, got {names!r}"
        )
    if ROBUST in items:
        if len(items) > 1:
            raise InvalidInputError(f"{ROBUST!r} means every named scenario: give it alone, got {list(items)}")
        return robust_scenarios(plant) if plant is not None else (ROBUST,)
    unknown = [n for n in items if n not in NAMED_SCENARIOS]
    if unknown:
        raise InvalidInputError(
            f"unknown training scenario(s) {unknown}; allowed: {list(NAMED_SCENARIOS)} or {ROBUST!r}"
        )
    if len(set(items)) != len(items):
        raise InvalidInputError(f"training scenarios must be distinct, got {list(items)}")
    if plant is not None:
        allowed = robust_scenarios(plant)
        missing = [n for n in items if n not in allowed]
        if missing:
            raise InvalidInputError(
                f"plant {plant.name!r} declares no parameters, so it has no {missing[0]!r} scenario; "
                f"allowed for it: {list(allowed)}"
            )
    return items


def check_scenario_scale(scale: Any) -> float:
    """``scale`` as a positive finite float, or a clear error."""
    try:
        return positive_number(scale, "train_scenario_scale")
    except InvalidInputError:
        raise InvalidInputError(
            "train_scenario_scale must be a positive finite number (the largest training magnitude as a "
            f"multiple of the named scenario's), got {short_repr(scale)}"
        ) from None


def delay_substeps(train_dt: float, delay: float, substeps: int) -> int:
    """RK4 steps per training check period for delayed episodes: the named ``delay`` on the grid.

    Two grid points per named delay when ``train_dt`` is a multiple of it (so the drawn delay is
    0, half or all of it); otherwise the training env's own ``substeps`` (the delay is then rounded
    to that grid, at most ``train_dt``).
    """
    if delay <= 0:
        return substeps
    ratio = train_dt / delay
    if abs(ratio - round(ratio)) < 1e-9 * max(ratio, 1.0) and round(ratio) >= 1:
        return max(substeps, 2 * int(round(ratio)))
    return substeps


@dataclass(frozen=True)
class EpisodeDraw:
    """What one training episode met: the named scenario, the magnitude fraction and the scenario."""

    slot: int
    name: str
    fraction: float
    scenario: Scenario
    substeps: int
    env_seed: int


class ScenarioSampler:
    """Draws an episode's scenario: a name uniformly from ``names``, a magnitude fraction uniformly in
    ``[0, scale]`` of the named magnitude (see the module docstring).

    :param plant: the plant (the named magnitudes come from its scales).
    :param names: named scenarios (:func:`check_training_scenarios`).
    :param env_settings: the training env's :class:`~etc_gym.envs.config.EnvConfig` settings
        (their ``dt`` and ``substeps`` set the delay grid).
    :param scale: the largest magnitude as a multiple of the named one.
    """

    def __init__(self, plant: Plant, names: Sequence[str], env_settings: dict[str, Any], scale: float = 1.0) -> None:
        self.names = check_training_scenarios(names, plant) or ()
        self.scale = check_scenario_scale(scale)
        self.named = {name: named_scenario(name, plant) for name in self.names}
        settings = {k: v for k, v in env_settings.items() if k in EnvConfig.__dataclass_fields__}
        resolved = EnvConfig(**settings).resolved(plant)
        self.dt = float(resolved.dt)  # type: ignore[arg-type]
        self.substeps = int(resolved.substeps)
        named_delay = self.named["delayed"].delay if "delayed" in self.named else 0.0
        self.delay_substeps = delay_substeps(self.dt, named_delay, self.substeps)
        self.mismatch_levels: tuple[int, ...] = ()
        if "mismatched" in self.named:
            self.mismatch_levels = self._buildable_levels(plant, settings)

    def _mismatch(self, level: int) -> dict[str, float]:
        fraction = self.scale * level / MISMATCH_LEVELS
        return {k: 1.0 + fraction * (f - 1.0) for k, f in self.named["mismatched"].mismatch.items()}

    def _buildable_levels(self, plant: Plant, settings: dict[str, Any]) -> tuple[int, ...]:
        levels, refused = [], []
        for level in range(1, MISMATCH_LEVELS + 1):
            try:
                EnvConfig(**settings, scenario=Scenario(mismatch=self._mismatch(level))).resolved(plant)
                plant.integrating(plant.spec.with_parameters(self._mismatch(level)))  # the env's true plant
            except Exception as exc:  # noqa: BLE001 - any refusal of the model: leave the level out
                refused.append(f"{self.scale * level / MISMATCH_LEVELS:g} ({type(exc).__name__})")
            else:
                levels.append(level)
        if refused:
            warnings.warn(
                f"plant {plant.name!r}: mismatched training episodes leave out the magnitude fraction(s) "
                f"{', '.join(refused)} of the named mismatch: the environment refuses those models",
                RuntimeWarning,
                stacklevel=3,
            )
        if not levels:
            raise InvalidInputError(f"plant {plant.name!r}: no mismatched model can be built; drop 'mismatched'")
        return tuple(levels)

    def draw(self, rng: np.random.Generator) -> tuple[str, float, Scenario, int]:
        """``(name, fraction, scenario, substeps)`` for one episode, from ``rng`` (two draws)."""
        name = self.names[int(rng.integers(len(self.names)))]
        fraction = float(rng.uniform(0.0, self.scale))
        named = self.named[name]
        substeps = self.substeps
        if name == "disturbed":
            scenario = replace(named, disturbance_amplitude=fraction * named.disturbance_amplitude)
        elif name == "noisy":
            noise = np.atleast_1d(np.asarray(named.noise_std, dtype=float)) * fraction
            scenario = replace(named, noise_std=tuple(noise.tolist()))
        elif name == "mismatched":  # a level of the grid, uniformly (the same draw as the others)
            level = self.mismatch_levels[
                min(int(fraction / self.scale * len(self.mismatch_levels)), len(self.mismatch_levels) - 1)
            ]
            fraction = self.scale * level / MISMATCH_LEVELS
            scenario = replace(named, mismatch=self._mismatch(level))
        elif name == "delayed":
            substeps = self.delay_substeps
            h = self.dt / substeps
            steps = min(int(round(fraction * named.delay / h)), substeps)
            fraction = steps * h / named.delay if named.delay > 0 else 0.0
            scenario = replace(named, delay=steps * h)
        elif name == "lossy":
            scenario = replace(named, loss_probability=min(1.0, fraction * named.loss_probability))
        else:
            scenario = named
        return name, fraction, scenario, substeps


class ScenarioMixtureVecEnv(VecEnv):
    """An SB3 ``VecEnv`` of ``n_envs`` slots whose every episode runs under a freshly drawn scenario.

    Each slot is a batch-of-one :class:`~etc_gym.envs.sb3_adapter.EventTriggeredSB3VecEnv` built for
    its current episode's scenario (mismatched models are kept per slot and reused); at an
    episode's end the slot draws the next scenario (:class:`ScenarioSampler`) from its own stream
    and continues in an env built for it.  The last observation of the ended episode is in
    ``infos[i]["terminal_observation"]`` and its scenario in ``infos[i]["scenario"]`` (the named
    scenario) and ``infos[i]["scenario_fraction"]``.  :attr:`draws` holds the recent draws.

    :param plant: the plant.
    :param n_envs: number of slots.
    :param names: named scenarios to draw from (:func:`check_training_scenarios`).
    :param seed: seed of the slots' streams (``seed(s)`` restarts them with ``s`` at the next reset).
    :param scale: the largest magnitude as a multiple of the named one.
    :param history: how many recent draws :attr:`draws` keeps.
    :param env_settings: :class:`~etc_gym.envs.config.EnvConfig` settings of every episode.
    """

    def __init__(
        self,
        plant: Plant,
        n_envs: int,
        names: Sequence[str],
        seed: int | None = 0,
        scale: float = 1.0,
        history: int = 10_000,
        **env_settings: Any,
    ) -> None:
        positive_integer(n_envs, "n_envs")
        if "scenario" in env_settings or set(env_settings) & set(Scenario.__dataclass_fields__):
            raise InvalidInputError("a scenario mixture draws the scenarios itself: give no scenario settings")
        self.plant = plant
        self.sampler = ScenarioSampler(plant, names, env_settings, scale)
        self.env_settings = dict(env_settings)
        self.draws: deque[EpisodeDraw] = deque(maxlen=history)
        probe = make_sb3_vec_env(plant, 1, **env_settings)
        self.render_mode = None
        super().__init__(n_envs, probe.observation_space, probe.action_space)
        probe.close()
        self._seed = seed
        self._streams = self._make_streams(seed)
        self._envs: list[EventTriggeredSB3VecEnv | None] = [None] * n_envs
        self._current: list[EpisodeDraw | None] = [None] * n_envs
        self._kept: list[dict[str, EventTriggeredSB3VecEnv]] = [{} for _ in range(n_envs)]
        self._actions: np.ndarray | None = None

    def _make_streams(self, seed: int | None) -> list[np.random.Generator]:
        entropy = seed if seed is not None else np.random.SeedSequence().entropy
        return [
            np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=(SCENARIO_STREAM, i)))
            for i in range(self.num_envs)
        ]

    def _start_episode(self, i: int) -> np.ndarray:
        """Draw slot ``i``'s next scenario, reset an env built for it, return its first observation."""
        rng = self._streams[i]
        name, fraction, scenario, substeps = self.sampler.draw(rng)
        env_seed = int(rng.integers(2**31 - 1))
        draw = EpisodeDraw(i, name, fraction, scenario, substeps, env_seed)
        old = self._envs[i]
        if old is not None and old not in self._kept[i].values():
            old.close()
        if scenario.mismatched:  # a model of its own: build once per slot and level
            key = repr(sorted(scenario.mismatch.items()))
            if key not in self._kept[i]:
                self._kept[i][key] = self._build(scenario, substeps)
            env = self._kept[i][key]
        else:
            env = self._build(scenario, substeps)
        env.seed(env_seed)
        obs = env.reset()
        self._envs[i] = env
        self._current[i] = draw
        self.draws.append(draw)
        return np.asarray(obs)[0]

    def _build(self, scenario: Scenario, substeps: int) -> EventTriggeredSB3VecEnv:
        settings = dict(self.env_settings)
        if substeps != self.sampler.substeps:
            settings["substeps"] = substeps
        return make_sb3_vec_env(self.plant, 1, scenario=scenario, **settings)

    # -- VecEnv API ----------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Restart the slots' streams from ``seed`` at the next ``reset()``."""
        self._seed = seed
        self._streams = self._make_streams(seed)
        return [seed for _ in range(self.num_envs)]

    def reset(self) -> VecEnvObs:
        obs = np.stack([self._start_episode(i) for i in range(self.num_envs)])
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        actions, self._actions = self._actions, None
        observations, rewards, dones, infos = [], np.empty(self.num_envs, np.float32), np.zeros(self.num_envs, bool), []
        for i, env in enumerate(self._envs):
            assert env is not None, "call reset() before step()"
            obs, reward, done, info = env.step(actions[i : i + 1])
            rewards[i], dones[i] = reward[0], done[0]
            item = info[0]
            if done[0]:
                current = self._current[i]
                assert current is not None
                item["scenario"], item["scenario_fraction"] = current.name, current.fraction
                observations.append(self._start_episode(i))
            else:
                observations.append(np.asarray(obs)[0])
            infos.append(item)
        return np.stack(observations), rewards, dones, infos

    def close(self) -> None:
        for i, env in enumerate(self._envs):
            if env is not None and env not in self._kept[i].values():
                env.close()
        for kept in self._kept:
            for env in kept.values():
                env.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":  # asked by VecEnv.__init__, before any slot has an env
            return [None for _ in self._get_indices(indices)]
        return [getattr(self._envs[i], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for i in self._get_indices(indices):
            setattr(self._envs[i], attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any):
        return [getattr(self._envs[i], method_name)(*method_args, **method_kwargs) for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]
