"""The numeric plant: the analysis plus fast functions on batched arrays, generated from a spec.

Every environment, triggering rule and evaluator calls these functions; the equations exist only
in the :class:`~etc_gym.plants.spec.PlantSpec` they were generated from.  A :class:`Plant` is an
immutable value: it pickles by value (its spec and task defaults travel, the kernels are
regenerated on the other side, the analysis comes from the content-keyed cache), so it works in
spawned, forked and Ray worker processes whether or not its name is registered there.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cached_property
from typing import Any

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.checks import integer
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.analysis import MAX_MANIFOLD_ORDER, analyze
from etc_gym.plants.codegen import Source
from etc_gym.plants.errors import PlantError
from etc_gym.plants.kernels import PlantKernels
from etc_gym.plants.record import PlantAnalysis
from etc_gym.plants.spec import PlantSpec
from etc_gym.plants.task import TaskDefaults, default_initial_state

__all__ = ["Plant", "MAX_MANIFOLD_ORDER"]


def _columns(x: np.ndarray) -> list[np.ndarray]:
    """The components of ``x`` along its last axis."""
    return [x[..., i] for i in range(x.shape[-1])]


def _stack(outputs: tuple) -> np.ndarray:
    """Outputs of a kernel stacked on a new last axis (broadcast to a common shape)."""
    return np.stack(np.broadcast_arrays(*[np.asarray(o, dtype=float) for o in outputs]), axis=-1)


class Plant:
    """Numeric plant: the analysis plus fast functions on batched arrays of shape ``(..., n)``.

    :param spec: the symbolic model.
    :param task: the task defaults (check period, horizon, initial sets, reference sigma);
        ``TaskDefaults()`` if None.
    :param manifold_order: order of ``h^a`` used by default (``spec.manifold_order`` if None).
    :raises PlantError: if the task's initial sets do not fit the model, or the analysis fails.
    """

    def __init__(self, spec: PlantSpec, task: TaskDefaults | None = None, manifold_order: int | None = None) -> None:
        if not isinstance(spec, PlantSpec):
            raise InvalidTypeError(f"spec must be a PlantSpec, got {type(spec).__name__}")
        task = TaskDefaults() if task is None else task
        if not isinstance(task, TaskDefaults):
            raise InvalidTypeError(f"task must be a TaskDefaults, got {type(task).__name__}")
        task.check_against(spec)
        order = spec.manifold_order if manifold_order is None else int(manifold_order)
        self._assemble(spec, task, manifold_order, analyze(spec, order))

    @classmethod
    def assembled(
        cls, spec: PlantSpec, task: TaskDefaults, analysis: PlantAnalysis, source: Source, state_labels: tuple[str, ...]
    ) -> Plant:
        """The plant of ``spec`` at its default manifold order from its parts, made before and checked by the
        caller (:mod:`etc_gym.plants.snapshot`): the analysis and the kernels' generated source; no symbolic work."""
        plant = object.__new__(cls)
        plant._assemble(spec, task, None, analysis, source, state_labels)
        return plant

    def _assemble(
        self,
        spec: PlantSpec,
        task: TaskDefaults,
        manifold_order: int | None,
        analysis: PlantAnalysis,
        source: Source | None = None,
        state_labels: tuple[str, ...] | None = None,
    ) -> None:
        self.spec = spec
        self.task = task
        self._manifold_order_arg = manifold_order
        self.manifold_order = spec.manifold_order if manifold_order is None else int(manifold_order)
        self.analysis: PlantAnalysis = analysis
        self.n, self.m = analysis.B.shape
        self.k = self.analysis.k
        self.name = spec.name
        self.state_labels = state_labels or spec.state_labels or tuple(str(s) for s in spec.states)
        self.domain_low = np.array(spec.domain_low, dtype=float)
        self.domain_high = np.array(spec.domain_high, dtype=float)
        if spec.observation_bound is None:
            bound = 2.0 * np.maximum(np.abs(self.domain_low), np.abs(self.domain_high))
        else:
            bound = np.array(spec.observation_bound, dtype=float)
        if not np.all(np.isfinite(bound)) or np.any(bound < np.maximum(-self.domain_low, self.domain_high)):
            raise PlantError("observation_bound must be finite and contain the domain box")
        self.observation_bound = bound
        self.kernels = PlantKernels(spec, analysis, self.manifold_order, (self.domain_low, self.domain_high), source)
        """Generated component-wise functions (:class:`PlantKernels`) behind every method below."""

    def with_manifold_order(self, manifold_order: int | None) -> Plant:
        """The same plant with another default order of ``h^a`` (``self`` if it is the same or None).

        :raises ValueError: for an order that is not an integer of at least 2.
        """
        if manifold_order is None:
            return self
        order = integer(manifold_order, "manifold_order", minimum=2, maximum=MAX_MANIFOLD_ORDER, alternatives="None")
        if order == self.manifold_order:
            return self
        return Plant(self.spec, self.task, order)

    @property
    def fingerprint(self) -> str:
        """Identity of the model: the spec's content hash and the manifold order."""
        return f"{self.spec.fingerprint()}-order{self.manifold_order}"

    def same_model(self, other: Any) -> bool:
        """True when ``other`` is a :class:`Plant` with the same equations, analysis choices and order."""
        return isinstance(other, Plant) and (other is self or other.fingerprint == self.fingerprint)

    # -- equations ---------------------------------------------------------------------------
    def vector_field(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, u)`` for ``x`` of shape ``(..., n)`` and ``u`` of shape ``(..., m)``."""
        return _stack(
            self.kernels.vector_field(*_columns(np.asarray(x, dtype=float)), *_columns(np.asarray(u, dtype=float)))
        )

    def control(self, x: np.ndarray) -> np.ndarray:
        """The fixed controller ``u = K(x)``, shape ``(..., m)``."""
        return _stack(self.kernels.control(*_columns(np.asarray(x, dtype=float))))

    # -- coordinates -------------------------------------------------------------------------
    def to_yv(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(y, v)`` with ``(y; v) = M^{-1} x``; shapes ``(..., k)`` and ``(..., n - k)``."""
        s = _stack(self.kernels.to_yv(*_columns(np.asarray(x, dtype=float))))
        return s[..., : self.k], s[..., self.k :]

    def from_yv(self, y: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``x = M (y; v)``."""
        s = np.concatenate([np.asarray(y, dtype=float), np.asarray(v, dtype=float)], axis=-1)
        return _stack(self.kernels.from_yv(*_columns(s)))

    def _resolve_order(self, order: int | None | str) -> int | None:
        if order == "default":
            order = None if self.analysis.has_exact_manifold else self.manifold_order
        if order is None and not self.analysis.has_exact_manifold:
            order = self.manifold_order
        return None if order is None else integer(order, "manifold order", minimum=1, alternatives="None or 'default'")

    def manifold(self, y: np.ndarray, order: int | None | str = "default") -> np.ndarray:
        """``h(y)``: ``order=None`` gives the exact manifold (if known, else the default order),
        an integer gives ``h^a`` of that order, ``"default"`` the plant's default choice (exact
        where known, else order ``manifold_order``)."""
        kernel = self.kernels.for_order(self._resolve_order(order))[0]
        return _stack(kernel(*_columns(np.asarray(y, dtype=float))))

    def to_yw(self, x: np.ndarray, order: int | None | str = "default") -> tuple[np.ndarray, np.ndarray]:
        """``(y, w)`` with ``w = v - h(y)`` for the chosen manifold."""
        kernel = self.kernels.for_order(self._resolve_order(order))[1]
        s = _stack(kernel(*_columns(np.asarray(x, dtype=float))))
        return s[..., : self.k], s[..., self.k :]

    def lyapunov(self, x: np.ndarray, order: int | None | str = "default") -> np.ndarray:
        """The certified Lyapunov function ``V = |y| + sqrt(w' P w)`` (eq. ``lyap_prop2``), shape ``(...)``."""
        kernel = self.kernels.for_order(self._resolve_order(order))[2]
        return np.asarray(kernel(*_columns(np.asarray(x, dtype=float)))[0], dtype=float)

    def in_domain(self, x: np.ndarray) -> np.ndarray:
        """True where ``x`` is finite and inside the plant's domain (shape ``(...)``)."""
        with np.errstate(all="ignore"):
            return np.asarray(self.kernels.inside(*_columns(np.asarray(x, dtype=float)))[0], dtype=bool)

    # -- theory numbers ------------------------------------------------------------------------
    @property
    def reduced_exponent(self) -> int:
        """Exponent ``p`` of the reduced dynamics ``y' = c y^p + ...``."""
        return self.analysis.reduced_exponent

    @cached_property
    def sigma_bound_sigma_sf(self) -> float:
        """Admissible ``sigma`` of eq. ``sigma_sf`` with the task's ``s_f``."""
        return self.analysis.sigma_bound_sigma_sf(self.task.s_f)

    @cached_property
    def sigma_bound_trig_4_simple(self) -> float:
        """Admissible ``sigma`` of eq. ``trig_4_simple``."""
        return self.analysis.sigma_bound_trig_4_simple()

    @property
    def reference_sigma(self) -> float:
        """The threshold of the paper's rules used by default (task's value, else the ``sigma_sf`` bound)."""
        sigma = self.task.reference_sigma
        return float(sigma) if sigma is not None else self.sigma_bound_sigma_sf

    # -- initial states ------------------------------------------------------------------------
    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """One random initial state from the task's distribution."""
        sampler = self.task.sample_initial_state
        if sampler is None:
            return default_initial_state(self.spec, rng)
        return np.asarray(sampler(rng), dtype=float)

    def initial_set(self, name: str = "reference") -> np.ndarray:
        """The initial set called ``name`` (``"reference"``: the task's reference set), ``(N, n)``.

        :raises ValueError: for an unknown set name, listing the known ones.
        """
        sets = self.task.initial_sets
        if name == "reference" and name not in sets and self.task.reference_set in sets:
            name = self.task.reference_set
        if name not in sets:
            raise InvalidInputError(f"unknown initial set {name!r} for plant {self.name!r}; known sets: {sorted(sets)}")
        return np.array(sets[name], dtype=float)

    # -- derived functions (generated once, on demand) -----------------------------------------
    def manifold_jacobian(self, y: np.ndarray, order: int | None | str = "default") -> np.ndarray:
        """``Dh(y)`` of the chosen manifold, differentiated symbolically; shape ``(..., n - k, k)``."""
        resolved = self._resolve_order(order)
        fn = self._jacobians.get(resolved)
        if fn is None:
            jac = self.analysis.manifold(resolved).jacobian(sp.Matrix(self.analysis.y_symbols))
            fn = self._jacobians[resolved] = sp.lambdify(self.analysis.y_symbols, jac.tolist(), modules="numpy")
        y = np.asarray(y, dtype=float)
        out = fn(*np.moveaxis(y, -1, 0))
        shape = y.shape[:-1]
        return np.array(
            [[np.broadcast_to(np.asarray(entry, dtype=float), shape) for entry in row] for row in out]
        ).transpose(*range(2, 2 + len(shape)), 0, 1)

    @cached_property
    def _jacobians(self) -> dict[int | None, Callable[..., Any]]:
        return {}

    @cached_property
    def scalar_vector_field(self) -> Callable[..., list[float]]:
        """``f(x, u)`` compiled for one state with the ``math`` module: ``f(*x, *u) -> list``.

        Adaptive solvers call it with scalars, where the batched :meth:`vector_field` costs more
        in array overhead than in arithmetic.
        """
        spec = self.spec
        return sp.lambdify([*spec.states, *spec.inputs], list(spec.vector_field), modules="math", cse=True)

    def integrating(self, spec: PlantSpec) -> Plant:
        """A plant that integrates ``spec``'s equations with this plant's analysis: the *true*
        plant of a model mismatch (``spec`` from :meth:`PlantSpec.with_parameters`).

        Only its integration kernels (``vector_field``, ``substep``) are ``spec``'s; its
        coordinates, manifold and ``P`` are this plant's, since the controller, the rules and the
        theory keep the nominal model.  ``spec``'s own analysis is never run, so a mismatch under
        which the nominal controller no longer stabilises the linearisation (the MIP at +10 %)
        can still be simulated.

        :raises ValueError: if ``spec`` has other states or inputs than this plant.
        """
        if not isinstance(spec, PlantSpec):
            raise InvalidTypeError(f"spec must be a PlantSpec, got {type(spec).__name__}")
        if tuple(spec.states) != tuple(self.spec.states) or tuple(spec.inputs) != tuple(self.spec.inputs):
            raise InvalidInputError("the integrated model must have the plant's states and inputs")
        if spec == self.spec:
            return self
        twin = object.__new__(Plant)
        twin.__dict__.update(self.__dict__)
        twin.spec = spec
        twin.__dict__["_nominal"] = self  # read by __reduce__
        twin.kernels = PlantKernels(spec, self.analysis, self.manifold_order, (self.domain_low, self.domain_high))
        return twin

    # -- value semantics -------------------------------------------------------------------------
    def __reduce__(self) -> tuple[Callable[..., Plant], tuple[Any, ...]]:
        # The generated functions do not pickle: a plant travels as its spec and task.
        nominal = self.__dict__.get("_nominal")
        if nominal is not None:  # the true plant of a mismatch: its nominal plant and equations
            return (_integrating, (nominal, self.spec))
        by_name = self.__dict__.get("_by_name")
        if by_name is not None:  # a built-in plant of the registry: by name (its snapshot on the other side)
            return by_name
        return (Plant, (self.spec, self.task, self._manifold_order_arg))

    def pickle_by_name(self, rebuild: Callable[[str], Plant], name: str) -> None:
        """Make this plant pickle as the call ``rebuild(name)``: how the registry sends a built-in
        plant (:func:`etc_gym.plants.registry.get_plant`; the other process builds it from its snapshot)."""
        self.__dict__["_by_name"] = (rebuild, (name,))

    def __copy__(self) -> Plant:
        return self  # immutable

    def __deepcopy__(self, memo: dict[int, Any]) -> Plant:
        return self  # immutable (gymnasium.make deep-copies an id's kwargs)

    def __repr__(self) -> str:
        return f"Plant({self.name!r}, n={self.n}, m={self.m}, k={self.k}, manifold_order={self.manifold_order})"


def _integrating(nominal: Plant, spec: PlantSpec) -> Plant:
    """Unpickle :meth:`Plant.integrating`."""
    return nominal.integrating(spec)
