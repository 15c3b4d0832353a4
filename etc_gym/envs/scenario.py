"""Scenarios: what makes holding the control cost something (disturbances, noise, mismatch, delays, losses).

A :class:`Scenario` is one validated, documented object; the environments take it as
``scenario=`` (a :class:`Scenario`, a dict of its fields, or a name of :func:`named_scenario`) or
its fields as keywords of ``gymnasium.make`` / ``make_vec`` (``disturbance="piecewise_constant",
disturbance_amplitude=0.05``).  The nominal scenario (every field at its default) runs exactly the
nominal code path: every number of etc-gym is unchanged by it.

* **Input disturbance** ``d(t)`` added to the held control, ``x' = f(x, u_held + d)``, constant over
  each check period: ``"piecewise_constant"`` (a new value uniform in ``[-A, A]^m`` with probability
  ``1 - exp(-rate dt)`` at each check instant: switching at ``rate`` per second) or
  ``"band_limited"`` (a first-order low-pass filtered white noise, stationary standard deviation
  ``A`` per input, bandwidth ``rate`` Hz: ``d_{k+1} = a d_k + sqrt(1 - a^2) A xi``,
  ``a = exp(-2 pi rate dt)``).
* **Measurement noise**: the trigger and the controller see ``x + noise_std * xi`` at every check
  instant (fresh Gaussian noise per state): the controller acts on the noisy ``x(t_k)``, the
  observation carries the noisy values; ``info["state"]`` is the true state.
* **Model mismatch**: the integrated plant uses perturbed parameters (``mismatch={"b1": 1.1}``
  multiplies parameter ``b1`` by 1.1) while the controller, the rules, the shield and the theory
  keep the nominal model.  The MIP's parameters are its physical constants; a user plant's are
  the symbols declared in ``PlantSpec.parameters``.
* **Update delay**: a requested update takes effect ``delay`` seconds later (a non-negative
  multiple of the integration step ``dt / substeps``, at most ``dt``) with the state it was
  computed from.
* **Lost updates**: with probability ``loss_probability`` a requested update never reaches the
  actuator: the held input and the held state stay (it is still charged, and flagged in
  ``info["lost"]``).

All randomness comes from each episode's own generator (the env's ``np_random``), drawn in a fixed
order per episode, so the vector env equals ``SyncVectorEnv`` of single envs bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from etc_gym.checks import is_real_number, non_negative_number, positive_number, real_number
from etc_gym.errors import InvalidInputError

__all__ = ["Scenario", "DISTURBANCES", "SCENARIO_FIELDS", "named_scenario", "NAMED_SCENARIOS", "as_scenario"]

DISTURBANCES = ("none", "piecewise_constant", "band_limited")
"""Input disturbance models."""


@dataclass(frozen=True)
class Scenario:
    """The conditions of an episode beside the nominal model (see the module docstring).

    :param name: a label for tables (``"nominal"`` by default).
    :param disturbance: one of :data:`DISTURBANCES`.
    :param disturbance_amplitude: ``A``, in the units of the input (>= 0).
    :param disturbance_rate: switching rate [1/s] or bandwidth [Hz] (> 0).
    :param noise_std: standard deviation of the measurement noise, one number or one per state (>= 0).
    :param mismatch: parameter name -> factor applied to its nominal value in the integrated plant.
    :param delay: update delay in seconds (a multiple of ``dt / substeps``, at most ``dt``).
    :param loss_probability: probability that a requested update is lost, in ``[0, 1]``.
    :raises ValueError: for a negative amplitude, a probability outside ``[0, 1]``, a bad model, ...
    """

    name: str = "nominal"
    disturbance: str = "none"
    disturbance_amplitude: float = 0.0
    disturbance_rate: float = 1.0
    noise_std: float | tuple[float, ...] = 0.0
    mismatch: Mapping[str, float] = field(default_factory=dict)
    delay: float = 0.0
    loss_probability: float = 0.0

    def __post_init__(self) -> None:
        if self.disturbance not in DISTURBANCES:
            raise InvalidInputError(f"disturbance must be one of {DISTURBANCES}, got {self.disturbance!r}")
        for key in ("disturbance_amplitude", "delay"):
            object.__setattr__(self, key, non_negative_number(getattr(self, key), key))
        rate = positive_number(self.disturbance_rate, "disturbance_rate (1/s or Hz)")
        object.__setattr__(self, "disturbance_rate", rate)
        p = real_number(self.loss_probability, "loss_probability", minimum=0.0, maximum=1.0, kind="a probability")
        object.__setattr__(self, "loss_probability", p)
        noise = np.atleast_1d(np.asarray(self.noise_std, dtype=float)) if _valid_noise(self.noise_std) else None
        if noise is None or noise.ndim != 1 or not np.all(np.isfinite(noise)) or np.any(noise < 0):
            raise InvalidInputError(f"noise_std must be a non-negative number or one per state, got {self.noise_std!r}")
        object.__setattr__(self, "noise_std", float(noise[0]) if noise.size == 1 else tuple(noise.tolist()))
        if not isinstance(self.mismatch, Mapping):
            raise InvalidInputError(f"mismatch must map parameter names to factors, got {self.mismatch!r}")
        for key, factor in self.mismatch.items():
            if not isinstance(key, str):
                raise InvalidInputError(f"mismatch must map parameter names to finite factors, got the key {key!r}")
            real_number(factor, f"the mismatch factor of {key!r}")
        object.__setattr__(self, "mismatch", {k: float(v) for k, v in self.mismatch.items()})

    def __hash__(self) -> int:
        """A hash of every field, the mismatch by its items (equal scenarios hash alike)."""
        values = tuple(getattr(self, f.name) for f in fields(self) if f.name != "mismatch")
        return hash((values, tuple(sorted(self.mismatch.items()))))

    # -- what is active ----------------------------------------------------------------------------
    @property
    def disturbed(self) -> bool:
        """An input disturbance with a positive amplitude."""
        return self.disturbance != "none" and self.disturbance_amplitude > 0

    @property
    def noisy(self) -> bool:
        """Measurement noise with a positive standard deviation."""
        return bool(np.any(np.asarray(self.noise_std) > 0))

    @property
    def mismatched(self) -> bool:
        """A parameter factor other than 1."""
        return any(f != 1.0 for f in self.mismatch.values())

    @property
    def is_nominal(self) -> bool:
        """Nothing but the nominal model with perfect, instant, reliable updates."""
        return not (self.disturbed or self.noisy or self.mismatched or self.delay > 0 or self.loss_probability > 0)

    @property
    def stochastic(self) -> bool:
        """The scenario draws random numbers (from the episode's generator)."""
        return self.disturbed or self.noisy or self.loss_probability > 0

    def delay_substeps(self, dt: float, substeps: int) -> int:
        """The delay as a number of integration steps.

        :raises ValueError: if it is not a non-negative multiple of ``dt / substeps`` up to ``dt``.
        """
        h = dt / substeps
        count = round(self.delay / h)
        if abs(count * h - self.delay) > 1e-9 * max(h, self.delay) or count > substeps:
            raise InvalidInputError(
                f"delay must be a non-negative multiple of the integration step dt / substeps = {h:g} s, at most "
                f"dt = {dt:g} s; got {self.delay:g} s"
            )
        return int(count)

    def noise_vector(self, n: int) -> np.ndarray:
        """The noise standard deviation per state, ``(n,)``.

        :raises ValueError: if one per state was given for another number of states.
        """
        noise = np.atleast_1d(np.asarray(self.noise_std, dtype=float))
        if noise.size == 1:
            return np.full(n, float(noise[0]))
        if noise.size != n:
            raise InvalidInputError(f"noise_std has {noise.size} entries; the plant has {n} states")
        return noise


def _valid_noise(value: Any) -> bool:
    if is_real_number(value):
        return True
    return isinstance(value, (list, tuple, np.ndarray)) and all(is_real_number(v) for v in np.ravel(value))


SCENARIO_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(Scenario) if f.name != "name")
"""Fields of :class:`Scenario` accepted as keywords of the environments."""


def _input_scale(plant: Any) -> float:
    """Typical |u| over the plant's reference starts (the scale of a disturbance)."""
    x0 = plant.initial_set("reference")
    return float(np.max(np.abs(plant.control(x0))))


def _state_scale(plant: Any) -> np.ndarray:
    """Typical |x_i| over the plant's reference starts, per state (at least 1 % of the domain)."""
    x0 = plant.initial_set("reference")
    half = np.minimum(-plant.domain_low, plant.domain_high)
    return np.maximum(np.max(np.abs(x0), axis=0), 0.01 * np.where(np.isfinite(half), half, 1.0))


NAMED_SCENARIOS = ("nominal", "disturbed", "noisy", "mismatched", "delayed", "lossy")
"""The benchmark's named scenarios (:func:`named_scenario`)."""


def named_scenario(name: str, plant: Any) -> Scenario:
    """One of :data:`NAMED_SCENARIOS`, with magnitudes from the plant's own scales.

    * ``disturbed``: piecewise constant input disturbance, amplitude 10 % of the largest ``|u|``
      at the reference starts, switching once per second on average;
    * ``noisy``: measurement noise with 1 % of each state's scale (largest ``|x_i|`` over the
      reference starts) as standard deviation;
    * ``mismatched``: every parameter of the plant 10 % larger in the integrated model (plants
      without parameters: an error);
    * ``delayed``: updates take effect one check period late (the longest delay allowed: the
      actuator applies at ``t_{k+1}`` what the sensor measured at ``t_k``);
    * ``lossy``: 20 % of the updates are lost.

    :raises ValueError: for an unknown name, or ``mismatched`` for a plant without parameters.
    """
    dt = plant.task.dt
    if name == "nominal":
        return Scenario()
    if name == "disturbed":
        return Scenario(name, "piecewise_constant", 0.1 * _input_scale(plant), 1.0)
    if name == "noisy":
        return Scenario(name, noise_std=tuple((0.01 * _state_scale(plant)).tolist()))
    if name == "mismatched":
        parameters = plant.spec.parameters
        if not parameters:
            raise InvalidInputError(f"plant {plant.name!r} declares no parameters: it has no mismatched scenario")
        return Scenario(name, mismatch={key: 1.1 for key in parameters})
    if name == "delayed":
        return Scenario(name, delay=dt)
    if name == "lossy":
        return Scenario(name, loss_probability=0.2)
    raise InvalidInputError(f"unknown scenario {name!r}; named scenarios: {list(NAMED_SCENARIOS)}")


def as_scenario(value: Any, plant: Any, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """A :class:`Scenario` from a Scenario, a dict of its fields, a name, or None, plus keyword overrides.

    :raises ValueError: for an unknown field or name, or a bad value.
    """
    if value is None:
        scenario = Scenario()
    elif isinstance(value, Scenario):
        scenario = value
    elif isinstance(value, str):
        scenario = named_scenario(value, plant)
    elif isinstance(value, Mapping):
        unknown = sorted(set(value) - {f.name for f in fields(Scenario)})
        if unknown:
            raise InvalidInputError(f"unknown scenario field(s) {unknown}; allowed: {['name', *SCENARIO_FIELDS]}")
        scenario = Scenario(**value)
    else:
        raise InvalidInputError(f"scenario must be a Scenario, a dict of its fields or a name, got {value!r}")
    if overrides:
        scenario = replace(scenario, **overrides)
    return scenario
