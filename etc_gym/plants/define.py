"""Bring your own plant: from sympy equations to a :class:`~etc_gym.plants.numeric.Plant`.

A plant with a center manifold, written as sympy expressions, becomes a plant object in one call
and an environment id in a second (the tutorial is ``docs/custom_plants.md``)::

    import gymnasium as gym
    import sympy as sp
    from etc_gym.plants import define_plant
    from etc_gym.envs import register_plant

    y, z, u = sp.symbols("y z u")
    plant = define_plant(
        "khalil_cm",
        states=[y, z], inputs=[u],
        vector_field=[y * z, z + u - y**2],     # y' = y z,  z' = z + u - y^2
        gains=[[0, -2]],                         # u = -2 z  ->  z' = -z - y^2
        domain=0.5,                              # |y|, |z| < 0.5
    )
    env_id = register_plant(plant)               # "etc_gym/KhalilCm-v0"
    env = gym.make(env_id)
    vec = gym.make_vec(env_id, num_envs=64, vectorization_mode="vector_entry_point")

Everything else is optional and grouped, each object checking its fields when it is made (with
:mod:`etc_gym.checks`): ``domain=PlantDomain(0.5, yw_domain=..., observation_bound=...)`` (where the
model is valid and observed), ``model=ModelDetails(...)`` (physical parameters, state labels, a
description), ``analysis=AnalysisChoices(...)`` (a known manifold, the manifold order, ``Q``) and
``task=TaskChoices(...)`` (check period, horizon, sigma, initial states).

:func:`define_plant` validates the equations, runs the paper's analysis
(:func:`etc_gym.plants.analysis.analyze`: linearization, the split ``T``, ``E``, the center-manifold
series, the reduced dynamics and ``p``, ``P``, the sigma bounds, every check) and returns the
:class:`~etc_gym.plants.numeric.Plant` (model :class:`~etc_gym.plants.spec.PlantSpec` plus task
defaults :class:`~etc_gym.plants.task.TaskDefaults`), the same kind of object as the built-in
plants.  Every part of etc-gym takes it as it is (the evaluator, the analytic rules, the PPO
trainer, the sweep); registering it is needed only for ``gymnasium.make`` by id.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.checks import integer, positive_number, real_number, refuse_moved_keywords, short_repr
from etc_gym.plants.analysis import MAX_MANIFOLD_ORDER
from etc_gym.plants.errors import PlantError
from etc_gym.plants.expressions import to_expression
from etc_gym.plants.numeric import Plant
from etc_gym.plants.spec import PlantSpec
from etc_gym.plants.task import TaskDefaults, default_initial_state
from etc_gym.theory.taylor import coefficient_to_sympy, to_coefficient

__all__ = ["define_plant", "PlantDomain", "ModelDetails", "AnalysisChoices", "TaskChoices"]

Box = float | Sequence[float] | tuple[Sequence[float], Sequence[float]]
"""A domain box: a number ``r`` (``|x_i| < r``), ``n`` half-widths, or a pair ``(low, high)`` of ``n`` numbers each."""


def _numbers(value: Any, name: str, *, positive: bool = False) -> tuple[float, ...]:
    """A flat list of finite numbers (each one positive if asked) as a tuple of floats."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        raise PlantError(f"{name} must be a list of numbers, got {short_repr(value)}")
    check = positive_number if positive else real_number
    return tuple(check(v, f"{name}[{i}]", error=PlantError) for i, v in enumerate(value))


def _rows(value: Any, name: str) -> np.ndarray:
    """A non-empty finite array of numbers with rows (one row: ``(1, n)``), read-only."""
    try:
        arr = np.atleast_2d(np.asarray(value, dtype=float))
    except (TypeError, ValueError) as err:
        raise PlantError(f"{name} must be an (N, n) array of numbers, got {short_repr(value)}") from err
    if arr.ndim != 2 or arr.size == 0 or not np.all(np.isfinite(arr)):
        raise PlantError(f"{name} must be a non-empty finite (N, n) array, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class PlantDomain:
    """Where the model is valid, and how far the observations reach.

    ``define_plant(..., domain=0.5)`` is ``domain=PlantDomain(0.5)``.

    :param box: the open box of ``x`` in which the model is valid, containing the origin: a number
        ``r`` (``|x_i| < r``), ``n`` half-widths, or a pair ``(low, high)``.  Leaving it ends an episode.
    :param yw_domain: optional ``(|y| max, |w| max)`` validity region in ``(y; w)`` coordinates.
    :param observation_bound: half-widths of the observation box (default twice the domain).
    :raises PlantError: a box that is not a positive number or a list of numbers, a ``yw_domain``
        that is not two positive numbers, an ``observation_bound`` that is not positive numbers
        (the lengths and the box's corners are checked with the plant's states by :func:`define_plant`).
    """

    box: Box
    yw_domain: tuple[float, float] | None = None
    observation_bound: Sequence[float] | None = None

    def __post_init__(self) -> None:
        box = self.box
        if isinstance(box, (str, bytes, bool, PlantDomain)) or not isinstance(
            box, (int, float, np.number, Sequence, np.ndarray)
        ):
            raise PlantError(
                f"domain must be a number r (box |x_i| < r), half-widths, or a pair (low, high); got {short_repr(box)}"
            )
        if isinstance(box, (int, float, np.number)):
            positive_number(box, "domain", error=PlantError)  # the box |x_i| < domain
        if self.yw_domain is not None:
            yw = _numbers(self.yw_domain, "yw_domain", positive=True)
            if len(yw) != 2:
                raise PlantError(f"yw_domain must be two numbers (|y| max, |w| max), got {short_repr(self.yw_domain)}")
            object.__setattr__(self, "yw_domain", yw)
        if self.observation_bound is not None:
            bound = _numbers(self.observation_bound, "observation_bound", positive=True)
            object.__setattr__(self, "observation_bound", bound)

    @staticmethod
    def of(domain: Box | PlantDomain) -> PlantDomain:
        """``domain`` as a :class:`PlantDomain` (a box alone: no further region, the default observation box)."""
        return domain if isinstance(domain, PlantDomain) else PlantDomain(domain)


@dataclass(frozen=True)
class ModelDetails:
    """What the model has besides its equations.

    :param parameters: physical parameters by name and their nominal values; the symbols of these
        names in ``vector_field`` are replaced by the values, and a model-mismatch scenario
        (:class:`etc_gym.envs.scenario.Scenario`) can perturb them in the integrated plant.
    :param state_labels: names of the states for plots and tables, one per state.
    :param description: free text.
    :raises PlantError: a parameter that is not a name with a finite number, labels that are not
        text, a description that is not text.
    """

    parameters: Mapping[str, float] | None = None
    state_labels: Sequence[str] | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if self.parameters is not None:
            if not isinstance(self.parameters, Mapping):
                raise PlantError(f"parameters must map names to numbers, got {short_repr(self.parameters)}")
            for key, value in self.parameters.items():
                if not isinstance(key, str) or not key.isidentifier():
                    raise PlantError(f"parameter names must be identifiers, got {short_repr(key)}")
                real_number(value, f"parameters[{key!r}]", error=PlantError)
            object.__setattr__(self, "parameters", {k: float(v) for k, v in self.parameters.items()})
        labels = self.state_labels
        if labels is not None:
            if (
                isinstance(labels, str)
                or not isinstance(labels, Sequence)
                or not all(isinstance(s, str) for s in labels)
            ):
                raise PlantError(f"state_labels must be a list of names, got {short_repr(labels)}")
            object.__setattr__(self, "state_labels", tuple(labels))
        if not isinstance(self.description, str):
            raise PlantError(f"description must be text, got {short_repr(self.description)}")


@dataclass(frozen=True)
class AnalysisChoices:
    """The choices of the paper's analysis (:func:`etc_gym.plants.analysis.analyze`).

    :param exact_manifold: optional known center manifold: a function of the tuple of center
        symbols ``y`` returning ``h(y)`` (one expression per stable coordinate ``v``) in the paper's
        ``(y; v)`` coordinates ``x = M (y; v)`` of the analysis.  It is checked against the
        invariance equation (eq. ``partial``) to degree ``manifold_order + 1``.
    :param manifold_order: default order of the center-manifold approximation ``h^a``, an integer
        from 2 to 30.
    :param lyapunov_q: ``Q`` of the Lyapunov equation ``A_K' P + P A_K = -Q`` (identity if None): a
        symmetric positive definite matrix (its size and definiteness are checked with the model).
    :raises PlantError: a manifold that is not a function, an order out of range, a ``Q`` that is
        not a square matrix of finite numbers.
    """

    exact_manifold: Callable[[tuple[sp.Symbol, ...]], Sequence[sp.Expr]] | None = None
    manifold_order: int = 4
    lyapunov_q: Sequence[Sequence[float]] | np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.exact_manifold is not None and not callable(self.exact_manifold):
            raise PlantError("exact_manifold must be a function of the center symbols y returning h(y)")
        integer(self.manifold_order, "manifold_order", minimum=2, maximum=MAX_MANIFOLD_ORDER, error=PlantError)
        if self.lyapunov_q is not None:
            q = _rows(self.lyapunov_q, "lyapunov_q")
            if q.shape[0] != q.shape[1]:
                raise PlantError(f"lyapunov_q must be a square matrix, got shape {q.shape}")
            object.__setattr__(self, "lyapunov_q", tuple(tuple(float(v) for v in row) for row in q))


@dataclass(frozen=True, eq=False)
class TaskChoices:
    """The task defaults of the plant (``plant.task``): what its environments and tools start from.

    :param dt: default check period [s], a positive number.
    :param horizon: default episode length [s], a positive number (at least ``dt``).
    :param sigma: default threshold of the paper's rules (``None``: the admissible bound of
        eq. ``sigma_sf``), a positive number.
    :param s_f: the constant ``s_f`` in ``(0, 1)`` of eq. ``sigma_sf``.
    :param initial_states: the plant's reference initial states, an ``(N, n)`` array, stored as the
        initial set ``"reference"`` (the set etc-gym's tools use for held-out test states, sweeps
        and LISS estimates).  Default: ten seeded draws (seed 0) from the initial-state
        distribution.
    :param initial_sets: further named ``(N, n)`` initial sets (not ``"reference"``).
    :param sample_initial_state: draws one initial state from a ``numpy.random.Generator``
        (default: a random direction, scaled to 5 % .. 25 % of the domain).
    :raises PlantError: a value outside what the field allows (the sets' shapes and the domain are
        checked with the model by :func:`define_plant`).
    """

    dt: float = 0.01
    horizon: float = 10.0
    sigma: float | None = None
    s_f: float = 0.5
    initial_states: np.ndarray | Sequence[Sequence[float]] | None = None
    initial_sets: Mapping[str, np.ndarray] | None = None
    sample_initial_state: Callable[[np.random.Generator], np.ndarray] | None = None

    def __post_init__(self) -> None:
        positive_number(self.dt, "dt", error=PlantError)
        positive_number(self.horizon, "horizon", error=PlantError)
        if self.horizon < self.dt:
            raise PlantError(f"horizon ({self.horizon}) must be at least one check period dt ({self.dt})")
        if self.sigma is not None:
            positive_number(self.sigma, "sigma (or None)", error=PlantError)
        real_number(
            self.s_f, "s_f (eq. sigma_sf)", minimum=0.0, maximum=1.0, low_open=True, high_open=True, error=PlantError
        )
        if self.initial_states is not None:
            object.__setattr__(self, "initial_states", _rows(self.initial_states, "initial_states"))
        if self.initial_sets is not None:
            if not isinstance(self.initial_sets, Mapping):
                raise PlantError(f"initial_sets must map names to (N, n) arrays, got {short_repr(self.initial_sets)}")
            if "reference" in self.initial_sets:
                raise PlantError("the set 'reference' is made from initial_states; do not pass it in initial_sets")
            sets = {}
            for key, rows in self.initial_sets.items():
                if not isinstance(key, str) or not key:
                    raise PlantError(f"initial set names must be text, got {short_repr(key)}")
                sets[key] = _rows(rows, f"initial_sets[{key!r}]")
            object.__setattr__(self, "initial_sets", sets)
        if self.sample_initial_state is not None and not callable(self.sample_initial_state):
            raise PlantError("sample_initial_state must be a function of a numpy Generator")


_MOVED = {
    **{name: "task=TaskChoices" for name in TaskChoices.__dataclass_fields__},
    **{name: "analysis=AnalysisChoices" for name in AnalysisChoices.__dataclass_fields__},
    **{name: "model=ModelDetails" for name in ModelDetails.__dataclass_fields__},
    "yw_domain": "domain=PlantDomain",
    "observation_bound": "domain=PlantDomain",
}
"""Keywords ``define_plant`` took before its settings were grouped, and where each one went."""


def _domain(domain: float | Sequence[float] | tuple[Sequence[float], Sequence[float]], n: int) -> tuple[list, list]:
    """``domain`` as (low, high): a number ``r`` is the box ``|x_i| < r``, a list of ``n`` numbers
    half-widths per state, a pair ``(low, high)`` the corners."""
    if isinstance(domain, (int, float, np.integer, np.floating)) and not isinstance(domain, bool):
        if not domain > 0:
            raise PlantError(f"domain must be positive (the box |x_i| < domain), got {domain!r}")
        return [-float(domain)] * n, [float(domain)] * n
    try:
        arr = np.asarray(domain, dtype=float)
    except (TypeError, ValueError) as err:
        raise PlantError(
            f"domain must be a number r (box |x_i| < r), {n} half-widths, or a pair (low, high) of {n} numbers each; "
            f"got {domain!r}"
        ) from err
    if arr.shape == (n,):
        if np.any(arr <= 0):
            raise PlantError(f"domain half-widths must be positive, got {arr.tolist()}")
        return (-arr).tolist(), arr.tolist()
    if arr.shape == (2, n):
        return arr[0].tolist(), arr[1].tolist()
    raise PlantError(
        f"domain must be a number r (box |x_i| < r), {n} half-widths, or a pair (low, high) of {n} numbers each; "
        f"got an array of shape {arr.shape}"
    )


def _exact_if_simple(value: sp.Expr) -> sp.Expr:
    """A gain as an exact rational when it is a simple fraction (``0.5``, ``-2``), else a Float."""
    if value.is_Rational or not value.is_number:
        return value
    return coefficient_to_sympy(to_coefficient(float(value)))


def _gain_entries(gains: Sequence[Sequence[float]] | np.ndarray | sp.MatrixBase) -> list:
    """The gain matrix as nested lists of sympy numbers (number strings read by the safe parser)."""
    if isinstance(gains, sp.MatrixBase):
        return gains.tolist()
    rows = gains.tolist() if isinstance(gains, np.ndarray) else gains
    if not isinstance(rows, (list, tuple)):
        raise PlantError(f"gains must be an m x n matrix of numbers, got {gains!r}")
    return [
        [to_expression(g, (), f"gains[{i}][{j}]") for j, g in enumerate(row)]
        if isinstance(row, (list, tuple))
        else to_expression(row, (), f"gains[{i}]")
        for i, row in enumerate(rows)
    ]


def define_plant(
    name: str,
    states: Sequence[sp.Symbol],
    inputs: Sequence[sp.Symbol],
    vector_field: Sequence[sp.Expr | str] | sp.Matrix,
    *,
    domain: Box | PlantDomain,
    controller: Sequence[sp.Expr | str] | sp.Matrix | None = None,
    gains: Sequence[Sequence[float | str]] | np.ndarray | None = None,
    model: ModelDetails | None = None,
    analysis: AnalysisChoices | None = None,
    task: TaskChoices | None = None,
    **moved: Any,
) -> Plant:
    """A validated and analysed plant from sympy expressions.

    :param name: identifier: a letter, then letters, digits or ``_``; also names the cache file and,
        in CamelCase, the Gymnasium id.
    :param states: state symbols ``x`` (``sympy.symbols("x1:4")``; from names, ``sympy.symbols("y z")``).
    :param inputs: input symbols ``u``.
    :param vector_field: ``f(x, u)``, one expression per state, numbers only besides the symbols.
        Each expression is a sympy expression or a string such as ``"y*z + sin(z)"``, read by
        :func:`etc_gym.plants.expressions.parse_expression`, which runs no Python: numbers, the
        plant's symbols, ``+ - * / **``, and calls of a fixed list of functions only.
        Non-polynomial expressions (``sin``, ``exp``, ``atanh``, ...) are fine: the analysis
        expands them in a Taylor series (with a :class:`~etc_gym.plants.spec.NonPolynomialWarning`
        naming the degree) while the environment integrates the exact equations.
    :param domain: where the model is valid, an open box containing the origin: a number ``r``
        (``|x_i| < r``), ``n`` half-widths, or a pair ``(low, high)``; or a :class:`PlantDomain`
        with a further ``(y; w)`` region and the observation box.  Leaving it ends an episode.
    :param controller: the fixed controller ``u = K(x)`` as expressions (or expression strings) in the states (one per input),
        e.g. ``u = K11 z + K12 y + Kn(y)``.  Give exactly one of ``controller`` and ``gains``.
    :param gains: the controller as an ``m x n`` gain matrix, ``u = gains @ x`` (numbers, or number
        strings such as ``"-1/2"``).
    :param model: the model's physical parameters, state labels and description (:class:`ModelDetails`).
    :param analysis: a known center manifold, the manifold order, the Lyapunov ``Q``
        (:class:`AnalysisChoices`; default: order 4).
    :param task: the check period, horizon, sigma, ``s_f`` and initial states (:class:`TaskChoices`;
        default: 10 ms, 10 s).
    :returns: the :class:`~etc_gym.plants.numeric.Plant`.
    :raises PlantError: malformed input (shapes, unknown symbols, a domain without the origin, ...)
        or a plant outside the paper's class: see :func:`etc_gym.plants.analysis.analyze` for each
        error.
    :raises TypeError: a keyword of the old flat signature (``dt=``, ``manifold_order=``, ...): the
        message names the settings object it moved to.
    """
    refuse_moved_keywords("define_plant", moved, _MOVED)
    for keyword, value, kind in (
        ("model", model, ModelDetails),
        ("analysis", analysis, AnalysisChoices),
        ("task", task, TaskChoices),
    ):
        if value is not None and not isinstance(value, kind):
            raise PlantError(f"{keyword} must be a {kind.__name__}, got {type(value).__name__}")
    region = PlantDomain.of(domain)
    model = model or ModelDetails()
    analysis = analysis or AnalysisChoices()
    task = task or TaskChoices()
    states = PlantSpec._symbols(states, "states")  # Symbols only: a string is refused, never parsed
    inputs = PlantSpec._symbols(inputs, "inputs")
    n = len(states)
    if (controller is None) == (gains is None):
        raise PlantError("give exactly one of controller (expressions in the states) and gains (an m x n matrix)")
    if gains is not None:
        try:
            gain_matrix = sp.Matrix(_gain_entries(gains)).applyfunc(_exact_if_simple)
        except (TypeError, ValueError) as err:
            if isinstance(err, PlantError):
                raise
            raise PlantError(f"gains must be an m x n matrix of numbers, got {gains!r}") from err
        if not all(g.is_number for g in gain_matrix):
            raise PlantError(f"gains must be numbers; use controller= for expressions, got {gains!r}")
        if gain_matrix.shape == (n, 1) and len(inputs) == 1 and n > 1:
            gain_matrix = gain_matrix.T
        m = len(inputs) if isinstance(inputs, tuple) else 1
        if gain_matrix.shape != (m, n):
            raise PlantError(
                f"gains must be an (inputs x states) = ({m}, {n}) matrix, u = gains @ x; got shape {gain_matrix.shape}"
            )
        controller = PlantSpec.linear_controller(gain_matrix, states)
    low, high = _domain(region.box, n)
    spec = PlantSpec(
        name=name,
        states=states,
        inputs=inputs,
        vector_field=vector_field,
        controller=controller,
        domain_low=tuple(low),
        domain_high=tuple(high),
        yw_domain=region.yw_domain,
        observation_bound=None if region.observation_bound is None else tuple(region.observation_bound),
        exact_manifold=analysis.exact_manifold,
        lyapunov_q=analysis.lyapunov_q,  # type: ignore[arg-type]  # a tuple of tuples after its check
        manifold_order=analysis.manifold_order,
        state_labels=None if model.state_labels is None else tuple(model.state_labels),
        description=model.description,
        parameters=dict(model.parameters or {}),
    )
    sets = dict(task.initial_sets or {})
    initial_states = task.initial_states
    if initial_states is None:
        rng = np.random.default_rng(0)
        draw = task.sample_initial_state or (lambda r: default_initial_state(spec, r))
        initial_states = np.array([np.asarray(draw(rng), dtype=float) for _ in range(10)])
    sets["reference"] = np.atleast_2d(np.asarray(initial_states, dtype=float))
    defaults = TaskDefaults(
        dt=task.dt,
        horizon=task.horizon,
        initial_sets=sets,
        reference_set="reference",
        sample_initial_state=task.sample_initial_state,
        reference_sigma=task.sigma,
        s_f=task.s_f,
    )
    return Plant(spec, defaults)
