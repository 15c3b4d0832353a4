"""Every setting of an event-triggered environment, validated in one place: :class:`EnvConfig`."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from etc_gym.checks import integer, non_negative_number, positive_number, short_repr
from etc_gym.envs.scenario import SCENARIO_FIELDS, Scenario, as_scenario
from etc_gym.envs.step import BAND_LIMITED, NO_DISTURBANCE, PIECEWISE_CONSTANT, StepSettings
from etc_gym.errors import InvalidInputError, UnknownKeywordError
from etc_gym.plants.numeric import Plant

__all__ = ["EnvConfig", "MAX_SUBSTEPS", "MAX_STEPS"]

MAX_SUBSTEPS = 10_000
"""Largest number of RK4 steps per check period (a larger one would make a step take seconds)."""
MAX_STEPS = 10_000_000
"""Largest number of check periods per episode."""


def _set(config: Any, name: str, check: Any, value: Any, message: str) -> None:
    """``config.name = check(value, name)``, or :class:`InvalidInputError` with ``message`` and the value."""
    try:
        object.__setattr__(config, name, check(value, name))
    except InvalidInputError:
        raise InvalidInputError(f"{message}, got {short_repr(value)}") from None


_STEP_SETTINGS: dict[tuple[Any, ...], tuple[Plant, StepSettings]] = {}
""":meth:`EnvConfig.step_settings` already built, by configuration, plant, ``rho`` and ``margin``."""
_STEP_SETTINGS_SIZE = 256


@dataclass(frozen=True)
class EnvConfig:
    """Every setting of an event-triggered environment, validated in one place.

    :param dt: check period in seconds (the plant's task default if None).
    :param horizon: episode length in seconds (the plant's task default if None).
    :param substeps: RK4 steps per check period.
    :param update_cost: reward cost of one control update.
    :param state_cost: weight of ``int |x|^2 dt`` in the reward.
    :param failure_penalty: reward cost of leaving the domain.
    :param error_cost: weight of the holding error ``|x(t_i) - x(t_k+dt)|^2 dt`` at the end of each
        check period (``t_i`` the last update; the error the held input carries into the next
        period), which prices holding by how far the state has moved since the last update
        (0: not priced; the default, which leaves every reward unchanged).
    :param sigma: threshold parameter of the paper's rule reported in ``info`` (the plant's
        reference sigma, the paper's value for its plants, if None).
    :param violation_tolerance: relative tolerance: a step violates stability when
        ``V_after > V_before (1 + tol) + 1e-12``.
    :param scenario: a :class:`~etc_gym.envs.scenario.Scenario`, a dict of its fields, a name of
        :data:`~etc_gym.envs.scenario.NAMED_SCENARIOS`, or None (nominal); resolved to a Scenario
        for the plant by :meth:`resolved`.
    """

    dt: float | None = None
    horizon: float | None = None
    substeps: int = 1
    update_cost: float = 0.01
    state_cost: float = 1.0
    failure_penalty: float = 10.0
    error_cost: float = 0.0
    sigma: float | None = None
    violation_tolerance: float = 1e-6
    scenario: Any = None

    def __post_init__(self) -> None:
        for name in ("dt", "horizon", "sigma"):
            value = getattr(self, name)
            if value is not None:
                _set(self, name, positive_number, value, f"{name} must be a positive finite number of seconds or None")
        _set(
            self,
            "substeps",
            lambda v, n: integer(v, n, minimum=1, maximum=MAX_SUBSTEPS),
            self.substeps,
            f"substeps must be an integer from 1 to {MAX_SUBSTEPS}",
        )
        for name in ("update_cost", "state_cost", "failure_penalty", "error_cost", "violation_tolerance"):
            _set(self, name, non_negative_number, getattr(self, name), f"{name} must be a non-negative finite number")
        if self.dt is not None and self.horizon is not None and self.horizon / self.dt > MAX_STEPS:
            raise InvalidInputError(
                f"horizon / dt = {self.horizon / self.dt:.3g} check periods per episode; at most {MAX_STEPS:.0e} are "
                "allowed (choose a longer dt or a shorter horizon)"
            )

    def resolved(self, plant: Plant) -> EnvConfig:
        """This configuration with the plant's task defaults filled in (the one place they are read)."""
        task = plant.task
        base, overrides = self.scenario if isinstance(self.scenario, tuple) else (self.scenario, None)
        return replace(
            self,
            dt=float(task.dt if self.dt is None else self.dt),
            horizon=float(task.horizon if self.horizon is None else self.horizon),
            sigma=float(plant.reference_sigma if self.sigma is None else self.sigma),
            scenario=as_scenario(base, plant, overrides),
        )

    def step_settings(self, plant: Plant, *, rho: float = 0.0, margin: float = 0.0) -> StepSettings:
        """The numbers the step of :mod:`etc_gym.envs.step` runs with for ``plant`` under this
        configuration (resolved here), with the certificate's ``rho`` and ``margin``: the one place a
        configuration becomes the step's settings (the environments, the shield, the schedule
        search, the planner and the event-level environment all take theirs from here).  Built
        once per configuration, plant, ``rho`` and ``margin`` (a small cache: callers such as the
        certificate's test ask for them at every check instant)."""
        try:  # by the plant's identity (the entry keeps the plant alive, so its id is not reused)
            key: tuple[Any, ...] | None = (self, id(plant), float(rho), float(margin))
            hit = _STEP_SETTINGS.get(key)  # type: ignore[arg-type]
        except TypeError:  # a configuration that cannot be hashed (e.g. scenario overrides in a dict)
            key, hit = None, None
        if hit is not None and hit[0] is plant:
            return hit[1]
        settings = self._step_settings(plant, rho=rho, margin=margin)
        if key is not None:
            if len(_STEP_SETTINGS) >= _STEP_SETTINGS_SIZE:
                _STEP_SETTINGS.clear()
            _STEP_SETTINGS[key] = (plant, settings)
        return settings

    def _step_settings(self, plant: Plant, *, rho: float, margin: float) -> StepSettings:
        cfg = self.resolved(plant)
        sc: Scenario = cfg.scenario
        dt, substeps = float(cfg.dt), int(cfg.substeps)  # type: ignore[arg-type]
        h = dt / substeps
        delay = sc.delay_substeps(dt, substeps)
        # The substeps before the delayed update takes effect, and after: each part is one held
        # period of ``j h`` (``(S - j) h``) split into steps, as the environment has always split it.
        h_first = (h * delay) / delay if delay else h
        h_then = (h * (substeps - delay)) / (substeps - delay) if 0 < delay < substeps else h
        kind = {"none": NO_DISTURBANCE, "piecewise_constant": PIECEWISE_CONSTANT, "band_limited": BAND_LIMITED}
        disturbed = sc.disturbed
        decay = math.exp(-2.0 * math.pi * sc.disturbance_rate * dt)
        return StepSettings(
            dt=dt,
            substeps=substeps,
            h=h,
            delay_substeps=delay,
            h_first=h_first,
            h_then=h_then,
            max_steps=cfg.max_steps,
            update_cost=float(cfg.update_cost),
            state_cost=float(cfg.state_cost),
            failure_penalty=float(cfg.failure_penalty),
            error_cost=float(cfg.error_cost),
            sigma=float(cfg.sigma),  # type: ignore[arg-type]
            violation_tolerance=float(cfg.violation_tolerance),
            scenario=not sc.is_nominal,
            mismatched=sc.mismatched,
            noisy=sc.noisy,
            noise_scale=tuple(float(v) for v in sc.noise_vector(plant.n)),
            disturbance_kind=kind[sc.disturbance] if disturbed else NO_DISTURBANCE,
            disturbance_amplitude=float(sc.disturbance_amplitude),
            switch_probability=1.0 - math.exp(-sc.disturbance_rate * dt),
            band_decay=decay,
            band_gain=math.sqrt(1.0 - decay * decay) * float(sc.disturbance_amplitude),
            loss_probability=float(sc.loss_probability),
            zero_state=(0.0,) * plant.n,
            zero_input=(0.0,) * plant.m,
            zero_draws=(0.0,) * (plant.m + 1),
            rho=float(rho),
            margin=float(margin),
        )

    @property
    def max_steps(self) -> int:
        """Check periods per episode, ``ceil(horizon / dt)`` (needs a resolved configuration)."""
        if self.dt is None or self.horizon is None:
            raise InvalidInputError("max_steps needs a resolved configuration (EnvConfig.resolved(plant))")
        return int(math.ceil(self.horizon / self.dt - 1e-9))

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The names of the settings."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_kwargs(cls, kwargs: dict[str, Any]) -> EnvConfig:
        """A configuration from keyword arguments, with an error that lists the allowed names.

        :raises UnknownKeywordError: for an unknown keyword (a ``TypeError`` and a ``ValueError``).
        :raises ValueError: for a bad value.
        """
        names = cls.field_names()
        unknown = sorted(set(kwargs) - set(names) - set(SCENARIO_FIELDS))
        if unknown:
            allowed = [*names, *SCENARIO_FIELDS]
            raise UnknownKeywordError(f"unknown environment setting(s) {unknown}; allowed: {allowed}")
        settings = {k: v for k, v in kwargs.items() if k in names}
        overrides = {k: v for k, v in kwargs.items() if k in SCENARIO_FIELDS}
        if overrides:
            Scenario(**overrides)  # validate the values now, with the scenario's messages
            settings["scenario"] = (settings.get("scenario"), overrides)
        return cls(**settings)
