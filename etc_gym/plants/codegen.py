"""Code generation: Python source for a plant's functions from its sympy expressions.

The same source text is compiled twice, for numpy arrays and for Python floats, so a batch of one
can be evaluated on floats (fast) with bit-for-bit the same values as the array path.
:class:`Kernel` is one generated function with both compiled forms.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.errors import InvalidInputError

__all__ = [
    "FUNCTION_CHOICES",
    "MAX_GENERATED_OPERATIONS",
    "Kernel",
    "check_generated_size",
    "generated_size",
    "Source",
    "forced_function_choice",
    "lincomb",
    "norm_source",
    "numpy_function",
    "power_source",
    "probed_choice",
    "scalar_function",
]


@functools.lru_cache(maxsize=1)
def _printer_class() -> type:
    """:class:`_KernelPrinter`, defined on first use (it subclasses sympy's printer)."""
    from sympy.printing.numpy import NumPyPrinter
    from sympy.printing.precedence import precedence

    class _KernelPrinter(NumPyPrinter):
        """Python source for one expression that evaluates identically on floats and numpy arrays.

        Only ``+ - * /``, ``abs`` and calls of names resolved at compile time appear: integer powers
        are written as products (``y**3`` -> ``y*y*y``), so a Python float and a float64 array element
        go through the same correctly rounded operations; every other function is a numpy ufunc in
        both modes (on floats :func:`scalar_function`: ``math.sqrt``, correctly rounded as numpy's, and
        ``math`` counterparts only where they agree with numpy bit for bit).  Constants are
        printed as exact ``repr`` of their double.
        """

        def __init__(self, names: set[str]) -> None:
            super().__init__({"fully_qualified_modules": True})
            self.names = names  # the printed functions, collected into the source's set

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

    return _KernelPrinter


# numpy functions with a ``math`` counterpart, and where to compare them: (counterpart, low, high).
_MATH_EQUIVALENTS: dict[str, tuple[Callable[[float], float], float, float]] = {
    "numpy.sin": (math.sin, -8.0, 8.0),
    "numpy.cos": (math.cos, -8.0, 8.0),
    "numpy.tan": (math.tan, -1.5, 1.5),
    "numpy.exp": (math.exp, -30.0, 30.0),
    "numpy.log": (math.log, 1e-6, 1e6),
    "numpy.tanh": (math.tanh, -5.0, 5.0),
    "numpy.sinh": (math.sinh, -5.0, 5.0),
    "numpy.cosh": (math.cosh, -5.0, 5.0),
    "numpy.arctanh": (math.atanh, -0.999, 0.999),
    "numpy.arctan": (math.atan, -50.0, 50.0),
    "numpy.arcsin": (math.asin, -1.0, 1.0),
    "numpy.arccos": (math.acos, -1.0, 1.0),
}

FUNCTION_CHOICES = ("probe", "libm", "numpy")
"""How the generated kernels evaluate a transcendental function (``numpy.sin``, ``numpy.arctanh``, ...).

* ``"libm"``: the C library's function everywhere: ``math`` on floats, numpy's ufunc on arrays
  (the same values where numpy's loop calls libm), numba's libm call under the JIT;
* ``"numpy"``: numpy's ufunc everywhere (on floats called on the Python float, under the JIT
  evaluated by numpy between the compiled passes, :mod:`etc_gym.envs.jit`);
* ``"probe"`` (the default): ``"libm"`` where numpy's ufunc gives libm's values bit for bit on
  4096 points of the function's domain, ``"numpy"`` elsewhere.  Which one that is depends on the
  machine: numpy's SIMD loops (SVML on CPUs with AVX-512: ``arctanh``, ``log10``, ...) may differ
  from libm in the last ulp, while on other CPUs the same loops call libm.

Both outcomes give the same step on floats, on arrays and under the JIT up to the last bit of
those functions; the tests force each (:func:`forced_function_choice`) on every machine.
"""
Forced = str | tuple[tuple[str, str], ...] | None  # None: the probe
_forced_choice: Forced = None
_PROBED: dict[str, str] = {}


@contextlib.contextmanager
def forced_function_choice(choice: str | Mapping[str, str]) -> Iterator[None]:
    """Generate the kernels of plants built inside the block with ``choice`` for every function.

    For tests and for comparing the outcomes of the probe on one machine: ``"libm"`` makes the
    array path evaluate the C library's function too (element by element: slow, but the values a
    machine whose numpy calls libm computes), ``"numpy"`` makes floats and the JIT use numpy's
    ufunc (the values a machine with numpy's SIMD loops computes).  A mapping forces some
    functions (``{"numpy.arctanh": "numpy"}``: a machine whose numpy has a SIMD ``arctanh`` and
    calls libm for the others); the functions it leaves out are ``"libm"``.  Plants built before
    or after the block keep the probe's choice; a plant keeps its choice for its lifetime, and
    so do its copies (:attr:`Source.forced_choice`).

    :raises ValueError: for a choice not in :data:`FUNCTION_CHOICES` (or, in a mapping, not
        ``"libm"`` or ``"numpy"``).
    """
    global _forced_choice
    forced: Forced
    if isinstance(choice, str):
        if choice not in FUNCTION_CHOICES:
            raise InvalidInputError(f"function choice must be one of {FUNCTION_CHOICES}, got {choice!r}")
        forced = None if choice == "probe" else choice
    else:
        bad = {k: v for k, v in dict(choice).items() if v not in ("libm", "numpy")}
        if bad:
            raise InvalidInputError(f"a forced function choice must be 'libm' or 'numpy', got {bad}")
        forced = tuple(sorted(dict(choice).items()))
    previous, _forced_choice = _forced_choice, forced
    try:
        yield
    finally:
        _forced_choice = previous


def probed_choice(fqn: str) -> str:
    """``"libm"`` if numpy's ``fqn`` equals its ``math`` counterpart bit for bit on 4096 points of
    its domain on this machine, else ``"numpy"`` (also for functions without a counterpart).  The
    check runs once per function and process."""
    if fqn not in _MATH_EQUIVALENTS:
        return "numpy"
    if fqn not in _PROBED:
        counterpart, low, high = _MATH_EQUIVALENTS[fqn]
        sample = np.random.default_rng(12345).uniform(low, high, 4096)
        with np.errstate(all="ignore"):
            reference = numpy_function(fqn)(sample)
        try:
            same = np.array_equal(np.array([counterpart(v) for v in sample.tolist()]), reference)
        except (ValueError, OverflowError):
            same = False
        _PROBED[fqn] = "libm" if same else "numpy"
    return _PROBED[fqn]


def _float_of(fn: Any) -> Callable[[float], float]:
    """``fn`` (a numpy ufunc) returning a Python float: later float arithmetic stays fast."""

    def call(value: float) -> float:
        return float(fn(value))

    call.numpy = True  # type: ignore[attr-defined]
    return call


def _libm_on_arrays(counterpart: Callable[[float], float], ufunc: Any) -> Callable[[Any], Any]:
    """``counterpart`` element by element on arrays (numpy's value where it raises: NaN or inf)."""

    def one(value: float) -> float:
        try:
            return counterpart(value)
        except (ValueError, OverflowError):
            with np.errstate(all="ignore"):
                return float(ufunc(value))

    vectorized = np.frompyfunc(one, 1, 1)

    def call(values: Any) -> Any:
        out = vectorized(np.asarray(values, dtype=float))
        return np.asarray(out, dtype=float) if isinstance(out, np.ndarray) else float(out)

    return call


def numpy_function(fqn: str) -> Any:
    """The numpy (or ``math``) object of a printed name, e.g. ``np.arctanh`` for ``"numpy.arctanh"``
    (what numba compiles: a libm call for a transcendental ufunc)."""
    obj: Any = {"numpy": np, "math": math}[fqn.split(".")[0]]
    for part in fqn.split(".")[1:]:
        obj = getattr(obj, part)
    return obj


def _choice_for(fqn: str, forced: Forced) -> str:
    if fqn not in _MATH_EQUIVALENTS:
        return "numpy"
    if forced is None:
        return probed_choice(fqn)
    return forced if isinstance(forced, str) else dict(forced).get(fqn, "libm")


def _function_object(fqn: str, scalar: bool, choice: str, forced: bool) -> Any:
    """What a printed name stands for, on floats or on arrays, under ``choice``."""
    fn = numpy_function(fqn)
    if fqn == "numpy.sqrt":  # correctly rounded in both libraries
        return math.sqrt if scalar else fn
    if not fqn.startswith("numpy.") or not isinstance(fn, np.ufunc):
        return fn
    if choice == "libm" and fqn in _MATH_EQUIVALENTS:
        counterpart = _MATH_EQUIVALENTS[fqn][0]
        if scalar:
            return counterpart
        return _libm_on_arrays(counterpart, fn) if forced else fn  # probed: numpy's loop is libm's
    return _float_of(fn) if scalar else fn


def scalar_function(fqn: str) -> Any:
    """The float-mode object for the numpy function ``fqn`` under the probe (:data:`FUNCTION_CHOICES`).

    ``math.sqrt`` for ``numpy.sqrt`` (both correctly rounded); the ``math`` counterpart of a
    transcendental function where :func:`probed_choice` says ``"libm"``; otherwise numpy's
    function returning a Python float.  It may raise where numpy returns NaN or inf
    (``math.atanh(1.0)``): the kernels built from it do not (:class:`Kernel`).
    """
    return _function_object(fqn, True, _choice_for(fqn, None), False)


def _resolve(fqn: str, scalar: bool) -> Any:
    """The object a printed name stands for under the probe (on floats: :func:`scalar_function`)."""
    return _function_object(fqn, scalar, _choice_for(fqn, None), False)


def lincomb(row: np.ndarray, names: list[str]) -> str:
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


def norm_source(names: list[str]) -> str:
    """Euclidean norm of the named values as source (``abs`` for one value)."""
    if len(names) == 1:
        return f"abs({names[0]})"
    return "_numpy_sqrt(" + " + ".join(f"{v}*{v}" for v in names) + ")"


MAX_GENERATED_OPERATIONS = 100_000
"""Largest expression the code generator writes, in operations with every integer power written out
as its product (``y**3`` counts 3 factors; the plants of the paper need a few hundred): a bound on
the source's size and on its compilation, checked before anything is printed."""


def generated_size(expr: sp.Expr, limit: int = MAX_GENERATED_OPERATIONS) -> int:
    """Operations of ``expr`` as the generated source writes it: an integer power ``b**k`` counts
    ``|k|`` times ``b``'s operations, anything else one plus its arguments' (shared subexpressions
    counted each time they appear).  Counting stops once past ``limit`` (``limit + 1`` is returned)."""
    memo: dict[Any, int] = {}

    def size(e: Any, depth: int) -> int:
        if e in memo:
            return memo[e]
        if depth > 2000:  # deeper than any generated code could compile
            return limit + 1
        if not e.args:
            total = 1
        elif e.is_Pow and e.exp.is_Integer:
            total = 1 + abs(int(e.exp)) * size(e.base, depth + 1)
        else:
            total = 1
            for arg in e.args:
                total += size(arg, depth + 1)
                if total > limit:
                    break
        total = min(total, limit + 1)
        memo[e] = total
        return total

    return size(expr, 0)


def check_generated_size(expr: sp.Expr, what: str = "an expression") -> None:
    """:raises InvalidInputError: if ``expr`` is larger than :data:`MAX_GENERATED_OPERATIONS` as generated code."""
    if generated_size(expr) > MAX_GENERATED_OPERATIONS:
        raise InvalidInputError(
            f"{what} would be more than {MAX_GENERATED_OPERATIONS} operations as generated code (integer powers "
            "are written as products); plant expressions take moderate powers and sizes"
        )


def power_source(name: str, k: int) -> str:
    return "(" + "*".join([name] * k) + ")" if k > 1 else name


class Source:
    """Accumulates generated functions; compiled for arrays and for floats from the same text.

    The choice of each transcendental function (:data:`FUNCTION_CHOICES`) is made when the source
    is created (the probe's, or the one forced by :func:`forced_function_choice`) and kept.
    """

    def __init__(self) -> None:
        self.names: set[str] = set()
        """The numpy functions the source calls (fully qualified, ``"numpy.arctanh"``)."""
        self.lines: list[str] = []
        self._forced = _forced_choice
        self._printer: Any = None

    @classmethod
    def from_text(cls, lines: list[str], names: set[str]) -> Source:
        """A source of generated ``lines`` that call the numpy functions ``names`` (text generated before,
        e.g. cached by :mod:`etc_gym.plants.snapshot`); the choice of each function is made now, as
        for a new source."""
        src = cls()
        src.lines = list(lines)
        src.names = set(names)
        return src

    @property
    def printer(self) -> Any:
        """The sympy printer that writes expressions as source (made on first use: it imports sympy)."""
        if self._printer is None:
            self._printer = _printer_class()(self.names)
        return self._printer

    @property
    def forced_choice(self) -> str | dict[str, str] | None:
        """The choice forced when the source was created (as given to :func:`forced_function_choice`),
        None under the probe."""
        return self._forced if self._forced is None or isinstance(self._forced, str) else dict(self._forced)

    @property
    def function_choice(self) -> dict[str, str]:
        """``"libm"`` or ``"numpy"`` for every numpy function the source calls (``sqrt`` aside)."""
        return {fqn: _choice_for(fqn, self._forced) for fqn in sorted(self.names - {"numpy.sqrt"})}

    def function_object(self, fqn: str, scalar: bool) -> Any:
        """What the printed name of ``fqn`` stands for in this source's float or array form."""
        return _function_object(fqn, scalar, _choice_for(fqn, self._forced), self._forced is not None)

    def expression_function(self, name: str, args: list[str], exprs: list[sp.Expr], symbols: list[sp.Symbol]) -> None:
        """``def name(*args)`` returning ``exprs`` (in ``symbols`` = ``args``), with common subexpressions."""
        rename = {s: sp.Symbol(a) for s, a in zip(symbols, args)}
        exprs = [sp.sympify(e).xreplace(rename) for e in exprs]
        for i, e in enumerate(exprs):
            check_generated_size(e, f"output {i} of {name}")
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

    def numpy_on_floats(self) -> bool:
        """Whether the float form calls numpy functions (which warn, not raise, on bad values)."""
        return any(getattr(self.function_object(fqn, True), "numpy", False) for fqn in self.names)

    def raw(self, text: str) -> None:
        self.lines.extend(text.splitlines())
        self.lines.append("")

    def compile(self, scalar: bool, namespace: dict[str, Any] | None = None) -> dict[str, Any]:
        """Execute the source with array (``scalar=False``) or float semantics; the function table."""
        ns: dict[str, Any] = dict(namespace or {})
        for fqn in self.names | {"numpy.sqrt"}:
            ns["_" + fqn.replace(".", "_")] = self.function_object(fqn, scalar)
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
    outputs.  :attr:`scalar_fn` evaluates it on Python floats (the same source text, so bit for
    bit the values of the array path) and never raises where the array path gives NaN or inf: a
    float operation that raises (a division by zero, ``math.atanh(1.0)``, ``math.exp(1000.0)``)
    makes it evaluate that call on one-element arrays instead.  :meth:`rows` is the hot path of
    the environments: inputs ``(B, k)`` arrays and scalars, outputs ``(B,)`` arrays; for
    ``B == 1`` it evaluates on floats.
    """

    def __init__(self, name: str, array_fn: Callable[..., tuple], scalar_fn: Callable[..., tuple], n_out: int) -> None:
        self.name = name
        self.array_fn = array_fn
        self.n_out = n_out
        self.raw_scalar_fn = scalar_fn
        """The float form as generated (it raises where Python's float operations raise)."""

        def on_floats(*args: float) -> tuple:
            try:
                return scalar_fn(*args)
            except (ArithmeticError, ValueError):
                with np.errstate(all="ignore"):
                    out = array_fn(*(np.array([a], dtype=float) for a in args))
                return tuple(np.asarray(o).reshape(-1)[0].item() for o in out)

        self.scalar_fn: Callable[..., tuple] = on_floats

    def __call__(self, *columns: Any) -> tuple:
        return self.array_fn(*columns)

    def rows(self, arrays: tuple[np.ndarray, ...], scalars: tuple[float, ...] = ()) -> np.ndarray | list[np.ndarray]:
        """Evaluate on the columns of ``(B, k)`` arrays (and scalars).

        :returns: ``n_out`` arrays of shape ``(B,)`` (a list, or for ``B == 1`` the rows of one
            ``(n_out, 1)`` float array; either way ``out[i]`` and ``out[i:j]`` work).
        """
        if arrays[0].shape[0] == 1:
            args: list[Any] = []
            for a in arrays:
                args += a.ravel().tolist()
            return np.array(self.scalar_fn(*args, *scalars), dtype=float).reshape(self.n_out, 1)
        columns: list[np.ndarray] = []
        for a in arrays:
            columns += list(a.T)
        return list(self.array_fn(*columns, *scalars))
