"""Stable-Baselines3 objects to JSON and arrays and back: spaces, policy settings, schedules,
weights, the inference PPO.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from etc_gym.agents.serialization.errors import SafeArchiveError, SchemaError
from etc_gym.agents.serialization.safe_zip import short_names
from etc_gym.agents.serialization.schema import (
    checked_array,
    json_type_name,
    read_betas,
    read_bool,
    read_float,
    read_int,
    read_int_list,
    read_object,
    read_str,
    required_key,
)

__all__ = [
    "ACTIVATIONS",
    "OPTIMIZERS",
    "MAX_WEIGHT_MAGNITUDE",
    "MAX_ROLLOUT_BYTES",
    "MAX_EPOCHS",
    "spaces_to_json",
    "spaces_from_json",
    "policy_to_json",
    "policy_kwargs_from_json",
    "schedule_to_json",
    "schedule_from_json",
    "state_dict_to_arrays",
    "policy_shapes",
    "policy_parameter_count",
    "rollout_buffer_bytes",
    "check_network_size",
    "load_weights",
    "policy_of",
    "build_policy",
    "normalization_from_vec_normalize",
    "sb3_version",
    "inference_ppo",
    "ppo_load_trusted",
]

ACTIVATIONS: dict[str, type[torch.nn.Module]] = {
    cls.__name__: cls
    for cls in (
        torch.nn.Tanh,
        torch.nn.ReLU,
        torch.nn.ELU,
        torch.nn.LeakyReLU,
        torch.nn.GELU,
        torch.nn.SiLU,
        torch.nn.Sigmoid,
        torch.nn.Softplus,
        torch.nn.Mish,
        torch.nn.Identity,
        torch.nn.SELU,
    )
}
"""The activations a stored policy may name (torch classes by name)."""
OPTIMIZERS: dict[str, type[torch.optim.Optimizer]] = {"Adam": torch.optim.Adam}
"""The optimizers a stored policy may name."""


def _enc_bound(x: float) -> float | str:
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _dec_bound(x: Any, where: str) -> float:
    if x in ("inf", "-inf"):
        return float(x)
    return read_float(x, where)


def spaces_to_json(observation_space: Any, action_space: Any) -> dict:
    """A 1-D ``Box`` observation space and a ``Discrete(n)`` action space as JSON settings.

    :raises SchemaError: other spaces.
    """
    from gymnasium import spaces

    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise SchemaError(f"only a 1-D Box observation space can be stored, got {observation_space}")
    if not isinstance(action_space, spaces.Discrete) or int(action_space.start) != 0:
        raise SchemaError(f"only a Discrete(n) action space starting at 0 can be stored, got {action_space}")
    return {
        "observation_dim": int(observation_space.shape[0]),
        "observation_space": {
            "type": "Box",
            "dtype": str(observation_space.dtype),
            "low": [_enc_bound(float(v)) for v in observation_space.low],
            "high": [_enc_bound(float(v)) for v in observation_space.high],
        },
        "action_n": int(action_space.n),
    }


def spaces_from_json(obj: dict, where: str) -> tuple[Any, Any]:
    """The observation and action spaces of :func:`spaces_to_json`'s settings, each value checked.

    :raises SchemaError: naming the field.
    """
    from gymnasium import spaces

    d = read_int(required_key(obj, "observation_dim", where), f"{where} 'observation_dim'", 1)
    box = read_object(required_key(obj, "observation_space", where), f"{where} 'observation_space'")
    w = f"{where} 'observation_space'"
    read_str(required_key(box, "type", w), f"{w} 'type'", ("Box",))
    dtype = read_str(required_key(box, "dtype", w), f"{w} 'dtype'", ("float32", "float64"))
    bounds = {}
    for k in ("low", "high"):
        values = required_key(box, k, w)
        if not isinstance(values, list) or len(values) != d:
            raise SchemaError(
                f"{w} '{k}' must be a list of {d} numbers (or 'inf'/'-inf'), got {json_type_name(values)}"
            )
        bounds[k] = np.array([_dec_bound(v, f"{w} '{k}'[{i}]") for i, v in enumerate(values)], dtype=dtype)
    if np.any(bounds["low"] > bounds["high"]):
        raise SchemaError(f"{w}: 'low' exceeds 'high'")
    n = read_int(required_key(obj, "action_n", where), f"{where} 'action_n'", 2)
    box_space: Any = spaces.Box(bounds["low"], bounds["high"], shape=(d,), dtype=dtype)  # type: ignore[call-overload]
    return box_space, spaces.Discrete(n)


def policy_to_json(policy: Any) -> dict:
    """The settings of SB3's ``ActorCriticPolicy`` (net_arch, activation, optimizer, ...) as JSON.

    :raises SchemaError: a policy that cannot be rebuilt from settings alone (another class,
        activation, optimizer or features extractor, gSDE).
    """
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor

    if type(policy) is not ActorCriticPolicy:
        raise SchemaError(f"only SB3's ActorCriticPolicy ('MlpPolicy') can be stored, got {type(policy).__name__}")
    act = policy.activation_fn
    name = getattr(act, "__name__", "")
    if ACTIVATIONS.get(name) is not act:
        raise SchemaError(f"activation {act!r} cannot be stored; allowed: {sorted(ACTIVATIONS)}")
    opt_name = next((k for k, v in OPTIMIZERS.items() if v is policy.optimizer_class), None)
    if opt_name is None:
        raise SchemaError(f"optimizer {policy.optimizer_class!r} cannot be stored; allowed: {sorted(OPTIMIZERS)}")
    if policy.features_extractor_class is not FlattenExtractor or policy.features_extractor_kwargs:
        raise SchemaError("only the default FlattenExtractor without kwargs can be stored")
    if policy.use_sde or policy.squash_output:
        raise SchemaError("gSDE / squashed outputs are not supported")
    net_arch = policy.net_arch
    if isinstance(net_arch, dict):
        net_arch = {"pi": [int(v) for v in net_arch.get("pi", [])], "vf": [int(v) for v in net_arch.get("vf", [])]}
    else:
        net_arch = [int(v) for v in net_arch]
    opt_kwargs = dict(policy.optimizer_kwargs)
    for k, v in opt_kwargs.items():
        if isinstance(v, tuple):
            opt_kwargs[k] = list(v)
    return {
        "class": "ActorCriticPolicy",
        "net_arch": net_arch,
        "activation_fn": name,
        "ortho_init": bool(policy.ortho_init),
        "log_std_init": float(policy.log_std_init),
        "share_features_extractor": bool(policy.share_features_extractor),
        "normalize_images": bool(policy.normalize_images),
        "optimizer_class": opt_name,
        "optimizer_kwargs": opt_kwargs,
    }


def policy_kwargs_from_json(obj: Any, where: str) -> dict:
    """The ``ActorCriticPolicy`` keyword arguments of :func:`policy_to_json`'s settings, each checked.

    :raises SchemaError: naming the field.
    """
    obj = read_object(obj, where)
    read_str(required_key(obj, "class", where), f"{where} 'class'", ("ActorCriticPolicy",))
    arch = required_key(obj, "net_arch", where)
    if isinstance(arch, dict):
        extra = set(arch) - {"pi", "vf"}
        if extra:
            raise SchemaError(f"{where} 'net_arch' object has unknown keys {sorted(extra)}; allowed: ['pi', 'vf']")
        arch = {k: read_int_list(arch.get(k, []), f"{where} 'net_arch'.{k}") for k in ("pi", "vf")}
    else:
        arch = read_int_list(arch, f"{where} 'net_arch'")
    opt_kwargs = read_object(required_key(obj, "optimizer_kwargs", where), f"{where} 'optimizer_kwargs'")
    clean: dict[str, Any] = {}
    for k, v in opt_kwargs.items():
        w = f"{where} 'optimizer_kwargs'.{k}"
        if k == "betas":
            clean[k] = read_betas(v, w)
        elif k in ("amsgrad", "maximize", "foreach", "capturable", "differentiable", "fused"):
            clean[k] = None if v is None and k in ("foreach", "fused") else read_bool(v, w)
        elif k in ("eps", "weight_decay"):
            clean[k] = read_float(v, w, nonneg=True)
        else:
            raise SchemaError(
                f"{w}: not an Adam option of a policy (the learning rate is the schedule's); allowed: betas, eps, "
                "weight_decay, amsgrad, maximize, foreach, capturable, differentiable, fused"
            )
    return {
        "net_arch": arch,
        "activation_fn": ACTIVATIONS[
            read_str(required_key(obj, "activation_fn", where), f"{where} 'activation_fn'", tuple(ACTIVATIONS))
        ],
        "ortho_init": read_bool(required_key(obj, "ortho_init", where), f"{where} 'ortho_init'"),
        "log_std_init": read_float(required_key(obj, "log_std_init", where), f"{where} 'log_std_init'"),
        "share_features_extractor": read_bool(
            required_key(obj, "share_features_extractor", where), f"{where} 'share_features_extractor'"
        ),
        "normalize_images": read_bool(required_key(obj, "normalize_images", where), f"{where} 'normalize_images'"),
        "optimizer_class": OPTIMIZERS[
            read_str(required_key(obj, "optimizer_class", where), f"{where} 'optimizer_class'", tuple(OPTIMIZERS))
        ],
        "optimizer_kwargs": clean,
    }


def schedule_to_json(value: Any, name: str) -> dict | None:
    """A PPO schedule (a float, ``ConstantSchedule`` or ``LinearSchedule``) as JSON (None stays None).

    :raises SchemaError: any other schedule (it would need pickle).
    """
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    if value is None:
        return None
    if isinstance(value, FloatSchedule):
        value = value.value_schedule
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return {"type": "constant", "value": float(value)}
    if isinstance(value, ConstantSchedule):
        return {"type": "constant", "value": float(value.val)}
    if isinstance(value, LinearSchedule):
        return {
            "type": "linear",
            "start": float(value.start),
            "end": float(value.end),
            "end_fraction": float(value.end_fraction),
        }
    raise SchemaError(
        f"{name} schedule {value!r} cannot be stored without pickle; use a float, ConstantSchedule or LinearSchedule"
    )


def schedule_from_json(obj: Any, where: str, optional: bool = False) -> Any:
    """The schedule of :func:`schedule_to_json`'s settings (None where ``optional``).

    :raises SchemaError: naming the field.
    """
    from stable_baselines3.common.utils import LinearSchedule

    if obj is None and optional:
        return None
    obj = read_object(obj, where)
    kind = read_str(required_key(obj, "type", where), f"{where} 'type'", ("constant", "linear"))
    if kind == "constant":
        return read_float(required_key(obj, "value", where), f"{where} 'value'")
    return LinearSchedule(
        read_float(required_key(obj, "start", where), f"{where} 'start'"),
        read_float(required_key(obj, "end", where), f"{where} 'end'"),
        read_float(required_key(obj, "end_fraction", where), f"{where} 'end_fraction'", positive=True),
    )


def state_dict_to_arrays(state_dict: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """A torch ``state_dict`` as numpy arrays (copies, on the CPU)."""
    return {k: v.detach().cpu().numpy().copy() for k, v in state_dict.items()}


MAX_WEIGHT_MAGNITUDE = 1e6
"""Largest weight magnitude accepted in a policy (trained networks stay far below; larger ones
overflow float32 in the first layers, so the trigger would fail on first use)."""
MAX_ROLLOUT_BYTES = 2 * 1024**3
"""Largest PPO rollout buffer a checkpoint or a run may ask for (``n_steps x n_envs`` transitions)."""
MAX_EPOCHS = 1000
"""Most PPO epochs per rollout a checkpoint may ask for."""


def policy_shapes(
    observation_dim: int, action_n: int, net_arch: list[int] | dict[str, list[int]]
) -> dict[str, tuple[int, ...]]:
    """The ``state_dict`` shapes of SB3's ``ActorCriticPolicy`` for a flat observation of
    ``observation_dim`` entries, ``Discrete(action_n)`` and ``net_arch`` (from the sizes alone,
    before anything is allocated): the two MLPs of ``mlp_extractor`` (a linear layer at every
    other index, activations between), ``action_net`` and ``value_net``."""
    shapes: dict[str, tuple[int, ...]] = {}
    outputs = {}
    for net, key in (("policy_net", "pi"), ("value_net", "vf")):
        widths = list(net_arch[key] if isinstance(net_arch, dict) else net_arch)
        inputs = observation_dim
        for i, width in enumerate(widths):
            shapes[f"mlp_extractor.{net}.{2 * i}.weight"] = (width, inputs)
            shapes[f"mlp_extractor.{net}.{2 * i}.bias"] = (width,)
            inputs = width
        outputs[key] = inputs
    shapes.update(
        {
            "action_net.weight": (action_n, outputs["pi"]),
            "action_net.bias": (action_n,),
            "value_net.weight": (1, outputs["vf"]),
            "value_net.bias": (1,),
        }
    )
    return shapes


def policy_parameter_count(observation_dim: int, action_n: int, net_arch: list[int] | dict[str, list[int]]) -> int:
    """Parameters of that policy (:func:`policy_shapes`)."""
    return sum(math.prod(shape) for shape in policy_shapes(observation_dim, action_n, net_arch).values())


def rollout_buffer_bytes(n_steps: int, n_envs: int, observation_dim: int) -> int:
    """Bytes of SB3's rollout buffer: ``n_steps x n_envs`` transitions of a float32 observation and 8 float32s."""
    return n_steps * n_envs * (observation_dim + 8) * 4


def _check_weights(arrays: dict[str, np.ndarray], shapes: dict[str, tuple[int, ...]], where: str) -> None:
    """``arrays`` are exactly the weights of a network of these ``shapes``: the same names, each of its
    shape, float32, finite and of magnitude at most :data:`MAX_WEIGHT_MAGNITUDE`.

    Run on the shapes the settings describe before the network is built, so a small file cannot
    make the loader allocate (and initialise) a huge network: every parameter must be a weight of
    the file, whose size is bounded by ``max_member_bytes``.

    :raises SchemaError: naming the first difference.
    """
    missing = sorted(set(shapes) - set(arrays))
    extra = sorted(set(arrays) - set(shapes))
    if missing or extra:
        raise SchemaError(
            f"{where} does not match the network of the settings: missing {short_names(missing)}, unexpected {short_names(extra)}"
        )
    for key, shape in shapes.items():
        arr = checked_array(arrays, key, where, shape, np.float32)
        if arr.size and float(np.abs(arr).max()) > MAX_WEIGHT_MAGNITUDE:
            raise SchemaError(
                f"{where} array {key!r} has weights of magnitude {float(np.abs(arr).max()):.3g}, more than "
                f"{MAX_WEIGHT_MAGNITUDE:g} (no trained network has them; they overflow on first use)"
            )


def check_network_size(
    arrays: dict[str, np.ndarray], observation_space: Any, action_space: Any, net_arch: Any, where: str
) -> None:
    """The weights ``arrays`` are exactly those of the network the settings describe (names, shapes,
    float32, finite, bounded magnitude), checked before the network is built.

    :raises SchemaError: naming the first difference.
    """
    _check_weights(arrays, policy_shapes(int(observation_space.shape[0]), int(action_space.n), net_arch), where)


def load_weights(policy: Any, arrays: dict[str, np.ndarray], where: str) -> None:
    """Load the checked weights ``arrays`` into ``policy`` (strict: every parameter from the file).

    :raises SchemaError: a network that is not float32 or weights that do not match it.
    """
    expected = policy.state_dict()
    if any(ref.dtype != torch.float32 for ref in expected.values()):
        raise SchemaError(f"{where}: only float32 networks can be loaded")
    _check_weights(arrays, {key: tuple(ref.shape) for key, ref in expected.items()}, where)
    policy.load_state_dict({key: torch.from_numpy(arrays[key].copy()) for key in expected}, strict=True)


def policy_of(model: Any) -> Any:
    """The policy of an SB3 model (``model.policy``), or ``model`` itself if it is one."""
    return getattr(model, "policy", model)


def _lr_schedule_stub(_: float) -> float:
    return 0.0


def build_policy(observation_space: Any, action_space: Any, policy_kwargs: dict, lr_schedule: Any = None) -> Any:
    """A new ``ActorCriticPolicy`` of these spaces and settings (a learning-rate stub where ``lr_schedule`` is None)."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    return ActorCriticPolicy(observation_space, action_space, lr_schedule or _lr_schedule_stub, **policy_kwargs)


def normalization_from_vec_normalize(vec_normalize: Any) -> dict | None:
    """The trigger normalization dict (``mean``, ``var``, ``epsilon``, ``clip``) of a VecNormalize, or None."""
    if vec_normalize is None or not getattr(vec_normalize, "norm_obs", False):
        return None
    rms = vec_normalize.obs_rms
    return {"mean": rms.mean, "var": rms.var, "epsilon": vec_normalize.epsilon, "clip": vec_normalize.clip_obs}


def sb3_version() -> str:
    """The installed Stable-Baselines3 version (recorded in every file)."""
    import stable_baselines3

    return stable_baselines3.__version__


def inference_ppo(policy: Any) -> Any:
    """A PPO object without env around a policy (``predict`` works; ``learn`` needs ``set_env``)."""
    from stable_baselines3 import PPO

    model = PPO(policy="MlpPolicy", env=None, device="cpu", _init_setup_model=False)  # type: ignore[arg-type]
    model.observation_space = policy.observation_space
    model.action_space = policy.action_space
    model.n_envs = 1
    model.policy = policy
    model.policy_kwargs = {}
    return model


def ppo_load_trusted(source: Any, env: Any = None, **kwargs: Any) -> Any:
    """``PPO.load`` -- unpickles: call only after the caller opted in with allow_pickle=True."""
    from stable_baselines3 import PPO

    try:
        return PPO.load(source, env=env, device="cpu", **kwargs)
    except Exception as exc:  # SB3 raises many kinds of errors for a damaged archive
        raise SafeArchiveError(f"the SB3 model cannot be loaded ({type(exc).__name__}: {exc})") from exc
