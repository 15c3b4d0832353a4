"""Code generation: Python source for a plant's functions from its sympy expressions.

The same source text is compiled for numpy arrays (analysis, rules, plots), for Python floats
and, with the step, by numba (:mod:`etc_gym.envs.compiled`); on floats and compiled, a printed
numpy function is libm's (:data:`MATH_FUNCTIONS`).  :class:`Kernel` is one generated function
with its array and float forms.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.errors import InvalidInputError

__all__ = [
    "MATH_FUNCTIONS",
    "MAX_GENERATED_OPERATIONS",
    "Kernel",
    "check_generated_size",
    "generated_size",
    "Source",
    "compiled_function_source",
    "const_scalar",
    "float_function",
    "lincomb",
    "norm_source",
    "numpy_function",
    "power_source",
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
        both modes (on floats :func:`float_function`: ``math.sqrt``, correctly rounded as numpy's, and
        the other ``math`` counterparts, libm's).  Constants are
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


# numpy functions with a ``math`` counterpart (libm's function on floats and in compiled code).
MATH_FUNCTIONS: dict[str, Callable[..., float]] = {
    "numpy.sqrt": math.sqrt,
    "numpy.sin": math.sin,
    "numpy.cos": math.cos,
    "numpy.tan": math.tan,
    "numpy.exp": math.exp,
    "numpy.log": math.log,
    "numpy.tanh": math.tanh,
    "numpy.sinh": math.sinh,
    "numpy.cosh": math.cosh,
    "numpy.arctanh": math.atanh,
    "numpy.arctan": math.atan,
    "numpy.arcsin": math.asin,
    "numpy.arccos": math.acos,
    "numpy.arcsinh": math.asinh,
    "numpy.arccosh": math.acosh,
    "numpy.arctan2": math.atan2,
    "numpy.expm1": math.expm1,
    "numpy.log1p": math.log1p,
}
"""How the generated kernels evaluate a printed numpy function on Python floats and in the compiled
step: the C library's function (``math.sin`` for ``numpy.sin``; numba compiles both as libm
calls), so the simulation gives the same values on every CPU.  On arrays the kernels call
numpy's ufuncs, which on CPUs with numpy's SIMD loops (AVX-512: ``arctanh``, ``log10``, ...) may
differ from libm in the last bit; no simulation result uses the array forms
(:mod:`etc_gym.envs.compiled`)."""


def _float_of(fn: Any) -> Callable[[float], float]:
    """``fn`` (a numpy ufunc without a ``math`` counterpart) returning a Python float."""

    def call(value: float) -> float:
        return float(fn(value))

    call.numpy = True  # type: ignore[attr-defined]
    return call


def numpy_function(fqn: str) -> Any:
    """The numpy (or ``math``) object of a printed name, e.g. ``np.arctanh`` for ``"numpy.arctanh"``."""
    obj: Any = {"numpy": np, "math": math}[fqn.split(".")[0]]
    for part in fqn.split(".")[1:]:
        obj = getattr(obj, part)
    return obj


def float_function(fqn: str) -> Any:
    """What a printed name stands for on Python floats: the ``math`` counterpart (libm) where there
    is one (:data:`MATH_FUNCTIONS`), else numpy's function returning a Python float.  It may raise
    where numpy returns NaN or inf (``math.atanh(1.0)``): the kernels built from it do not (:class:`Kernel`)."""
    if fqn in MATH_FUNCTIONS:
        return MATH_FUNCTIONS[fqn]
    fn = numpy_function(fqn)
    return _float_of(fn) if isinstance(fn, np.ufunc) else fn


def compiled_function_source(fqn: str) -> str:
    """The expression a compiled module binds a printed name to: ``math.atanh`` for
    ``"numpy.arctanh"`` (libm, as on floats), ``np.<name>`` for a numpy function without a ``math``
    counterpart (numba compiles it)."""
    if fqn in MATH_FUNCTIONS:
        return f"math.{MATH_FUNCTIONS[fqn].__name__}"
    return "np." + fqn.split(".", 1)[1]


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

    On floats a printed numpy function is libm's (:func:`float_function`), on arrays numpy's.
    """

    def __init__(self) -> None:
        self.names: set[str] = set()
        """The numpy functions the source calls (fully qualified, ``"numpy.arctanh"``)."""
        self.lines: list[str] = []
        self._printer: Any = None

    @classmethod
    def from_text(cls, lines: list[str], names: set[str]) -> Source:
        """A source of generated ``lines`` that call the numpy functions ``names`` (text generated before,
        e.g. cached by :mod:`etc_gym.plants.snapshot`)."""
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

    def function_object(self, fqn: str, scalar: bool) -> Any:
        """What the printed name of ``fqn`` stands for in this source's float or array form."""
        return float_function(fqn) if scalar else numpy_function(fqn)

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
        ns["_const"] = const_scalar if scalar else _const_array
        exec(compile("\n".join(self.lines), f"<etc_gym kernels {'float' if scalar else 'array'}>", "exec"), ns)
        return ns


def const_scalar(_ref: Any, value: float) -> float:
    return value


def _const_array(ref: Any, value: float) -> np.ndarray:
    return np.full(np.shape(ref), value)


class Kernel:
    """One generated function of component values, callable on arrays or (fast) on floats.

    ``kernel(*columns)`` evaluates it on arrays of any common shape and returns a tuple of
    outputs (numpy's functions); :meth:`rows` on the columns of ``(B, k)`` arrays.
    :attr:`scalar_fn` evaluates it on Python floats (libm's functions) and never raises where the
    array form gives NaN or inf: a float operation that raises (a division by zero,
    ``math.atanh(1.0)``, ``math.exp(1000.0)``) makes it evaluate that call on one-element arrays
    instead.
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

    def rows(self, arrays: tuple[np.ndarray, ...], scalars: tuple[float, ...] = ()) -> list[np.ndarray]:
        """Evaluate on the columns of ``(B, k)`` arrays (and scalars): ``n_out`` arrays of shape ``(B,)``."""
        columns: list[np.ndarray] = []
        for a in arrays:
            columns += list(a.T)
        return list(self.array_fn(*columns, *scalars))
