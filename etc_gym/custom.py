"""Bring your own plant: from sympy equations to registered Gymnasium environments.

A plant with a center manifold, written as sympy expressions, becomes an environment id in two
calls (the tutorial is ``docs/custom_plants.md``)::

    import gymnasium as gym
    import sympy as sp
    from etc_gym.custom import define_plant, register_plant

    y, z, u = sp.symbols("y z u")
    spec = define_plant(
        "khalil_cm",
        states=[y, z], inputs=[u],
        vector_field=[y * z, z + u - y**2],     # y' = y z,  z' = z + u - y^2
        gains=[[0, -2]],                         # u = -2 z  ->  z' = -z - y^2
        domain=0.5,                              # |y|, |z| < 0.5
    )
    env_id = register_plant(spec)                # "etc_gym/KhalilCm-v0"
    env = gym.make(env_id)
    vec = gym.make_vec(env_id, num_envs=64, vectorization_mode="vector_entry_point")

:func:`define_plant` validates the equations, runs the paper's analysis (:func:`etc_gym.plants.symbolic.analyze`:
linearization, the split ``T``, ``E``, the center-manifold series, the reduced dynamics and ``p``,
``P``, the sigma bounds, every check) and returns the :class:`~etc_gym.plants.symbolic.PlantSpec`
that the built-in plants use too.  :func:`register_plant` makes the plant known by name to
:func:`etc_gym.plants.get_plant` (so the evaluator, the analytic rules in ``baselines`` and the PPO
pipeline in ``agents`` accept it) and registers one Gymnasium id with both an ``entry_point``
(``gymnasium.make``) and a ``vector_entry_point`` (``gymnasium.make_vec``).

Registrations live in the Python process that made them, like every ``gymnasium.register``.
To make an id available everywhere, put the two calls in a module of your own package (at import
time) and use Gymnasium's ``"module:id"`` form, which imports the module first::

    gym.make("mypkg.plants:KhalilCm-v0")      # mypkg/plants.py calls register_plant(spec, id_prefix=None)
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import sympy as sp

from etc_gym.plants.symbolic import PlantError, PlantSpec, _to_coefficient, analyze
from etc_gym.theory.center_manifold import coefficient_to_sympy

__all__ = [
    "define_plant",
    "register_plant",
    "unregister_plant",
    "registered_plants",
    "env_name_for",
    "ENTRY_POINT",
    "VECTOR_ENTRY_POINT",
    "DEFAULT_ID_PREFIX",
]

ENTRY_POINT = "etc_gym.envs.etc_env:EventTriggeredEnv"
"""Gymnasium entry point of every etc-gym id (single environment)."""
VECTOR_ENTRY_POINT = "etc_gym.envs.vector_env:EventTriggeredVectorEnv"
"""Gymnasium vector entry point of every etc-gym id (natively batched environment)."""
DEFAULT_ID_PREFIX = "etc_gym"
"""Namespace of the ids :func:`register_plant` makes unless told otherwise."""

_REGISTERED: dict[str, tuple[str, PlantSpec]] = {}
"""Ids registered by :func:`register_plant` in this process -> (plant name, spec)."""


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


def _default_initial_set(
    low: Sequence[float],
    high: Sequence[float],
    sampler: Callable[[np.random.Generator], np.ndarray] | None,
    count: int = 10,
    seed: int = 0,
) -> np.ndarray:
    """``count`` seeded draws: from ``sampler``, or the default distribution of
    :meth:`etc_gym.plants.numeric.Plant.initial_state` (random direction, radius 5 % .. 25 % of
    the smallest half-width of the domain)."""
    rng = np.random.default_rng(seed)
    if sampler is not None:
        return np.array([np.asarray(sampler(rng), dtype=float) for _ in range(count)])
    half = np.minimum(-np.asarray(low, dtype=float), np.asarray(high, dtype=float))
    half = np.where(np.isfinite(half), half, 1.0)
    rows = []
    for _ in range(count):
        direction = rng.normal(size=half.shape[0])
        direction /= np.linalg.norm(direction)
        rows.append(0.25 * half * direction * rng.uniform(0.2, 1.0))
    return np.array(rows)


def _exact_if_simple(value: sp.Expr) -> sp.Expr:
    """A gain as an exact rational when it is a simple fraction (``0.5``, ``-2``), else a Float."""
    value = sp.sympify(value)
    if value.is_Rational or not value.is_number:
        return value
    return coefficient_to_sympy(_to_coefficient(float(value)))


def define_plant(
    name: str,
    states: Sequence[sp.Symbol],
    inputs: Sequence[sp.Symbol],
    vector_field: Sequence[sp.Expr] | sp.Matrix,
    *,
    domain: float | Sequence[float] | tuple[Sequence[float], Sequence[float]],
    controller: Sequence[sp.Expr] | sp.Matrix | None = None,
    gains: Sequence[Sequence[float]] | np.ndarray | None = None,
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
    check: bool = True,
) -> PlantSpec:
    """A validated (and, by default, analysed) plant from sympy expressions.

    :param name: identifier: a letter, then letters, digits or ``_``; also names the cache file and,
        in CamelCase, the Gymnasium id.
    :param states: state symbols ``x`` (``sympy.symbols("x1:4")``).
    :param inputs: input symbols ``u``.
    :param vector_field: ``f(x, u)``, one expression per state, numbers only besides the symbols.
        Non-polynomial expressions (``sin``, ``exp``, ``atanh``, ...) are fine: the analysis
        expands them in a Taylor series (with a :class:`~etc_gym.plants.symbolic.NonPolynomialWarning`
        naming the degree) while the environment integrates the exact equations.
    :param domain: where the model is valid, an open box containing the origin: a number ``r``
        (``|x_i| < r``), ``n`` half-widths, or a pair ``(low, high)``.  Leaving it ends an episode.
    :param controller: the fixed controller ``u = K(x)`` as expressions in the states (one per input),
        e.g. ``u = K11 z + K12 y + Kn(y)``.  Give exactly one of ``controller`` and ``gains``.
    :param gains: the controller as an ``m x n`` gain matrix, ``u = gains @ x``.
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
        initial set ``"default"`` and also as ``"paper"`` (the name under which etc-gym's tools
        look up every plant's reference set).  Default: ten seeded draws from the initial-state
        distribution.
    :param initial_sets: further named ``(N, n)`` initial sets.
    :param sample_initial_state: draws one initial state from a ``numpy.random.Generator``
        (default: a random direction, scaled to 5 % .. 25 % of the domain).
    :param observation_bound: half-widths of the observation box (default twice the domain).
    :param yw_domain: optional ``(|y| max, |w| max)`` validity region in ``(y; w)`` coordinates.
    :param state_labels: names of the states for plots and tables.
    :param description: free text.
    :param check: run the analysis now (cached), so a plant that breaks an assumption fails here.
    :returns: the :class:`~etc_gym.plants.symbolic.PlantSpec`.
    :raises PlantError: malformed input (shapes, unknown symbols, a domain without the origin, ...)
        or, with ``check=True``, a plant outside the paper's class: see
        :func:`etc_gym.plants.symbolic.analyze` for each error.
    """
    states = tuple(states) if isinstance(states, (list, tuple)) else states
    inputs = tuple(inputs) if isinstance(inputs, (list, tuple)) else inputs
    n = len(states) if isinstance(states, tuple) else 1
    if (controller is None) == (gains is None):
        raise PlantError("give exactly one of controller (expressions in the states) and gains (an m x n matrix)")
    if gains is not None:
        try:
            gain_matrix = sp.Matrix(gains).applyfunc(_exact_if_simple)
        except (TypeError, ValueError, sp.SympifyError) as err:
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
    sets = dict(initial_sets or {})
    if initial_states is not None:
        if "default" in sets or "paper" in sets:
            raise PlantError("initial_states is stored as the sets 'default' and 'paper'; do not also pass those names")
        sets["default"] = np.atleast_2d(np.asarray(initial_states, dtype=float))
    else:
        sets.setdefault("default", _default_initial_set(low, high, sample_initial_state))
    # etc-gym's tools (PPO test states, sweeps, LISS estimates) take every plant's reference set
    # under the name of the built-ins' sets, "paper": alias it.
    sets.setdefault("paper", sets["default"])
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
        s_f=s_f,
        paper_sigma=sigma,
        manifold_order=manifold_order,
        dt=dt,
        horizon=horizon,
        initial_sets=sets,
        sample_initial_state=sample_initial_state,
        state_labels=None if state_labels is None else tuple(state_labels),
        description=description,
    )
    if check:
        analyze(spec)
    return spec


def env_name_for(plant_name: str) -> str:
    """The CamelCase environment name of a plant name: ``"khalil_cm"`` -> ``"KhalilCm"``."""
    return "".join(part[:1].upper() + part[1:] for part in re.split(r"_+", plant_name) if part)


def register_plant(
    spec: PlantSpec,
    id_prefix: str | None = DEFAULT_ID_PREFIX,
    *,
    env_name: str | None = None,
    version: int = 0,
    overwrite: bool = False,
    **env_kwargs: Any,
) -> str:
    """Register ``spec`` as a plant and as one Gymnasium id for single and batched environments.

    The id is ``f"{id_prefix}/{env_name}-v{version}"`` (``f"{env_name}-v{version}"`` when
    ``id_prefix`` is None, for ``gymnasium.make("mypkg.module:Name-v0")``).  It has
    ``entry_point`` :data:`ENTRY_POINT` (``gymnasium.make(id)``) and ``vector_entry_point``
    :data:`VECTOR_ENTRY_POINT` (``gymnasium.make_vec(id, num_envs=N,
    vectorization_mode="vector_entry_point")``); both receive ``plant=spec.name`` and
    ``env_kwargs``.  The plant name is registered with :func:`etc_gym.plants.register_spec`, so
    ``get_plant(spec.name)``, ``etc_gym.evaluation.evaluate(rule, spec.name, ...)``,
    ``baselines.make_rule(..., get_plant(spec.name))`` and ``agents`` work with it in this process.

    Registering the same spec and settings again is a no-op (safe on re-import).

    :param spec: the plant (from :func:`define_plant` or a :class:`PlantSpec`).
    :param id_prefix: Gymnasium namespace of the id, or None for no namespace.
    :param env_name: name part of the id (default: CamelCase of ``spec.name``).
    :param version: the ``-vN`` suffix.
    :param overwrite: replace an existing id or plant name of a different spec instead of failing.
    :param env_kwargs: default settings of :class:`etc_gym.envs.core.EnvConfig` for this id
        (``update_cost``, ``substeps``, ``manifold_order``, ...); ``gymnasium.make(id, **kw)``
        overrides them.
    :returns: the registered id.
    :raises PlantError: the name belongs to a built-in plant, or is taken by another spec.
    :raises ValueError: a bad id part or an invalid environment setting.
    """
    import gymnasium as gym

    from etc_gym.envs.core import EnvConfig
    from etc_gym.plants import _USER_SPECS, PLANT_SPECS, register_spec

    if not isinstance(spec, PlantSpec):
        raise TypeError(f"register_plant needs a PlantSpec (see define_plant), got {type(spec).__name__}")
    if spec.name in PLANT_SPECS:
        raise PlantError(
            f"plant name {spec.name!r} is a built-in plant ({sorted(PLANT_SPECS)}); give your plant another name"
        )
    if "plant" in env_kwargs:
        raise ValueError("the plant of the id is spec.name; do not pass plant= in env_kwargs")
    EnvConfig(plant=spec.name, **env_kwargs)  # validates every setting now, with EnvConfig's messages
    name = env_name_for(spec.name) if env_name is None else env_name
    if not re.fullmatch(r"[A-Za-z][\w.]*", name):
        raise ValueError(f"env_name must start with a letter and contain letters, digits, '_' or '.', got {name!r}")
    if id_prefix is not None and not re.fullmatch(r"[\w.:-]+", id_prefix):
        raise ValueError(f"id_prefix must contain only letters, digits, '_', '.', ':' or '-', got {id_prefix!r}")
    if isinstance(version, bool) or not isinstance(version, (int, np.integer)) or version < 0:
        raise ValueError(f"version must be a non-negative integer, got {version!r}")
    env_id = f"{id_prefix}/{name}-v{version}" if id_prefix else f"{name}-v{version}"

    previous = _USER_SPECS.get(spec.name)
    if previous is not None and previous is not spec and previous.fingerprint() != spec.fingerprint() and not overwrite:
        raise PlantError(
            f"a different plant is already registered as {spec.name!r}; rename yours or pass overwrite=True"
        )
    kwargs = {"plant": spec.name, **env_kwargs}
    if env_id in gym.registry:
        existing = gym.registry[env_id]
        same = (
            existing.entry_point == ENTRY_POINT
            and existing.vector_entry_point == VECTOR_ENTRY_POINT
            and existing.kwargs == kwargs
            and (previous is None or previous.fingerprint() == spec.fingerprint())
        )
        if not same and not overwrite:
            raise ValueError(
                f"the Gymnasium id {env_id!r} is already registered; choose another or pass overwrite=True"
            )
        register_spec(spec)
        _clear_plant_memo(spec)
        if same:
            _REGISTERED[env_id] = (spec.name, spec)
            return env_id
        del gym.registry[env_id]
    register_spec(spec)
    _clear_plant_memo(spec)
    gym.register(
        id=env_id,
        entry_point=ENTRY_POINT,
        vector_entry_point=VECTOR_ENTRY_POINT,
        kwargs=kwargs,
        disable_env_checker=False,
    )
    _REGISTERED[env_id] = (spec.name, spec)
    return env_id


def _clear_plant_memo(spec: PlantSpec) -> None:
    """Forget numeric plants memoized under ``spec.name`` by a previous spec (after overwrite)."""
    from etc_gym.plants import numeric

    cache = getattr(numeric, "_PLANT_CACHE", None)
    if isinstance(cache, dict):
        for key in [k for k, plant in cache.items() if plant.name == spec.name and plant.spec is not spec]:
            del cache[key]


def unregister_plant(env_id: str) -> None:
    """Remove an id made by :func:`register_plant` (and its plant name, if no other id uses it).

    :raises KeyError: ``env_id`` was not registered by :func:`register_plant`.
    """
    import gymnasium as gym

    from etc_gym.plants import _USER_SPECS

    if env_id not in _REGISTERED:
        raise KeyError(f"{env_id!r} was not registered by register_plant; registered: {sorted(_REGISTERED)}")
    plant_name, _ = _REGISTERED.pop(env_id)
    gym.registry.pop(env_id, None)
    if all(name != plant_name for name, _ in _REGISTERED.values()):
        _USER_SPECS.pop(plant_name, None)


def registered_plants() -> dict[str, str]:
    """Ids registered by :func:`register_plant` in this process -> plant name."""
    return {env_id: name for env_id, (name, _) in _REGISTERED.items()}
