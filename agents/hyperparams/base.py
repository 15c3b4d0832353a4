"""The settings of one PPO trigger training run, as a plain frozen dataclass.

Each built-in plant's module (:mod:`etc_gym.plants.builtin`) gives its settings as plain
keywords of this class (``ppo`` and ``ppo_events`` of its ``PLANT``), with a comment beside every
choice that says why.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from etc_gym.agents.scenario_mixture import check_scenario_scale, check_training_scenarios
from etc_gym.checks import integer, non_negative_number, positive_number, real_number, short_repr
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.rollouts import check_rho
from etc_gym.errors import InvalidInputError

__all__ = ["DECISION_LEVELS", "PPOHyperparams", "MAX_LAYERS", "MAX_LAYER_WIDTH"]

DECISION_LEVELS = ("check", "event")
"""When a learned trigger decides: at every check instant, or once per update (how long to hold)."""


@dataclass(frozen=True)
class PPOHyperparams:
    """Everything that configures PPO training of a trigger for one plant.

    :param plant: plant name.
    :param total_timesteps: default training budget (environment steps summed over all envs).
    :param update_cost: reward cost of one control update (``EnvConfig.update_cost``).
    :param train_env: further :class:`~etc_gym.envs.core.EnvConfig` settings used for *training*
        only (e.g. a shorter ``horizon``); evaluation always uses the plant's defaults.
    :param n_envs: number of parallel training environments.
    :param n_steps: rollout length per environment between PPO updates.
    :param batch_size: minibatch size.
    :param n_epochs: passes over each rollout.
    :param learning_rate: Adam step size.
    :param gamma: discount factor per check period.
    :param gae_lambda: GAE parameter.
    :param clip_range: PPO clipping parameter.
    :param ent_coef: entropy bonus.
    :param vf_coef: value-loss weight.
    :param max_grad_norm: gradient clipping.
    :param net_arch: hidden layer sizes of both the policy and the value network.
    :param normalize_observation: keep running observation statistics (VecNormalize, saved
        with the model and applied inside the loaded trigger).
    :param normalize_reward: scale rewards by a running estimate of the return's standard
        deviation (training only).
    :param clip_observation: clip normalized observations to ``+-`` this value.
    :param eval_freq: environment steps between evaluations on the validation states.
    :param checkpoint_freq: environment steps between checkpoints.
    :param eval_horizon: episode length of the validation runs (None: the plant's default;
        shorter only to make tests fast).
    :param n_validation_states: validation initial states (best-model selection).
    :param n_test_states: random test initial states added to the plant's paper set for the
        final comparison.
    :param shield_rho: train behind the shield (:class:`~etc_gym.agents.shielded.ShieldedVecEnv`)
        with this ``rho`` in ``[0, 1)``; None trains unshielded.  Saved with the trigger, so
        :func:`~etc_gym.agents.load_trigger` returns it shielded; validation runs shielded too.
    :param train_scenarios: robust training: the named scenarios each training episode draws its
        own from, with a random magnitude (:mod:`etc_gym.agents.scenario_mixture`; ``("robust",)``:
        every named scenario of the plant, expanded when training starts); None: nominal training.
    :param train_scenario_scale: with ``train_scenarios``: the largest training magnitude as a
        multiple of the named scenario's (magnitudes are uniform in ``[0, scale x named]``).
    :param decisions: ``"check"``: the agent decides at every check instant (update or hold);
        ``"event"``: once per update, choosing how long to hold, on the event-level environment
        (:mod:`etc_gym.envs.event_env`; behind the shield, ``shield_rho`` required).
    :param hold_mode: with ``decisions="event"``: ``"steps"`` (an action is a hold in check
        periods) or ``"fraction"`` (a fraction of the certified hold from the update's state).
    :param hold_count: with ``decisions="event"``: holds to choose from (log-spaced; None: 24
        check-period holds or 16 fractions).
    :param max_hold: with ``decisions="event"``: the longest hold [s] (None: half the training horizon).
    :param lookahead: with ``hold_mode="fraction"``: the agent also sees, per action, the certified
        hold after the next update (:func:`etc_gym.envs.event_inputs.decision_inputs`).
    :param hold_grid: with ``hold_mode="fraction"``: ``"log"`` (``hold_count`` fractions log-spaced
        from 0.02 to 1) or ``"edge"`` (dense at the certified hold's end, where a planner updates:
        :func:`etc_gym.envs.event_grid.edge_choices`).
    :param refine: with ``decisions="event"``: check periods around the chosen hold searched on
        the model for the longest reach (:func:`etc_gym.envs.event_inputs.refine_holds`; 0: none).
    :param certified_feature: with ``decisions="event"``: the agent also sees ``log10`` of the
        certified hold from the update's state (one entry, computed anyway in ``"fraction"`` mode).
    :param notes: free text shown in ``config.json``.
    """

    plant: str
    total_timesteps: int
    update_cost: float
    train_env: dict[str, Any] = field(default_factory=dict)
    n_envs: int = 16
    n_steps: int = 256
    batch_size: int = 1024
    n_epochs: int = 4
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    net_arch: tuple[int, ...] = (64, 64)
    normalize_observation: bool = True
    normalize_reward: bool = True
    clip_observation: float = 10.0
    eval_freq: int = 50_000
    checkpoint_freq: int = 25_000
    eval_horizon: float | None = None
    n_validation_states: int = 8
    n_test_states: int = 10
    shield_rho: float | None = None
    train_scenarios: tuple[str, ...] | None = None
    train_scenario_scale: float = 1.0
    decisions: str = "check"
    hold_mode: str = "steps"
    hold_count: int | None = None
    max_hold: float | None = None
    lookahead: bool = False
    hold_grid: str = "log"
    refine: int = 0
    certified_feature: bool = False
    notes: str = ""

    def __post_init__(self) -> None:  # noqa: C901 - one check per field
        if not isinstance(self.plant, str) or not self.plant:
            raise InvalidInputError(f"plant must be a plant name, got {short_repr(self.plant)}")
        for name, maximum in _INTEGER_LIMITS.items():
            low = 0 if name == "n_test_states" else 1
            value = getattr(self, name)
            try:
                integer(value, name, minimum=low, maximum=maximum)
            except InvalidInputError:
                kind = "a non-negative integer" if low == 0 else "a positive integer"
                raise InvalidInputError(
                    f"{name} must be {kind} of at most {maximum:g}, got {short_repr(value)}"
                ) from None
        # finite numbers (a 400-digit integer is refused, not overflowed)
        for name in _NON_NEGATIVE_FLOATS:
            non_negative_number(getattr(self, name), name)
        real_number(self.gamma, "gamma", minimum=0.0, maximum=1.0, low_open=True, high_open=True)
        real_number(self.gae_lambda, "gae_lambda", minimum=0.0, maximum=1.0)
        for name in _POSITIVE_FLOATS:
            positive_number(getattr(self, name), name)
        for name in ("normalize_observation", "normalize_reward"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInputError(f"{name} must be true or false, got {short_repr(getattr(self, name))}")
        object.__setattr__(self, "net_arch", _check_net_arch(self.net_arch))
        horizon = self.eval_horizon
        if horizon is not None:
            positive_number(horizon, "eval_horizon (a number of seconds, or None)")
        if not isinstance(self.notes, str):
            raise InvalidInputError(f"notes must be text, got {type(self.notes).__name__}")
        _check_train_env(self.train_env)
        if self.shield_rho is not None:
            real_number(self.shield_rho, "shield_rho", minimum=0.0, maximum=1.0, high_open=True)
            check_rho(self.shield_rho)
        object.__setattr__(self, "train_scenarios", check_training_scenarios(self.train_scenarios))
        object.__setattr__(self, "train_scenario_scale", check_scenario_scale(self.train_scenario_scale))
        if self.train_scenarios is not None and self.shield_rho is not None:
            raise InvalidInputError(
                "train_scenarios (robust training) cannot be combined with shield_rho (shielded training)"
            )
        if self.decisions not in DECISION_LEVELS:
            raise InvalidInputError(f"decisions must be one of {DECISION_LEVELS}, got {self.decisions!r}")
        if self.decisions == "event":
            if self.shield_rho is None:
                raise InvalidInputError(
                    "event-level training runs behind the shield: set shield_rho (0.0: V non-increasing)"
                )
            if self.train_scenarios is not None:
                raise InvalidInputError("event-level training simulates the nominal model: no train_scenarios")
        if self.hold_count is not None:
            integer(self.hold_count, "hold_count (or None)", minimum=1, maximum=MAX_HOLD_COUNT)
        if self.hold_mode not in ("steps", "fraction"):
            raise InvalidInputError(f"hold_mode must be 'steps' or 'fraction', got {self.hold_mode!r}")
        if self.max_hold is not None:
            positive_number(self.max_hold, "max_hold (a number of seconds, or None)")
        if not isinstance(self.lookahead, bool):
            raise InvalidInputError(f"lookahead must be true or false, got {self.lookahead!r}")
        if self.lookahead and self.hold_mode != "fraction":
            raise InvalidInputError("lookahead needs hold_mode='fraction'")
        if self.hold_grid not in ("log", "edge"):
            raise InvalidInputError(f"hold_grid must be 'log' or 'edge', got {short_repr(self.hold_grid)}")
        if self.hold_grid != "log" and self.hold_mode != "fraction":
            raise InvalidInputError("hold_grid='edge' needs hold_mode='fraction'")
        integer(self.refine, "refine (check periods)", minimum=0, maximum=MAX_TIMESTEPS)
        if self.refine and self.decisions != "event":
            raise InvalidInputError("refine needs decisions='event'")
        if not isinstance(self.certified_feature, bool):
            raise InvalidInputError(
                f"certified_feature must be true or false, got {short_repr(self.certified_feature)}"
            )

    def with_overrides(self, **overrides: Any) -> PPOHyperparams:
        """A copy with the given fields replaced (``None`` values are ignored).

        :raises ValueError: for a name that is not a field.
        """
        names = {f.name for f in fields(self)}
        unknown = set(overrides) - names
        if unknown:
            raise InvalidInputError(f"unknown hyperparameter(s) {sorted(unknown)}; allowed: {sorted(names)}")
        return replace(self, **{k: v for k, v in overrides.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every field."""
        data = asdict(self)
        data["net_arch"] = list(self.net_arch)
        data["train_scenarios"] = None if self.train_scenarios is None else list(self.train_scenarios)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PPOHyperparams:
        """Inverse of :meth:`to_dict`.

        :raises ValueError: not an object, an unknown or missing field, or a field of the wrong
            type or range (every field is checked, see the class).
        """
        if not isinstance(data, dict):
            raise InvalidInputError(f"hyperparameters must be an object of fields, got {type(data).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(map(str, set(data) - names))
        if unknown:
            raise InvalidInputError(f"unknown hyperparameter(s) {unknown}; allowed: {sorted(names)}")
        missing = sorted({"plant", "total_timesteps", "update_cost"} - set(data))
        if missing:
            raise InvalidInputError(f"hyperparameters lack {missing}")
        data = dict(data)
        if "net_arch" in data:
            data["net_arch"] = _check_net_arch(data["net_arch"])
        scenarios = data.get("train_scenarios")
        if scenarios is not None:
            if not isinstance(scenarios, (list, tuple)):
                raise InvalidInputError(f"train_scenarios must be a list of scenario names or null, got {scenarios!r}")
            data["train_scenarios"] = tuple(scenarios)
        return cls(**data)


MAX_TIMESTEPS = 10**12
"""Largest training budget (a million times the built-in plants'; SB3 counts steps in int64)."""
MAX_STATES = 10_000
"""Most validation or test initial states (each one an episode of every evaluation)."""
MAX_HOLD_COUNT = 1024
"""Most hold choices of an event-level trigger (its actions)."""
_INTEGER_LIMITS = {
    "total_timesteps": MAX_TIMESTEPS,
    "n_envs": 2**31 - 1,
    "n_steps": 2**31 - 1,
    "batch_size": 2**31 - 1,
    "n_epochs": 1000,
    "eval_freq": MAX_TIMESTEPS,
    "checkpoint_freq": MAX_TIMESTEPS,
    "n_validation_states": MAX_STATES,
    "n_test_states": MAX_STATES,
}
"""The integer fields and their largest values (the rollout buffer is bounded apart, ``check_run_size``)."""
_POSITIVE_FLOATS = ("learning_rate", "clip_range", "max_grad_norm", "clip_observation")
_NON_NEGATIVE_FLOATS = ("update_cost", "ent_coef", "vf_coef")
MAX_LAYERS = 16
"""Most hidden layers of ``net_arch``."""
MAX_LAYER_WIDTH = 4096
"""Widest hidden layer of ``net_arch`` (the network's size is also bounded by what a trigger file holds)."""


def _check_net_arch(value: Any) -> tuple[int, ...]:
    """``net_arch`` as a tuple of layer widths (positive integers), or a ``ValueError`` saying what is allowed."""
    allowed = f"a list of at most {MAX_LAYERS} layer widths, integers from 1 to {MAX_LAYER_WIDTH}"
    if not isinstance(value, (list, tuple)) or len(value) > MAX_LAYERS:
        raise InvalidInputError(f"net_arch must be {allowed}, got {short_repr(value)}")
    return tuple(
        integer(w, f"net_arch[{i}] (a layer width)", minimum=1, maximum=MAX_LAYER_WIDTH) for i, w in enumerate(value)
    )


def _check_train_env(train_env: Any) -> None:
    """``train_env``: an object of :class:`~etc_gym.envs.config.EnvConfig` settings, each valid."""
    if not isinstance(train_env, dict):
        raise InvalidInputError(f"train_env must be an object of environment settings, got {type(train_env).__name__}")
    forbidden = {"plant", "update_cost"} & set(train_env)
    if forbidden:
        raise InvalidInputError(f"train_env must not set {sorted(forbidden)}: they are fields of their own")
    allowed = {f.name for f in fields(EnvConfig)}
    unknown = sorted(map(str, set(train_env) - allowed))
    if unknown:
        raise InvalidInputError(f"train_env has unknown settings {unknown}; allowed: {sorted(allowed)}")
    EnvConfig(**train_env)  # each setting's type and range (ValueError naming it)
