"""Numeric plant: fast functions on batched arrays, generated from a :class:`PlantSpec`.

Every environment, triggering rule and evaluator calls these functions; the equations exist only
in the symbolic spec they were generated from (:mod:`etc_gym.plants.symbolic`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import cached_property
from typing import Any

import numpy as np
import sympy as sp
from sympy.printing.numpy import NumPyPrinter
from sympy.printing.precedence import precedence

from etc_gym.plants.symbolic import PlantError, PlantSpec, analyze

__all__ = ["Plant", "PlantKernels", "Kernel", "build_plant"]


class _KernelPrinter(NumPyPrinter):
    """Python source for one expression that evaluates identically on floats and numpy arrays.

    Only ``+ - * /``, ``abs`` and calls of names resolved at compile time appear: integer powers
    are written as products (``y**3`` -> ``y*y*y``), so a Python float and a float64 array element
    go through the same correctly rounded operations; every other function is a numpy ufunc in
    both modes (``sqrt`` is ``math.sqrt`` on floats: both are correctly rounded).  Constants are
    printed as exact ``repr`` of their double.
    """

    def __init__(self) -> None:
        super().__init__({"fully_qualified_modules": True})
        self.names: set[str] = set()

    def _module_format(self, fqn: str, register: bool = True) -> str:
        name = "_" + fqn.replace(".", "_")
        self.names.add(fqn)
        return name

    def _print_Float(self, expr: sp.Float) -> str:
        value = float(expr)
        if not math.isfinite(value):
            return f"float('{value}')"
        return repr(value) if value >= 0 else f"({value!r})"

    def _print_Rational(self, expr: sp.Rational) -> str:
        return self._print_Float(sp.Float(expr, 30))

    def _print_Integer(self, expr: sp.Integer) -> str:
        return str(int(expr)) if expr >= 0 else f"({int(expr)})"

    def _print_Pow(self, expr: sp.Pow, rational: bool = False) -> str:
        base, exp = expr.base, expr.exp
        b = self.parenthesize(base, precedence(expr), strict=False)
        if exp.is_Integer:
            k = int(exp)
            if k == 0:
                return "1.0"
            product = b if abs(k) == 1 else "(" + "*".join([b] * abs(k)) + ")"
            return product if k > 0 else f"(1.0/{product})"
        if exp == sp.S.Half:
            return f"{self._module_format('numpy.sqrt')}({self._print(base)})"
        if exp == -sp.S.Half:
            return f"(1.0/{self._module_format('numpy.sqrt')}({self._print(base)}))"
        return f"{self._module_format('numpy.power')}({self._print(base)}, {self._print(sp.Float(exp, 30))})"


def _resolve(fqn: str, scalar: bool) -> Any:
    """The object a printed name stands for (``numpy.sqrt`` is ``math.sqrt`` on floats)."""
    if scalar and fqn == "numpy.sqrt":
        return math.sqrt
    obj: Any = {"numpy": np, "math": math}[fqn.split(".")[0]]
    for part in fqn.split(".")[1:]:
        obj = getattr(obj, part)
    return obj


def _lincomb(row: np.ndarray, names: list[str]) -> str:
    """``sum_j row[j] * names[j]`` as source, zero terms left out (``0.0`` if all are zero)."""
    terms = []
    for coef, name in zip(row.tolist(), names):
        if coef == 0.0:
            continue
        if coef == 1.0:
            terms.append(name)
        elif coef == -1.0:
            terms.append(f"(-{name})")
        else:
            terms.append(f"{coef!r}*{name}" if coef > 0 else f"({coef!r})*{name}")
    return " + ".join(terms) if terms else "0.0"


def _norm(names: list[str]) -> str:
    """Euclidean norm of the named values as source (``abs`` for one value)."""
    if len(names) == 1:
        return f"abs({names[0]})"
    return "_numpy_sqrt(" + " + ".join(f"{v}*{v}" for v in names) + ")"


def _power(name: str, k: int) -> str:
    return "(" + "*".join([name] * k) + ")" if k > 1 else name


class _Source:
    """Accumulates generated functions; compiled for arrays and for floats from the same text."""

    def __init__(self) -> None:
        self.printer = _KernelPrinter()
        self.lines: list[str] = []

    def expression_function(self, name: str, args: list[str], exprs: list[sp.Expr], symbols: list[sp.Symbol]) -> None:
        """``def name(*args)`` returning ``exprs`` (in ``symbols`` = ``args``), with common subexpressions."""
        rename = {s: sp.Symbol(a) for s, a in zip(symbols, args)}
        exprs = [sp.sympify(e).xreplace(rename) for e in exprs]
        replacements, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("_c"), order="none")
        self.lines.append(f"def {name}({', '.join(args)}):")
        for sym, value in replacements:
            self.lines.append(f"    {sym} = {self.printer.doprint(value)}")
        outs = []
        for e in reduced:
            if e.free_symbols:
                outs.append(self.printer.doprint(e))
            else:  # a constant output still has the inputs' shape
                outs.append(f"_const({args[0]}, {float(e)!r})")
        self.lines.append(f"    return ({', '.join(outs)},)")
        self.lines.append("")

    def raw(self, text: str) -> None:
        self.lines.extend(text.splitlines())
        self.lines.append("")

    def compile(self, scalar: bool, namespace: dict[str, Any] | None = None) -> dict[str, Any]:
        """Execute the source with array (``scalar=False``) or float semantics; the function table."""
        ns: dict[str, Any] = dict(namespace or {})
        for fqn in self.printer.names | {"numpy.sqrt"}:
            ns["_" + fqn.replace(".", "_")] = _resolve(fqn, scalar)
        ns["_const"] = _const_scalar if scalar else _const_array
        exec(compile("\n".join(self.lines), f"<etc_gym kernels {'float' if scalar else 'array'}>", "exec"), ns)
        return ns


def _const_scalar(_ref: Any, value: float) -> float:
    return value


def _const_array(ref: Any, value: float) -> np.ndarray:
    return np.full(np.shape(ref), value)


class Kernel:
    """One generated function of component values, callable on arrays or (fast) on floats.

    ``kernel(*columns)`` evaluates it on arrays of any common shape and returns a tuple of
    outputs.  :meth:`rows` is the hot path of the environments: inputs ``(B, k)`` arrays and
    scalars, outputs ``(B,)`` arrays; for ``B == 1`` it evaluates on Python floats (the same
    source text, so bit-for-bit the same values as the array path), falling back to arrays when
    floats raise (division by zero).
    """

    def __init__(self, name: str, array_fn: Callable[..., tuple], scalar_fn: Callable[..., tuple], n_out: int) -> None:
        self.name = name
        self.array_fn = array_fn
        self.scalar_fn = scalar_fn
        self.n_out = n_out

    def __call__(self, *columns: Any) -> tuple:
        return self.array_fn(*columns)

    def rows(self, arrays: tuple[np.ndarray, ...], scalars: tuple[float, ...] = ()) -> Sequence[np.ndarray]:
        """Evaluate on the columns of ``(B, k)`` arrays (and scalars).

        :returns: ``n_out`` arrays of shape ``(B,)`` (a list, or for ``B == 1`` the rows of one
            ``(n_out, 1)`` float array; either way ``out[i]`` and ``out[i:j]`` work).
        """
        if arrays[0].shape[0] == 1:
            args: list[Any] = []
            for a in arrays:
                args += a.ravel().tolist()
            try:
                out = self.scalar_fn(*args, *scalars)
            except (ArithmeticError, ValueError, TypeError):
                pass  # e.g. a division by zero: numpy gives inf/nan, as for any other batch size
            else:
                return np.array(out, dtype=float).reshape(self.n_out, 1)
        columns: list[np.ndarray] = []
        for a in arrays:
            columns += list(a.T)
        return list(self.array_fn(*columns, *scalars))


class PlantKernels:
    """The generated component-wise functions of one plant (used by the simulator and the core).

    Names of inputs: states ``x0..x{n-1}``, held states ``z0..``, inputs ``u0..``, coordinates
    ``y0..``, ``v0..``, ``w0..``.  Functions (each a :class:`Kernel`):

    * ``vector_field(x, u) -> f``; ``control(x) -> u``; ``to_yv(x) -> (y, v)``; ``from_yv(y, v) -> x``;
    * ``to_yw(x) -> (y, w)`` (default manifold); ``lyapunov(x) -> (V,)``; ``inside(x) -> (ok,)``;
    * ``substep(x, u, h) -> (x_new, inside(x_new), h/2 (|x|^2 + |x_new|^2))``: one RK4 step with
      ``u`` held, its domain check and the trapezoidal state-cost increment;
    * ``diagnostics(x, z) -> (V, |z - x|, |e_v|, |w| + |y|^(p+1), |(y; w)|)`` with ``z`` the held state.
    """

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        spec, analysis = plant.spec, plant.analysis
        n, m, k = plant.n, plant.m, plant.k
        self._x = [f"x{i}" for i in range(n)]
        self._z = [f"z{i}" for i in range(n)]
        self._u = [f"u{i}" for i in range(m)]
        self._y = [f"y{i}" for i in range(k)]
        self._v = [f"v{i}" for i in range(n - k)]
        self._w = [f"w{i}" for i in range(n - k)]
        xs, zs, us, ys, vs, ws = self._x, self._z, self._u, self._y, self._v, self._w
        src = _Source()
        src.expression_function("_f", xs + us, list(spec.vector_field), [*spec.states, *spec.inputs])
        src.expression_function("_control", xs, list(spec.controller), list(spec.states))
        m_inv, m_mat = analysis.M_inv, analysis.M
        src.raw(
            f"def _to_yv({', '.join(xs)}):\n"
            + "".join(f"    {c} = {_lincomb(m_inv[i], xs)}\n" for i, c in enumerate(ys + vs))
            + f"    return ({', '.join(ys + vs)},)"
        )
        src.raw(
            f"def _from_yv({', '.join(ys + vs)}):\n    return ("
            + ", ".join(_lincomb(m_mat[i], ys + vs) for i in range(n))
            + ",)"
        )
        self._src = src
        self._manifold_names: dict[Any, str] = {}
        default = plant._resolve_order("default")
        self._manifold_function(default)
        h_default = self._manifold_names[default]
        r = plant._p_sqrt
        p1 = plant.reduced_exponent + 1
        src.raw(
            f"def _to_yw({', '.join(xs)}):\n"
            f"    {', '.join(ys + vs)}, = _to_yv({', '.join(xs)})\n"
            f"    h = {h_default}({', '.join(ys)})\n"
            + "".join(f"    {w} = {v} - h[{j}]\n" for j, (v, w) in enumerate(zip(vs, ws)))
            + f"    return ({', '.join(ys + ws)},)"
        )
        src.raw(
            f"def _lyapunov_yw({', '.join(ys + ws)}):\n"
            f"    ny = {_norm(ys)}\n"
            + "".join(f"    r{i} = {_lincomb(r[i], ws)}\n" for i in range(n - k))
            + f"    return ny + {_norm([f'r{i}' for i in range(n - k)])}, ny"
        )
        src.raw(f"def _lyapunov({', '.join(xs)}):\n    return (_lyapunov_yw(*_to_yw({', '.join(xs)}))[0],)")
        checks = []
        for i, x in enumerate(xs):
            lo, hi = float(plant.domain_low[i]), float(plant.domain_high[i])
            if math.isfinite(hi) and lo == -hi:
                checks.append(f"(abs({x}) < {hi!r})")  # a symmetric box: one comparison (NaN fails it)
                continue
            if math.isfinite(lo):
                checks.append(f"({x} > {lo!r})")
            if math.isfinite(hi):
                checks.append(f"({x} < {hi!r})")
            if not (math.isfinite(lo) and math.isfinite(hi)):
                checks.append(f"({x} - {x} == 0.0)")
        inside = f"def _inside({', '.join(xs)}):\n    ok = {' & '.join(checks)}\n"
        if spec.yw_domain is not None:
            inside += (
                f"    {', '.join(ys + ws)}, = _to_yw({', '.join(xs)})\n"
                f"    ok = ok & ({_norm(ys)} <= {float(spec.yw_domain[0])!r}) & ({_norm(ws)} <= {float(spec.yw_domain[1])!r})\n"
            )
        src.raw(inside + "    return (ok,)")
        args = ", ".join(xs + us)

        def stage(j: int, scale: str, prev: int) -> str:
            shifted = ", ".join(f"{x} + {scale}*k{prev}_{i}" for i, x in enumerate(xs))
            return f"    {', '.join(f'k{j}_{i}' for i in range(n))}, = _f({shifted}, {', '.join(us)})\n"

        src.raw(
            f"def _substep({args}, h):\n"
            "    hh = 0.5*h\n"
            f"    {', '.join(f'k1_{i}' for i in range(n))}, = _f({args})\n"
            + stage(2, "hh", 1)
            + stage(3, "hh", 2)
            + stage(4, "h", 3)
            + "    h6 = h/6.0\n"
            + "".join(f"    n{i} = {x} + h6*(k1_{i} + 2.0*(k2_{i} + k3_{i}) + k4_{i})\n" for i, x in enumerate(xs))
            + f"    ok, = _inside({', '.join(f'n{i}' for i in range(n))})\n"
            + f"    inc = hh*(({' + '.join(f'{x}*{x}' for x in xs)}) + ({' + '.join(f'n{i}*n{i}' for i in range(n))}))\n"
            + f"    return ({', '.join(f'n{i}' for i in range(n))}, ok, inc)"
        )
        es = [f"e{i}" for i in range(n)]
        src.raw(
            f"def _diagnostics({', '.join(xs + zs)}):\n"
            f"    {', '.join(ys + ws)}, = _to_yw({', '.join(xs)})\n"
            f"    V, ny = _lyapunov_yw({', '.join(ys + ws)})\n"
            f"    nw = {_norm(ws)}\n"
            + "".join(f"    {e} = {z} - {x}\n" for e, z, x in zip(es, zs, xs))
            + "".join(f"    d{j} = {_lincomb(m_inv[k + j], es)}\n" for j in range(n - k))
            + f"    return (V, {_norm(es)}, {_norm([f'd{j}' for j in range(n - k)])}, nw + {_power('ny', p1)},"
            " _numpy_sqrt(ny*ny + nw*nw))"
        )
        self._compile()
        self.vector_field = self._kernel("_f", n)
        self.control = self._kernel("_control", m)
        self.to_yv = self._kernel("_to_yv", n)
        self.from_yv = self._kernel("_from_yv", n)
        self.to_yw = self._kernel("_to_yw", n)
        self.lyapunov = self._kernel("_lyapunov", 1)
        self.inside = self._kernel("_inside", 1)
        self.substep = self._kernel("_substep", n + 2)
        self.diagnostics = self._kernel("_diagnostics", 5)
        self._order_kernels: dict[Any, tuple[Kernel, Kernel, Kernel]] = {}

    def _compile(self) -> None:
        self._array_ns = self._src.compile(scalar=False)
        self._scalar_ns = self._src.compile(scalar=True)

    def _kernel(self, name: str, n_out: int) -> Kernel:
        return Kernel(name, self._array_ns[name], self._scalar_ns[name], n_out)

    def _manifold_function(self, order: int | None) -> None:
        if order in self._manifold_names:
            return
        name = "_manifold_exact" if order is None else f"_manifold_{order}"
        plant = self.plant
        if order is not None and order > plant.analysis.series.order:
            expr = analyze(plant.spec, int(order)).manifold(order)
        else:
            expr = plant.analysis.manifold(order)
        self._src.expression_function(name, self._y, list(expr), list(plant.analysis.y_symbols))
        self._manifold_names[order] = name

    def for_order(self, order: int | None) -> tuple[Kernel, Kernel, Kernel]:
        """``(manifold(y), to_yw(x), lyapunov(x))`` for manifold ``order`` (``None``: exact), generated on demand."""
        if order not in self._order_kernels:
            if order == self.plant._resolve_order("default"):
                h = self._manifold_names[order]
                self._order_kernels[order] = (self._kernel(h, self.plant.n - self.plant.k), self.to_yw, self.lyapunov)
            else:
                self._manifold_function(order)
                h = self._manifold_names[order]
                tag = "exact" if order is None else str(order)
                xs, ys, vs, ws = self._x, self._y, self._v, self._w
                self._src.raw(
                    f"def _to_yw_{tag}({', '.join(xs)}):\n"
                    f"    {', '.join(ys + vs)}, = _to_yv({', '.join(xs)})\n"
                    f"    h = {h}({', '.join(ys)})\n"
                    + "".join(f"    {w} = {v} - h[{j}]\n" for j, (v, w) in enumerate(zip(vs, ws)))
                    + f"    return ({', '.join(ys + ws)},)\n\n"
                    f"def _lyapunov_{tag}({', '.join(xs)}):\n"
                    f"    return (_lyapunov_yw(*_to_yw_{tag}({', '.join(xs)}))[0],)"
                )
                self._compile()
                n, k = self.plant.n, self.plant.k
                self._order_kernels[order] = (
                    self._kernel(h, n - k),
                    self._kernel(f"_to_yw_{tag}", n),
                    self._kernel(f"_lyapunov_{tag}", 1),
                )
        return self._order_kernels[order]


def _columns(x: np.ndarray) -> list[np.ndarray]:
    """The components of ``x`` along its last axis."""
    return [x[..., i] for i in range(x.shape[-1])]


def _stack(outputs: tuple) -> np.ndarray:
    """Outputs of a kernel stacked on a new last axis (broadcast to a common shape)."""
    return np.stack(np.broadcast_arrays(*[np.asarray(o, dtype=float) for o in outputs]), axis=-1)


class Plant:
    """Numeric plant: the analysis plus fast functions on batched arrays of shape ``(..., n)``.

    Every environment, triggering rule and evaluator calls these functions; the equations exist
    only in the :class:`PlantSpec` they were generated from.

    :param spec: the symbolic plant.
    :param manifold_order: order of ``h^a`` used by default (``spec.manifold_order`` if None).
    """

    def __init__(self, spec: PlantSpec, manifold_order: int | None = None) -> None:
        self.spec = spec
        self.manifold_order = spec.manifold_order if manifold_order is None else int(manifold_order)
        self._manifold_order_arg = manifold_order
        self.analysis = analyze(spec, self.manifold_order)
        self.n = len(spec.states)
        self.m = len(spec.inputs)
        self.k = self.analysis.k
        self.name = spec.name
        self.state_labels = spec.state_labels or tuple(str(s) for s in spec.states)
        self.domain_low = np.array(spec.domain_low, dtype=float)
        self.domain_high = np.array(spec.domain_high, dtype=float)
        if spec.observation_bound is None:
            bound = 2.0 * np.maximum(np.abs(self.domain_low), np.abs(self.domain_high))
        else:
            bound = np.array(spec.observation_bound, dtype=float)
        if not np.all(np.isfinite(bound)) or np.any(bound < np.maximum(-self.domain_low, self.domain_high)):
            raise PlantError("observation_bound must be finite and contain the domain box")
        self.observation_bound = bound
        self._p_sqrt = np.linalg.cholesky(self.analysis.P).T  # P = R^T R, sqrt(w'Pw) = |R w|
        self.kernels = PlantKernels(self)
        """Generated component-wise functions (:class:`PlantKernels`) behind every method below."""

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
            order = None if self.analysis.exact_manifold is not None else self.manifold_order
        if order is None and self.analysis.exact_manifold is None:
            order = self.manifold_order
        if order is not None and (isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1):
            raise ValueError(f"manifold order must be None, 'default' or a positive integer, got {order!r}")
        return None if order is None else int(order)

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
        """Admissible ``sigma`` of eq. ``sigma_sf`` with the plant's ``s_f``."""
        return self.analysis.sigma_bound_sigma_sf(self.spec.s_f)

    @cached_property
    def sigma_bound_trig_4_simple(self) -> float:
        """Admissible ``sigma`` of eq. ``trig_4_simple``."""
        return self.analysis.sigma_bound_trig_4_simple()

    @property
    def paper_sigma(self) -> float:
        """The threshold the paper uses (falls back to the computed ``sigma_sf`` bound)."""
        return self.spec.paper_sigma if self.spec.paper_sigma is not None else self.sigma_bound_sigma_sf

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """One random initial state from the plant's documented distribution."""
        if self.spec.sample_initial_state is None:
            direction = rng.normal(size=self.n)
            direction /= np.linalg.norm(direction)
            return 0.25 * np.minimum(-self.domain_low, self.domain_high) * direction * rng.uniform(0.2, 1.0)
        return np.asarray(self.spec.sample_initial_state(rng), dtype=float)

    def __reduce__(self):
        # Generated functions do not pickle; a plant is rebuilt from its registered name.
        from etc_gym.plants import get_plant

        return (get_plant, (self.name, self._manifold_order_arg))

    def __repr__(self) -> str:
        return f"Plant({self.name!r}, n={self.n}, m={self.m}, k={self.k}, manifold_order={self.manifold_order})"


_PLANT_CACHE: dict[tuple[str, int | None, str], Plant] = {}


def build_plant(spec: PlantSpec, manifold_order: int | None = None) -> Plant:
    """A :class:`Plant` for ``spec`` (memoized per spec and order)."""
    # The equations' hash plus every environment fact: two specs with the same equations but
    # different domains or defaults are different plants.
    facts = (
        spec.domain_low, spec.domain_high, spec.yw_domain, spec.observation_bound, spec.s_f,
        spec.paper_sigma, spec.manifold_order, spec.dt, spec.horizon, id(spec.sample_initial_state),
    )
    key = (spec.fingerprint(), manifold_order, repr(facts))
    if key not in _PLANT_CACHE:
        _PLANT_CACHE[key] = Plant(spec, manifold_order)
    return _PLANT_CACHE[key]
