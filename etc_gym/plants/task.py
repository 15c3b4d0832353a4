"""Task defaults of a plant: check period, horizon, initial states and reference thresholds.

The model (:class:`~etc_gym.plants.spec.PlantSpec`) says what the plant *is*; a
:class:`TaskDefaults` says how an experiment on it is set up by default.  The paper's plants keep
the paper's initial states as the set ``"paper"``; every plant names one set its *reference* set
(``reference_set``): the starts that etc-gym's tools (held-out test states, sweeps, LISS
estimates) use for that plant.  User plants get a set called ``"reference"``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etc_gym.checks import integer, positive_number, real_number
from etc_gym.plants.errors import PlantError
from etc_gym.plants.spec import PlantSpec, reduce_by_value

__all__ = ["TaskDefaults", "InitialSampler", "default_initial_state"]

InitialSampler = Callable[[np.random.Generator], np.ndarray]
"""Draws one initial state ``(n,)`` from a numpy generator."""


def default_initial_state(spec: PlantSpec, rng: np.random.Generator) -> np.ndarray:
    """A random direction scaled to 5 % .. 25 % of the smallest half-width of the domain box."""
    low = np.asarray(spec.domain_low, dtype=float)
    high = np.asarray(spec.domain_high, dtype=float)
    half = np.minimum(-low, high)
    half = np.where(np.isfinite(half), half, 1.0)
    direction = rng.normal(size=len(spec.states))
    direction /= np.linalg.norm(direction)
    return 0.25 * half * direction * rng.uniform(0.2, 1.0)


@dataclass(frozen=True, eq=False)
class TaskDefaults:
    """Default settings of experiments on one plant.

    :param dt: default check period in seconds.
    :param horizon: default episode length in seconds.
    :param initial_sets: named sets of initial states, ``(N, n)`` arrays.
    :param reference_set: the name, in ``initial_sets``, of the plant's reference starts.
    :param sample_initial_state: draws one random initial state from a generator (``None``: the
        default distribution of :func:`default_initial_state`).
    :param reference_sigma: the threshold of the paper's rules used by default (the paper's
        value for its plants; ``None``: the admissible bound of eq. ``sigma_sf``).
    :param s_f: the constant ``s_f`` in ``(0, 1)`` of eq. ``sigma_sf`` (admissible-sigma bound).
    :param planner_candidates: the robust planner's default number of next update instants tried
        per decision (every ``stride``-th allowed one; ``None``: every allowed instant).  A cap
        for plants whose long windows make the exhaustive plan slow (the MIP).
    :raises PlantError: for a bad value, naming the field.
    """

    dt: float = 0.01
    horizon: float = 10.0
    initial_sets: Mapping[str, np.ndarray] = field(default_factory=dict)
    reference_set: str = "reference"
    sample_initial_state: InitialSampler | None = None
    reference_sigma: float | None = None
    s_f: float = 0.5
    planner_candidates: int | None = None

    def __post_init__(self) -> None:
        for name in ("dt", "horizon"):
            positive_number(getattr(self, name), f"{name} [s]", error=PlantError)
        if self.horizon < self.dt:
            raise PlantError(f"horizon ({self.horizon}) must be at least one check period dt ({self.dt})")
        real_number(
            self.s_f, "s_f (eq. sigma_sf)", minimum=0.0, maximum=1.0, low_open=True, high_open=True, error=PlantError
        )
        if self.reference_sigma is not None:
            positive_number(self.reference_sigma, "reference_sigma", error=PlantError, alternatives="None")
        if self.planner_candidates is not None:
            integer(self.planner_candidates, "planner_candidates", minimum=1, maximum=1_000_000, error=PlantError)
        sets = {}
        for set_name, rows in dict(self.initial_sets).items():
            arr = np.atleast_2d(np.asarray(rows, dtype=float))
            if arr.ndim != 2 or not np.all(np.isfinite(arr)):
                raise PlantError(f"initial_sets[{set_name!r}] must be a finite (N, n) array, got shape {arr.shape}")
            arr.setflags(write=False)
            sets[str(set_name)] = arr
        object.__setattr__(self, "initial_sets", sets)
        if sets and self.reference_set not in sets:
            raise PlantError(f"reference_set {self.reference_set!r} is not one of the initial sets {sorted(sets)}")
        if self.sample_initial_state is not None and not callable(self.sample_initial_state):
            raise PlantError("sample_initial_state must be a function of a numpy Generator")

    def check_against(self, spec: PlantSpec) -> None:
        """Raise :class:`PlantError` unless every initial set fits ``spec`` (shape and domain box)."""
        n = len(spec.states)
        low, high = np.array(spec.domain_low), np.array(spec.domain_high)
        for set_name, arr in self.initial_sets.items():
            if arr.shape[1] != n:
                raise PlantError(f"initial_sets[{set_name!r}] must be an array of shape (N, {n}), got {arr.shape}")
            outside = ~np.all((arr > low) & (arr < high), axis=1)
            if outside.any():
                raise PlantError(f"initial_sets[{set_name!r}] has rows outside the domain box: {arr[outside].tolist()}")

    def __reduce__(self) -> tuple[Callable[..., Any], tuple[Any, ...]]:
        return reduce_by_value(self)

    def __copy__(self) -> TaskDefaults:
        return self

    def __deepcopy__(self, memo: dict[int, Any]) -> TaskDefaults:
        return self
