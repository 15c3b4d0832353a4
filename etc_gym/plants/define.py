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

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.plants.expressions import to_expression
from etc_gym.plants.numeric import Plant
from etc_gym.plants.spec import PlantError, PlantSpec
from etc_gym.plants.task import TaskDefaults, default_initial_state
from etc_gym.theory.center_manifold import coefficient_to_sympy, to_coefficient

__all__ = ["define_plant"]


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
    domain: float | Sequence[float] | tuple[Sequence[float], Sequence[float]],
    controller: Sequence[sp.Expr | str] | sp.Matrix | None = None,
    gains: Sequence[Sequence[float | str]] | np.ndarray | None = None,
    exact_manifold: Callable[[tuple[sp.Symbol, ...]], Sequence[sp.Expr]] | None = None,
    manifold_order: int = 4,
    dt: float = 0.01,
    horizon: float = 10.0,
    sigma: float | None = None,
    s_f: float = 0.5,
    lyapunov_q: Sequence[Sequence[float]] | np.ndarray | None = None,
    initial_states: np.ndarray | Sequence[Sequence[float]] | None = None,
    initial_sets: Mapping[str, np.ndarray] | None = None,
    sample_initial_state: Callable[[np.random.Generator], np.ndarray] | None = None,
    observation_bound: Sequence[float] | None = None,
    yw_domain: tuple[float, float] | None = None,
    state_labels: Sequence[str] | None = None,
    description: str = "",
    parameters: Mapping[str, float] | None = None,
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
        (``|x_i| < r``), ``n`` half-widths, or a pair ``(low, high)``.  Leaving it ends an episode.
    :param controller: the fixed controller ``u = K(x)`` as expressions (or expression strings) in the states (one per input),
        e.g. ``u = K11 z + K12 y + Kn(y)``.  Give exactly one of ``controller`` and ``gains``.
    :param gains: the controller as an ``m x n`` gain matrix, ``u = gains @ x`` (numbers, or number
        strings such as ``"-1/2"``).
    :param exact_manifold: optional known center manifold: a function of the tuple of center
        symbols ``y`` returning ``h(y)`` (one expression per stable coordinate ``v``) in the paper's
        ``(y; v)`` coordinates ``x = M (y; v)`` of the analysis.  It is checked against the
        invariance equation (eq. ``partial``) to degree ``manifold_order + 1``.
    :param manifold_order: default order of the center-manifold approximation ``h^a``.
    :param dt: default check period [s].
    :param horizon: default episode length [s].
    :param sigma: default threshold of the paper's rules (``None``: the admissible bound of
        eq. ``sigma_sf``).
    :param s_f: the constant ``s_f`` in ``(0, 1)`` of eq. ``sigma_sf``.
    :param lyapunov_q: ``Q`` of the Lyapunov equation ``A_K' P + P A_K = -Q`` (identity if None).
    :param initial_states: the plant's reference initial states, an ``(N, n)`` array, stored as the
        initial set ``"reference"`` (the set etc-gym's tools use for held-out test states, sweeps
        and LISS estimates).  Default: ten seeded draws (seed 0) from the initial-state
        distribution.
    :param initial_sets: further named ``(N, n)`` initial sets.
    :param sample_initial_state: draws one initial state from a ``numpy.random.Generator``
        (default: a random direction, scaled to 5 % .. 25 % of the domain).
    :param observation_bound: half-widths of the observation box (default twice the domain).
    :param yw_domain: optional ``(|y| max, |w| max)`` validity region in ``(y; w)`` coordinates.
    :param state_labels: names of the states for plots and tables.
    :param description: free text.
    :param parameters: physical parameters by name and their nominal values; the symbols of these
        names in ``vector_field`` are replaced by the values, and a model-mismatch scenario
        (:class:`etc_gym.envs.scenario.Scenario`) can perturb them in the integrated plant.
    :returns: the :class:`~etc_gym.plants.numeric.Plant`.
    :raises PlantError: malformed input (shapes, unknown symbols, a domain without the origin, ...)
        or a plant outside the paper's class: see :func:`etc_gym.plants.analysis.analyze` for each
        error.
    """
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
    low, high = _domain(domain, n)
    sets = {name: np.atleast_2d(np.asarray(rows, dtype=float)) for name, rows in dict(initial_sets or {}).items()}
    if "reference" in sets:
        raise PlantError("the set 'reference' is made from initial_states; do not pass it in initial_sets")
    spec = PlantSpec(
        name=name,
        states=states,
        inputs=inputs,
        vector_field=vector_field,
        controller=controller,
        domain_low=tuple(low),
        domain_high=tuple(high),
        yw_domain=yw_domain,
        observation_bound=None if observation_bound is None else tuple(observation_bound),
        exact_manifold=exact_manifold,
        lyapunov_q=None if lyapunov_q is None else tuple(map(tuple, np.asarray(lyapunov_q, dtype=float))),
        manifold_order=manifold_order,
        state_labels=None if state_labels is None else tuple(state_labels),
        description=description,
        parameters=dict(parameters or {}),
    )
    if initial_states is None:
        rng = np.random.default_rng(0)
        draw = sample_initial_state or (lambda r: default_initial_state(spec, r))
        initial_states = np.array([np.asarray(draw(rng), dtype=float) for _ in range(10)])
    sets["reference"] = np.atleast_2d(np.asarray(initial_states, dtype=float))
    task = TaskDefaults(
        dt=dt,
        horizon=horizon,
        initial_sets=sets,
        reference_set="reference",
        sample_initial_state=sample_initial_state,
        reference_sigma=sigma,
        s_f=s_f,
    )
    return Plant(spec, task)
