"""Stable-Baselines3 ``VecEnv`` over the natively batched environment.

SB3 cannot consume a Gymnasium ``VectorEnv``; this adapter wraps
:class:`~etc_gym.envs.vector_env.EventTriggeredVectorEnv` in ``SAME_STEP`` autoreset mode (the
convention SB3 expects) so PPO trains on the batched env directly::

    from stable_baselines3 import PPO
    from etc_gym.envs.sb3_adapter import make_sb3_vec_env

    venv = make_sb3_vec_env("example1", num_envs=64, seed=0)
    PPO("MlpPolicy", venv, n_steps=128).learn(100_000)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from etc_gym.envs.registration import ENTRY_POINT, EVENTS_ENTRY_POINT
from etc_gym.envs.vector_env import EventTriggeredVectorEnv
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant

__all__ = ["EventTriggeredSB3VecEnv", "SharedBatchVecEnv", "make_sb3_vec_env"]


class SharedBatchVecEnv(VecEnv):
    """The parts of SB3's ``VecEnv`` that one batched env ``self.venv`` serves for every sub-env
    (attributes and methods are the batched env's, shared; no per-env wrappers, no images)."""

    venv: Any

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the (shared) batched env, once per selected sub-env."""
        return [getattr(self.venv, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the batched env (shared by every sub-env)."""
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any):
        """Call a method of the batched env once per selected sub-env."""
        method = getattr(self.venv, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """No sub-env is wrapped (there are no per-env gymnasium wrappers)."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]


class EventTriggeredSB3VecEnv(SharedBatchVecEnv):
    """An SB3 ``VecEnv`` whose ``num_envs`` episodes advance in one batched step.

    Behaves as SB3's ``DummyVecEnv`` of single :class:`~etc_gym.envs.etc_env.EventTriggeredEnv`
    envs: float32 observations ``(num_envs, 2 n + 4)``, float32 rewards, ``dones = terminated or
    truncated``, automatic reset with the last observation of an ended episode in
    ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` (truncated and
    not terminated) in every info; ``seed(s)`` seeds sub-env ``i`` with ``s + i`` at the next
    ``reset()``.  Building a dict of every info key for every sub-env would cost more than the
    step itself, so the per-env ``infos`` carry only the keys listed in ``info_keys``; the whole
    batched info of the last step (Gymnasium's dict of arrays) is in :attr:`last_info`.

    :param venv: the vector env; it must use ``AutoresetMode.SAME_STEP``.
    :param info_keys: keys of the env's step info copied (as Python scalars) into each sub-env's
        info dict, e.g. ``("updated", "stability_violation")``; ``"inter_event_time"`` appears only
        where an update ended an interval, as in the single env.
    :raises ValueError: for a vector env in another autoreset mode or an unknown info key.
    """

    def __init__(self, venv: EventTriggeredVectorEnv, info_keys: Sequence[str] = ()) -> None:
        if not isinstance(venv, EventTriggeredVectorEnv):
            raise InvalidInputError(f"venv must be an EventTriggeredVectorEnv, got {type(venv).__name__}")
        if venv.autoreset_mode is not AutoresetMode.SAME_STEP:
            raise InvalidInputError(
                f"the SB3 adapter needs autoreset_mode=AutoresetMode.SAME_STEP, got {venv.autoreset_mode}; "
                "use make_sb3_vec_env(...) to build one"
            )
        known = {
            "updated",
            "time",
            "inter_event_time",
            "error_norm",
            "error_v_norm",
            "threshold",
            "lyapunov_before",
            "lyapunov_after",
            "stability_violation",
            "failed",
            "non_finite",
            "state_cost",
        }
        unknown = set(info_keys) - known
        if unknown:
            raise InvalidInputError(f"unknown info key(s) {sorted(unknown)}; allowed: {sorted(known)}")
        self.venv = venv
        self.info_keys = tuple(info_keys)
        self.render_mode = None
        self.last_info: dict[str, Any] = {}
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    # -- VecEnv API ----------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        options = self._options[0] if self._options and self._options[0] else None
        if any(o != self._options[0] for o in self._options):
            raise InvalidInputError("the batched env takes one options dict for every sub-env; got different ones")
        obs, info = self.venv.reset(seed=seeds, options=options)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = _per_env_reset_infos(info, self.num_envs)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        self.last_info = info
        dones = terminated | truncated
        time_limit = (truncated & ~terminated).tolist()
        infos: list[dict[str, Any]] = [{"TimeLimit.truncated": t} for t in time_limit]
        for key in self.info_keys:
            if key in info:
                mask = info["_" + key]
                values = info[key].tolist()
                for i in np.flatnonzero(mask).tolist():
                    infos[i][key] = values[i]
        if dones.any():
            final_obs = info["final_obs"]
            final_info = info["final_info"]
            reset_infos = _per_env_reset_infos(info, self.num_envs)
            for i in np.flatnonzero(dones).tolist():
                infos[i]["terminal_observation"] = final_obs[i]
                for key in self.info_keys:
                    if key in final_info and final_info["_" + key][i]:
                        infos[i][key] = final_info[key][i].item()
                self.reset_infos[i] = reset_infos[i]
        return obs, reward.astype(np.float32), dones, infos


def _per_env_reset_infos(info: dict[str, Any], num_envs: int) -> list[dict[str, Any]]:
    """The single env's reset info of each sub-env that was reset (empty dicts elsewhere)."""
    out: list[dict[str, Any]] = [{} for _ in range(num_envs)]
    if "_lyapunov" not in info:
        return out
    for i in np.flatnonzero(info["_lyapunov"]).tolist():
        out[i] = {
            "time": 0.0,
            "lyapunov": float(info["lyapunov"][i]),
            "initial_state": info["initial_state"][i].copy(),
        }
    return out


def make_sb3_vec_env(
    plant: str | Plant = "example1",
    num_envs: int = 8,
    seed: int | None = None,
    info_keys: Sequence[str] = (),
    max_episode_steps: int | None = None,
    **env_kwargs: Any,
) -> EventTriggeredSB3VecEnv:
    """An SB3 ``VecEnv`` of ``num_envs`` batched episodes of one plant.

    :param plant: a :class:`~etc_gym.plants.numeric.Plant`, a plant name, or a registered
        Gymnasium id of etc-gym (``"etc_gym:etc_gym/CenterManifoldExample1-v0"``, the form that
        works in every process, or the plain id; the id's own kwargs apply, ``env_kwargs``
        override them).
    :param num_envs: number of parallel episodes.
    :param seed: if given, sub-env ``i`` is seeded with ``seed + i`` at the first ``reset()``.
    :param info_keys: step-info keys copied into every sub-env's info dict (see
        :class:`EventTriggeredSB3VecEnv`).
    :param max_episode_steps: optional step limit on top of the horizon.
    :param env_kwargs: :class:`~etc_gym.envs.config.EnvConfig` settings (``dt``, ``update_cost``, ...).
    :raises ValueError: for an unknown plant or id, an event-level id (``...-Events-v0``: the
        message names :func:`etc_gym.agents.make_event_training_env`, its batched builder), or bad
        settings.
    """
    if isinstance(plant, str):
        env_id = plant.split(":", 1)[1] if plant.startswith("etc_gym:") else plant
        if env_id in gym.registry and gym.registry[env_id].entry_point == EVENTS_ENTRY_POINT:
            raise InvalidInputError(
                f"{plant!r} is an event-level id (one decision per update); make_sb3_vec_env builds per-check "
                "envs: use etc_gym.agents.make_event_training_env(plant, n_envs, seed) for a batched SB3 VecEnv "
                f"of it, or stable_baselines3's make_vec_env({plant!r}, n_envs)"
            )
        if env_id in gym.registry and gym.registry[env_id].entry_point == ENTRY_POINT:
            id_kwargs = dict(gym.registry[env_id].kwargs)
            plant = id_kwargs.pop("plant")
            env_kwargs = {**id_kwargs, **env_kwargs}
    venv = EventTriggeredVectorEnv(
        plant,
        num_envs=num_envs,
        max_episode_steps=max_episode_steps,
        autoreset_mode=AutoresetMode.SAME_STEP,
        **env_kwargs,
    )
    vec = EventTriggeredSB3VecEnv(venv, info_keys=info_keys)
    if seed is not None:
        vec.seed(seed)
    return vec
