"""The checkpoint file: everything a PPO run needs to continue exactly (hyperparameters, optimizer,
normalization, RNG, the caller's run state).
"""

from __future__ import annotations

import io
import random
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from etc_gym.agents.serialization.errors import SafeArchiveError, SchemaError
from etc_gym.agents.serialization.safe_zip import (
    DEFAULT_MAX_MEMBER_BYTES,
    DEFAULT_MAX_TOTAL_BYTES,
    check_sizes,
    content_pickle_reason,
    existing_file,
    load_npz,
    member_names,
    npz_bytes,
    open_zip,
    pickle_reason,
    read_zip,
    refuse_pickle,
    short_names,
    write_zip_atomically,
)
from etc_gym.agents.serialization.sb3_codec import (
    MAX_EPOCHS,
    MAX_ROLLOUT_BYTES,
    check_network_size,
    load_weights,
    policy_kwargs_from_json,
    policy_to_json,
    ppo_load_trusted,
    rollout_buffer_bytes,
    sb3_version,
    schedule_from_json,
    schedule_to_json,
    spaces_from_json,
    spaces_to_json,
    state_dict_to_arrays,
)
from etc_gym.agents.serialization.schema import (
    FORMAT_VERSION,
    check_header,
    checked_array,
    dump_json,
    json_type_name,
    parse_json,
    read_betas,
    read_bool,
    read_float,
    read_int,
    read_object,
    read_str,
    required_key,
)

CHECKPOINT_FORMAT = "etc-gym-ppo-checkpoint-safe"
CHECKPOINT_MEMBERS = ("checkpoint.json", "policy.npz", "optimizer.npz", "normalization.npz", "resume.npz")


_ALGO_FLOATS = ("gamma", "gae_lambda", "ent_coef", "vf_coef", "max_grad_norm")
_ALGO_INTS = ("n_steps", "batch_size", "n_epochs", "stats_window_size")
_PROGRESS_INTS = ("num_timesteps", "_total_timesteps", "_num_timesteps_at_start", "_n_updates", "_episode_num")
_VECNORM_SETTINGS = ("norm_obs", "norm_reward", "clip_obs", "clip_reward", "gamma", "epsilon")


@dataclass
class CheckpointArchive:
    """A loaded checkpoint: the PPO model bound to ``env``, the caller's run state and the statistics."""

    model: Any
    run_state: dict
    normalization: dict[str, np.ndarray] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    source: str = "safe"


def _optimizer_to_parts(optimizer: torch.optim.Optimizer) -> tuple[list[dict], dict[str, np.ndarray]]:
    sd = optimizer.state_dict()
    groups = []
    for g in sd["param_groups"]:
        group = {}
        for k, v in g.items():
            if isinstance(v, torch.Tensor):
                raise SchemaError(f"optimizer param_group option {k!r} is a tensor; not supported")
            group[k] = list(v) if isinstance(v, tuple) else v
        groups.append(group)
    arrays = {}
    for idx, st in sd["state"].items():
        for name, value in st.items():
            if not isinstance(value, torch.Tensor):
                raise SchemaError(f"optimizer state {idx}.{name} is not a tensor ({type(value).__name__})")
            arrays[f"{int(idx)}.{name}"] = value.detach().cpu().numpy().copy()
    return groups, arrays


def _optimizer_from_parts(
    optimizer: torch.optim.Optimizer, groups: Any, arrays: dict, params: list, where: str
) -> None:
    ref = optimizer.state_dict()["param_groups"]
    if not isinstance(groups, list) or len(groups) != len(ref):
        raise SchemaError(f"{where} 'param_groups' must be a list of {len(ref)} objects, got {json_type_name(groups)}")
    clean_groups = []
    for i, (g, r) in enumerate(zip(groups, ref)):
        w = f"{where} 'param_groups'[{i}]"
        g = read_object(g, w)
        if set(g) != set(r):
            raise SchemaError(f"{w} keys {sorted(g)} differ from Adam's {sorted(r)}")
        out: dict[str, Any] = {}
        for k, rv in r.items():
            v = g[k]
            if k == "params":
                if not isinstance(v, list) or any(isinstance(p, bool) or not isinstance(p, int) for p in v) or v != rv:
                    raise SchemaError(f"{w} 'params' must be the list of parameter indices {rv}, got {v!r}")
                out[k] = list(v)
            elif k == "betas":
                out[k] = read_betas(v, f"{w} 'betas'")
            elif isinstance(rv, bool):
                out[k] = read_bool(v, f"{w} {k!r}")
            elif rv is None:
                if v is not None and not isinstance(v, bool):
                    raise SchemaError(f"{w} {k!r} must be null or a boolean")
                out[k] = v
            elif isinstance(rv, (int, float)):
                out[k] = read_float(v, f"{w} {k!r}", nonneg=True)
            else:
                raise SchemaError(f"{w} {k!r}: unsupported option type {type(rv).__name__}")
        clean_groups.append(out)
    index_to_param = {i: p for i, p in enumerate(params)}
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, arr in arrays.items():
        idx_s, _, name = key.partition(".")
        if (
            not idx_s.isdigit()
            or int(idx_s) not in index_to_param
            or name not in ("step", "exp_avg", "exp_avg_sq", "max_exp_avg_sq")
        ):
            raise SchemaError(
                f"{where} optimizer.npz has unexpected array {key!r} (allowed: '<param index>.step|exp_avg|exp_avg_sq|max_exp_avg_sq')"
            )
        p = index_to_param[int(idx_s)]
        shape = () if name == "step" else tuple(p.shape)
        checked_array(arrays, key, f"{where} optimizer.npz", shape, np.float32)
        state.setdefault(int(idx_s), {})[name] = torch.from_numpy(arr.copy())
    for idx, st in state.items():
        if not {"step", "exp_avg", "exp_avg_sq"} <= set(st):
            raise SchemaError(f"{where} optimizer.npz: parameter {idx} has incomplete Adam state {sorted(st)}")
    optimizer.load_state_dict({"state": state, "param_groups": clean_groups})


def save_checkpoint_archive(path: Path | str, model: Any, vec_normalize: Any, run_state: dict) -> Path:
    """Write a pickle-free training checkpoint atomically; returns the path.

    :param model: the SB3 PPO model (Discrete actions, 1-D Box observations, MlpPolicy, Adam).
    :param vec_normalize: the ``VecNormalize`` of the training env, or None.
    :param run_state: JSON-ready dict of the caller's own state (e.g. ``RunState.to_dict()``).
    """
    from stable_baselines3 import PPO

    if type(model) is not PPO:
        raise SchemaError(f"only a stable_baselines3 PPO model can be checkpointed, got {type(model).__name__}")
    if model.use_sde:
        raise SchemaError("gSDE is not supported")
    if model.rollout_buffer_kwargs or getattr(model.rollout_buffer_class, "__name__", "") != "RolloutBuffer":
        raise SchemaError("only the default RolloutBuffer without kwargs is supported")
    policy = model.policy
    groups, opt_arrays = _optimizer_to_parts(policy.optimizer)
    algorithm: dict[str, Any] = {k: float(getattr(model, k)) for k in _ALGO_FLOATS}
    algorithm.update({k: int(getattr(model, k)) for k in ("n_steps", "batch_size", "n_epochs")})
    algorithm.update(
        stats_window_size=int(model._stats_window_size),
        learning_rate=schedule_to_json(model.learning_rate, "learning_rate"),
        clip_range=schedule_to_json(model.clip_range, "clip_range"),
        clip_range_vf=schedule_to_json(model.clip_range_vf, "clip_range_vf"),
        normalize_advantage=bool(model.normalize_advantage),
        target_kl=None if model.target_kl is None else float(model.target_kl),
        seed=None if model.seed is None else int(model.seed),
    )
    progress: dict[str, Any] = {k: int(getattr(model, k)) for k in _PROGRESS_INTS}
    progress["_current_progress_remaining"] = float(model._current_progress_remaining)
    progress["n_envs"] = int(model.n_envs)

    def episodes(buffer: Any) -> list:
        out: list[Any] = []
        for item in buffer or []:
            if isinstance(item, dict):
                out.append({str(k): float(v) for k, v in item.items() if isinstance(v, (int, float, np.number))})
            else:
                out.append(bool(item) if isinstance(item, (bool, np.bool_)) else float(item))
        return out

    py_state: Any = random.getstate()
    resume: dict[str, np.ndarray] = {"torch_rng": torch.get_rng_state().numpy().copy()}
    np_state: Any = np.random.get_state()
    resume["numpy_rng_key"] = np.asarray(np_state[1], dtype=np.uint32)
    if model._last_obs is not None and isinstance(model._last_obs, np.ndarray):
        resume["last_obs"] = np.asarray(model._last_obs)
        resume["last_episode_starts"] = np.asarray(model._last_episode_starts, dtype=bool)
        if model._last_original_obs is not None:
            resume["last_original_obs"] = np.asarray(model._last_original_obs)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "version": FORMAT_VERSION,
        **spaces_to_json(model.observation_space, model.action_space),
        "policy": policy_to_json(policy),
        "algorithm": algorithm,
        "progress": progress,
        "optimizer": {"class": "Adam", "param_groups": groups},
        "ep_info_buffer": episodes(model.ep_info_buffer),
        "ep_success_buffer": episodes(model.ep_success_buffer),
        "has_ep_buffers": model.ep_info_buffer is not None,
        "rng": {
            "python": [py_state[0], list(py_state[1]), py_state[2]],
            "numpy": {"pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        },
        "vec_normalize": None,
        "sb3_version": sb3_version(),
        "run_state": run_state,
    }
    members = {
        "policy.npz": npz_bytes(state_dict_to_arrays(policy.state_dict())),
        "optimizer.npz": npz_bytes(opt_arrays),
        "resume.npz": npz_bytes(resume),
    }
    if vec_normalize is not None:
        meta["vec_normalize"] = {k: getattr(vec_normalize, k) for k in _VECNORM_SETTINGS}
        meta["vec_normalize"].update(training=bool(vec_normalize.training))
        members["normalization.npz"] = npz_bytes(
            {
                "obs_mean": np.asarray(vec_normalize.obs_rms.mean, dtype=np.float64),
                "obs_var": np.asarray(vec_normalize.obs_rms.var, dtype=np.float64),
                "obs_count": np.asarray(vec_normalize.obs_rms.count, dtype=np.float64),
                "ret_mean": np.asarray(vec_normalize.ret_rms.mean, dtype=np.float64),
                "ret_var": np.asarray(vec_normalize.ret_rms.var, dtype=np.float64),
                "ret_count": np.asarray(vec_normalize.ret_rms.count, dtype=np.float64),
                "returns": np.asarray(vec_normalize.returns, dtype=np.float64),
            }
        )
    members["checkpoint.json"] = dump_json(meta, "checkpoint.json")
    return write_zip_atomically(path, members)


def read_checkpoint_run_state(
    path: Path | str,
    *,
    allow_pickle: bool = False,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
) -> dict:
    """The caller's ``run_state`` of a checkpoint, read from its JSON alone (no model is built).

    The archive is vetted like :func:`load_checkpoint_archive` does (pickle-bearing members refused
    without the opt-in, sizes checked before decompression, header checked), so a caller can check a
    checkpoint before starting any work.  With ``allow_pickle=True`` a legacy checkpoint's
    ``state.json`` is read (still without unpickling anything).
    """
    path = existing_file(path)
    where = str(path)
    names = member_names(path, where)
    reasons = [f"member {n!r} is {r}" for n in names if (r := pickle_reason(n))]
    refuse_pickle(reasons if not allow_pickle else [], where)
    with open_zip(path, where) as archive:
        check_sizes(archive.infolist(), max_member_bytes, max_total_bytes, where)
    if reasons:
        if "state.json" not in names:
            raise SafeArchiveError(f"{where} is not an etc-gym checkpoint (no checkpoint.json or state.json inside)")
        blob = read_zip(path, where, max_member_bytes, max_member_bytes, ["state.json"])["state.json"]
        state = dict(read_object(parse_json(blob, f"{where}:state.json"), f"{where}:state.json"))
        state.pop("format", None)
        return state
    if "checkpoint.json" not in names:
        raise SafeArchiveError(f"{where} is not a safe etc-gym checkpoint: it lacks 'checkpoint.json'")
    blob = read_zip(path, where, max_member_bytes, max_member_bytes, ["checkpoint.json"])["checkpoint.json"]
    refuse_pickle([r] if (r := content_pickle_reason("checkpoint.json", blob)) else [], where)
    w = f"{where}:checkpoint.json"
    meta = check_header(parse_json(blob, w), CHECKPOINT_FORMAT, w)
    return dict(read_object(meta.get("run_state", {}), f"{w} 'run_state'"))


def _restore_running_statistics(venv: Any, stats: dict[str, np.ndarray]) -> None:
    """A VecNormalize's running mean, variance and count of the observations and the returns,
    set from ``stats`` (``obs_mean``, ..., ``ret_count``; copies)."""
    for rms, prefix in ((venv.obs_rms, "obs"), (venv.ret_rms, "ret")):
        rms.mean = stats[f"{prefix}_mean"].copy()
        rms.var = stats[f"{prefix}_var"].copy()
        rms.count = float(stats[f"{prefix}_count"])


def _restore_vec_normalize(venv: Any, settings: dict, stats: dict, d: int, n_envs: int, where: str) -> dict:
    w = f"{where} 'vec_normalize'"
    s = read_object(settings, w)
    for k in ("norm_obs", "norm_reward"):
        read_bool(required_key(s, k, w), f"{w} {k!r}")
    for k in ("clip_obs", "clip_reward", "epsilon"):
        read_float(required_key(s, k, w), f"{w} {k!r}", positive=True)
    read_float(required_key(s, "gamma", w), f"{w} 'gamma'", nonneg=True)
    mismatch = {k: (s[k], getattr(venv, k)) for k in _VECNORM_SETTINGS if float(s[k]) != float(getattr(venv, k))}
    if mismatch:
        raise SchemaError(
            f"{where}: the env's VecNormalize settings differ from the checkpoint's (saved, env): {mismatch}"
        )
    nw = f"{where}:normalization.npz"
    extra = sorted(set(stats) - {"obs_mean", "obs_var", "obs_count", "ret_mean", "ret_var", "ret_count", "returns"})
    if extra:
        raise SchemaError(f"{nw} has unexpected arrays {short_names(extra)}")
    out = {
        "obs_mean": checked_array(stats, "obs_mean", nw, (d,), np.float64),
        "obs_var": checked_array(stats, "obs_var", nw, (d,), np.float64),
        "obs_count": checked_array(stats, "obs_count", nw, (), np.float64),
        "ret_mean": checked_array(stats, "ret_mean", nw, (), np.float64),
        "ret_var": checked_array(stats, "ret_var", nw, (), np.float64),
        "ret_count": checked_array(stats, "ret_count", nw, (), np.float64),
        "returns": checked_array(stats, "returns", nw, stats.get("returns", np.zeros(0)).shape, np.float64),
    }
    if np.any(out["obs_var"] < 0) or out["ret_var"] < 0 or out["obs_count"] <= 0 or out["ret_count"] <= 0:
        raise SchemaError(f"{nw}: variances must be >= 0 and counts > 0")
    _restore_running_statistics(venv, out)
    venv.training = read_bool(s.get("training", True), f"{w} 'training'")
    if out["returns"].shape == (n_envs,):
        venv.returns = out["returns"].copy()
    return out


def load_checkpoint_archive(
    path: Path | str,
    env: Any,
    *,
    force_reset: bool = True,
    restore_rng: bool = False,
    allow_pickle: bool = False,
    tensorboard_log: str | None = None,
    verbose: int = 0,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
) -> CheckpointArchive:
    """Rebuild a PPO model bound to ``env`` from a checkpoint, ready for ``model.learn(..., reset_num_timesteps=False)``.

    Restores weights, Adam state, counters and schedule progress, the episode-info buffers and (into the
    VecNormalize found in ``env``) the normalization statistics.  Like ``PPO.load(path, env)``, the model
    is rebuilt with the saved seed (so the RNGs are re-seeded) and, with ``force_reset=True``, the env is
    reset at the next ``learn``.  ``force_reset=False`` keeps the saved last observation (only meaningful
    when ``env`` is the very env object that was running); ``restore_rng=True`` puts back the torch /
    numpy / random global RNG states of the moment of saving.  With both and the same live env, the
    continued run equals an uninterrupted one.

    :param allow_pickle: also accept a legacy checkpoint (``state.json`` + SB3 ``model.zip``) via ``PPO.load``.
        **Only for files you trust.**
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import check_for_correct_spaces
    from stable_baselines3.common.vec_env import unwrap_vec_normalize

    if env is None:
        raise SafeArchiveError(
            "load_checkpoint_archive needs the training env (use load_trigger_archive for inference)"
        )
    path = existing_file(path)
    where = str(path)
    names = member_names(path, where)
    reasons = [f"member {n!r} is {r}" for n in names if (r := pickle_reason(n))]
    if reasons:
        refuse_pickle(reasons if not allow_pickle else [], where)
        return _load_checkpoint_with_pickle(path, env, names, max_member_bytes, max_total_bytes, tensorboard_log)
    unknown = sorted(set(names) - set(CHECKPOINT_MEMBERS))
    if unknown:
        raise SafeArchiveError(
            f"{where}: unexpected members {short_names(unknown)}; a checkpoint holds only {list(CHECKPOINT_MEMBERS)}"
        )
    for required in ("checkpoint.json", "policy.npz", "optimizer.npz"):
        if required not in names:
            raise SafeArchiveError(f"{where} is not a safe etc-gym checkpoint: it lacks {required!r}")
    members = read_zip(path, where, max_member_bytes, max_total_bytes)
    for name, blob in members.items():
        refuse_pickle([r] if (r := content_pickle_reason(name, blob)) else [], where)
    w = f"{where}:checkpoint.json"
    meta = check_header(parse_json(members["checkpoint.json"], w), CHECKPOINT_FORMAT, w)
    obs_space, act_space = spaces_from_json(meta, w)
    policy_kwargs = policy_kwargs_from_json(required_key(meta, "policy", w), f"{w} 'policy'")
    algo = read_object(required_key(meta, "algorithm", w), f"{w} 'algorithm'")
    aw = f"{w} 'algorithm'"
    kwargs: dict[str, Any] = {
        k: read_float(required_key(algo, k, aw), f"{aw} {k!r}", nonneg=True) for k in _ALGO_FLOATS
    }
    kwargs.update({k: read_int(required_key(algo, k, aw), f"{aw} {k!r}", 1) for k in _ALGO_INTS})
    if kwargs["n_epochs"] > MAX_EPOCHS:
        raise SchemaError(f"{aw} 'n_epochs' is {kwargs['n_epochs']}; at most {MAX_EPOCHS} are allowed")
    if kwargs["stats_window_size"] > 10**6:
        raise SchemaError(f"{aw} 'stats_window_size' is {kwargs['stats_window_size']}; at most 1000000 are allowed")
    kwargs["learning_rate"] = schedule_from_json(required_key(algo, "learning_rate", aw), f"{aw} 'learning_rate'")
    kwargs["clip_range"] = schedule_from_json(required_key(algo, "clip_range", aw), f"{aw} 'clip_range'")
    kwargs["clip_range_vf"] = schedule_from_json(
        required_key(algo, "clip_range_vf", aw), f"{aw} 'clip_range_vf'", optional=True
    )
    kwargs["normalize_advantage"] = read_bool(
        required_key(algo, "normalize_advantage", aw), f"{aw} 'normalize_advantage'"
    )
    target_kl = required_key(algo, "target_kl", aw)
    kwargs["target_kl"] = None if target_kl is None else read_float(target_kl, f"{aw} 'target_kl'", positive=True)
    seed = required_key(algo, "seed", aw)
    seed = None if seed is None else read_int(seed, f"{aw} 'seed'", 0)
    prog = read_object(required_key(meta, "progress", w), f"{w} 'progress'")
    pw = f"{w} 'progress'"
    progress = {k: read_int(required_key(prog, k, pw), f"{pw} {k!r}", 0) for k in _PROGRESS_INTS}
    remaining = read_float(required_key(prog, "_current_progress_remaining", pw), f"{pw} '_current_progress_remaining'")
    opt = read_object(required_key(meta, "optimizer", w), f"{w} 'optimizer'")
    read_str(required_key(opt, "class", f"{w} 'optimizer'"), f"{w} 'optimizer' 'class'", ("Adam",))
    run_state = read_object(meta.get("run_state", {}), f"{w} 'run_state'")
    opt_arrays = load_npz(members["optimizer.npz"], f"{where}:optimizer.npz", max_member_bytes, max_total_bytes)
    weights = load_npz(members["policy.npz"], f"{where}:policy.npz", max_member_bytes, max_total_bytes)
    check_network_size(weights, obs_space, act_space, policy_kwargs["net_arch"], f"{where}:policy.npz")
    buffer_bytes = rollout_buffer_bytes(kwargs["n_steps"], int(env.num_envs), int(obs_space.shape[0]))
    if buffer_bytes > MAX_ROLLOUT_BYTES:
        raise SchemaError(
            f"{aw}: n_steps {kwargs['n_steps']} x {env.num_envs} envs needs a rollout buffer of {buffer_bytes} bytes, "
            f"more than {MAX_ROLLOUT_BYTES}; refused before allocating it"
        )

    # Same construction sequence as PPO.load: __init__ (wraps env), then _setup_model (seeds the RNGs
    # with the saved seed, builds the rollout buffer and the policy), then the state dicts.
    model = PPO(
        "MlpPolicy",
        env,
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
        verbose=verbose,
        tensorboard_log=tensorboard_log,
        _init_setup_model=False,
        **kwargs,
    )
    check_for_correct_spaces(model.env, obs_space, act_space)  # type: ignore[arg-type]
    model.observation_space, model.action_space = obs_space, act_space
    model._setup_model()
    load_weights(model.policy, weights, f"{where}:policy.npz")
    _optimizer_from_parts(
        model.policy.optimizer,
        required_key(opt, "param_groups", f"{w} 'optimizer'"),
        opt_arrays,
        list(model.policy.parameters()),
        f"{w} 'optimizer'",
    )
    for k, v in progress.items():
        setattr(model, k, v)
    model._current_progress_remaining = remaining
    if read_bool(meta.get("has_ep_buffers", False), f"{w} 'has_ep_buffers'"):
        model.ep_info_buffer = deque(
            _episode_list(meta.get("ep_info_buffer", []), f"{w} 'ep_info_buffer'"), maxlen=kwargs["stats_window_size"]
        )
        model.ep_success_buffer = deque(
            _episode_list(meta.get("ep_success_buffer", []), f"{w} 'ep_success_buffer'"),
            maxlen=kwargs["stats_window_size"],
        )

    vecnorm = unwrap_vec_normalize(model.env)  # type: ignore[arg-type]
    saved_vn = meta.get("vec_normalize")
    normalization: dict[str, np.ndarray] = {}
    if (saved_vn is None) != ("normalization.npz" not in members):
        raise SchemaError(f"{w}: 'vec_normalize' settings and normalization.npz must come together")
    if saved_vn is not None:
        if vecnorm is None:
            raise SafeArchiveError(
                f"{where} was trained with VecNormalize but env has none: wrap it in VecNormalize to resume"
            )
        stats = load_npz(members["normalization.npz"], f"{where}:normalization.npz", max_member_bytes, max_total_bytes)
        normalization = _restore_vec_normalize(vecnorm, saved_vn, stats, obs_space.shape[0], model.n_envs, where)
    elif vecnorm is not None:
        raise SafeArchiveError(f"{where} has no normalization statistics but env has a VecNormalize wrapper")

    if "resume.npz" in members and (restore_rng or not force_reset):
        resume = load_npz(members["resume.npz"], f"{where}:resume.npz", max_member_bytes, max_total_bytes)
        rw = f"{where}:resume.npz"
        if not force_reset and "last_obs" in resume:
            shape = (model.n_envs, obs_space.shape[0])
            obs_dtype = resume["last_obs"].dtype
            if obs_dtype.kind != "f":
                raise SchemaError(f"{rw} array 'last_obs' has dtype {obs_dtype}; expected float32 or float64")
            model._last_obs = checked_array(resume, "last_obs", rw, shape, obs_dtype).copy()
            model._last_episode_starts = checked_array(
                resume, "last_episode_starts", rw, (model.n_envs,), np.bool_
            ).copy()
            if "last_original_obs" in resume:
                model._last_original_obs = checked_array(
                    resume, "last_original_obs", rw, shape, resume["last_original_obs"].dtype
                ).copy()
        if restore_rng:
            _restore_rng(meta, resume, w, rw)
    return CheckpointArchive(model, dict(run_state), normalization, meta, "safe")


def _episode_list(items: Any, where: str) -> list:
    if not isinstance(items, list):
        raise SchemaError(f"{where} must be a list, got {json_type_name(items)}")
    out: list[Any] = []
    for i, item in enumerate(items):
        if isinstance(item, dict):
            out.append({k: read_float(v, f"{where}[{i}].{k}") for k, v in item.items()})
        elif isinstance(item, bool):
            out.append(item)
        else:
            out.append(read_float(item, f"{where}[{i}]"))
    return out


def _restore_rng(meta: dict, resume: dict, w: str, rw: str) -> None:
    rng = read_object(required_key(meta, "rng", w), f"{w} 'rng'")
    py = required_key(rng, "python", f"{w} 'rng'")
    if not (isinstance(py, list) and len(py) == 3 and isinstance(py[1], list) and len(py[1]) == 625):
        raise SchemaError(f"{w} 'rng'.python must be [version, list of 625 integers, gauss_next]")
    version = read_int(py[0], f"{w} 'rng'.python[0]")
    internal = tuple(read_int(v, f"{w} 'rng'.python[1]", 0) for v in py[1])
    gauss = None if py[2] is None else read_float(py[2], f"{w} 'rng'.python[2]")
    npm = read_object(required_key(rng, "numpy", f"{w} 'rng'"), f"{w} 'rng'.numpy")
    key = checked_array(resume, "numpy_rng_key", rw, (624,), np.uint32)
    torch_state = checked_array(
        resume, "torch_rng", rw, resume["torch_rng"].shape if "torch_rng" in resume else (0,), np.uint8
    )
    np_state = (
        "MT19937",
        key.copy(),
        read_int(required_key(npm, "pos", f"{w} 'rng'.numpy"), f"{w} 'rng'.numpy.pos", 0),
        read_int(required_key(npm, "has_gauss", f"{w} 'rng'.numpy"), f"{w} 'rng'.numpy.has_gauss", 0),
        read_float(required_key(npm, "cached_gaussian", f"{w} 'rng'.numpy"), f"{w} 'rng'.numpy.cached_gaussian"),
    )
    try:
        torch.set_rng_state(torch.from_numpy(torch_state.copy()))
        np.random.set_state(np_state)
        random.setstate((version, internal, gauss))
    except (RuntimeError, ValueError, TypeError) as exc:
        raise SchemaError(f"{rw}: invalid RNG state ({exc})") from exc


def _load_checkpoint_with_pickle(
    path: Path, env: Any, names: list[str], max_member: int, max_total: int, tensorboard_log: Any
) -> CheckpointArchive:
    """Legacy checkpoint (``state.json`` + ``model.zip`` + ``normalization.npz``) via PPO.load: trusted files only."""
    from stable_baselines3.common.vec_env import unwrap_vec_normalize

    where = str(path)
    check_sizes(open_zip(path, where).infolist(), max_member, max_total, where)
    if "data" in names and "policy.pth" in names:
        model = ppo_load_trusted(path, env, tensorboard_log=tensorboard_log)
        return CheckpointArchive(model, {}, {}, {}, "sb3-pickle")
    members = read_zip(path, where, max_member, max_total)
    if "model.zip" not in members:
        raise SafeArchiveError(f"{where}: legacy checkpoint lacks 'model.zip'")
    state = read_object(parse_json(members.get("state.json", b"{}"), f"{where}:state.json"), f"{where}:state.json")
    model = ppo_load_trusted(io.BytesIO(members["model.zip"]), env, tensorboard_log=tensorboard_log)
    normalization: dict[str, np.ndarray] = {}
    if "normalization.npz" in members:
        normalization = load_npz(members["normalization.npz"], f"{where}:normalization.npz", max_member, max_total)
        vn: Any = unwrap_vec_normalize(model.env) if model.env is not None else None
        if vn is not None:
            _restore_running_statistics(vn, normalization)
    state.pop("format", None)
    return CheckpointArchive(model, state, normalization, {}, "legacy-pickle")
