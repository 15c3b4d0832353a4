"""Every setting of an event-triggered environment, validated in one place: :class:`EnvConfig`."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from etc_gym.checks import integer, non_negative_number, positive_number, short_repr
from etc_gym.envs.scenario import SCENARIO_FIELDS, Scenario, as_scenario
from etc_gym.errors import InvalidInputError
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

        :raises ValueError: for an unknown keyword or a bad value.
        """
        names = cls.field_names()
        unknown = sorted(set(kwargs) - set(names) - set(SCENARIO_FIELDS))
        if unknown:
            allowed = [*names, *SCENARIO_FIELDS]
            raise InvalidInputError(f"unknown environment setting(s) {unknown}; allowed: {allowed}")
        settings = {k: v for k, v in kwargs.items() if k in names}
        overrides = {k: v for k, v in kwargs.items() if k in SCENARIO_FIELDS}
        if overrides:
            Scenario(**overrides)  # validate the values now, with the scenario's messages
            settings["scenario"] = (settings.get("scenario"), overrides)
        return cls(**settings)
