"""Code generation: Python source for a plant's functions from its sympy expressions.

The same source text is compiled twice, for numpy arrays and for Python floats, so a batch of one
can be evaluated on floats (fast) with bit-for-bit the same values as the array path.
:class:`Kernel` is one generated function with both compiled forms.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import sympy as sp
from sympy.printing.numpy import NumPyPrinter
from sympy.printing.precedence import precedence

__all__ = ["Kernel", "Source", "lincomb", "norm_source", "power_source", "scalar_function"]


class _KernelPrinter(NumPyPrinter):
    """Python source for one expression that evaluates identically on floats and numpy arrays.

    Only ``+ - * /``, ``abs`` and calls of names resolved at compile time appear: integer powers
    are written as products (``y**3`` -> ``y*y*y``), so a Python float and a float64 array element
    go through the same correctly rounded operations; every other function is a numpy ufunc in
    both modes (on floats :func:`scalar_function`: ``math.sqrt``, correctly rounded as numpy's, and
    ``math`` counterparts only where they agree with numpy bit for bit).  Constants are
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
_SCALAR_CACHE: dict[str, Any] = {}


def _float_of(fn: Any) -> Callable[[float], float]:
    """``fn`` (a numpy ufunc) returning a Python float: later float arithmetic stays fast."""

    def call(value: float) -> float:
        return float(fn(value))

    call.numpy = True  # type: ignore[attr-defined]
    return call


def scalar_function(fqn: str) -> Any:
    """The float-mode object for the numpy function ``fqn``, giving bit for bit its values.

    ``math.sqrt`` for ``numpy.sqrt`` (both correctly rounded).  For a transcendental function the
    ``math`` counterpart is used only if it agrees with numpy bit for bit on 4096 points of its
    domain (on glibc, numpy's float64 ``sin`` / ``cos`` call the same libm as ``math``; numpy's
    SIMD (SVML) ``arctanh``, ``log10``, ... may differ in the last ulp, so those stay numpy, with
    the result as a Python float).  The check runs once per function and process.
    """
    if fqn == "numpy.sqrt":
        return math.sqrt
    if fqn in _SCALAR_CACHE:
        return _SCALAR_CACHE[fqn]
    fn = _resolve(fqn, False)
    chosen: Any = _float_of(fn) if isinstance(fn, np.ufunc) else fn
    if fqn in _MATH_EQUIVALENTS:
        counterpart, low, high = _MATH_EQUIVALENTS[fqn]
        sample = np.random.default_rng(12345).uniform(low, high, 4096)
        with np.errstate(all="ignore"):
            reference = fn(sample)
        try:
            same = np.array_equal(np.array([counterpart(v) for v in sample.tolist()]), reference)
        except (ValueError, OverflowError):
            same = False
        if same:
            chosen = counterpart
    _SCALAR_CACHE[fqn] = chosen
    return chosen


def _resolve(fqn: str, scalar: bool) -> Any:
    """The object a printed name stands for (on floats: :func:`scalar_function`)."""
    if scalar and fqn.startswith("numpy."):
        return scalar_function(fqn)
    obj: Any = {"numpy": np, "math": math}[fqn.split(".")[0]]
    for part in fqn.split(".")[1:]:
        obj = getattr(obj, part)
    return obj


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


def power_source(name: str, k: int) -> str:
    return "(" + "*".join([name] * k) + ")" if k > 1 else name


class Source:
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

    def numpy_on_floats(self) -> bool:
        """Whether the float form calls numpy functions (which warn, not raise, on bad values)."""
        return any(getattr(_resolve(fqn, True), "numpy", False) for fqn in self.printer.names)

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

    def rows(self, arrays: tuple[np.ndarray, ...], scalars: tuple[float, ...] = ()) -> np.ndarray | list[np.ndarray]:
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
