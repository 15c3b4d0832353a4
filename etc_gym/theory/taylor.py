"""Truncated Taylor polynomials: their ring (exact while the numbers are rational), and the Taylor
series of sympy expressions at the origin.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from typing import Any

from etc_gym._lazy import sympy as sp
from etc_gym.errors import EtcGymError, InvalidTypeError

__all__ = [
    "Coefficient",
    "Polynomial",
    "NotAnalyticError",
    "TruncatedRing",
    "is_exact",
    "number_coefficient",
    "to_coefficient",
    "coefficient_to_sympy",
    "as_sympy",
    "taylor_polynomials",
    "polynomial_to_sympy",
    "homogeneous_part",
]

Coefficient = Fraction | float
"""A Taylor coefficient: exact while the plant's numbers are rational, a float otherwise."""

Polynomial = dict[tuple[int, ...], Coefficient]
"""A truncated polynomial: exponent tuple -> nonzero coefficient."""


class NotAnalyticError(EtcGymError, ValueError):
    """An expression has no Taylor series at the origin (or uses a construct we cannot expand)."""


# ---------------------------------------------------------------------------------------------
# Truncated polynomial arithmetic


@dataclass(frozen=True)
class TruncatedRing:
    """Polynomials in ``len(weights)`` variables, truncated above weighted degree ``max_weight``.

    :param weights: positive integer weight of each variable.
    :param max_weight: terms of weighted degree above this are dropped.
    """

    weights: tuple[int, ...]
    max_weight: int

    @property
    def nvars(self) -> int:
        return len(self.weights)

    def weight(self, mono: tuple[int, ...]) -> int:
        return sum(w * a for w, a in zip(self.weights, mono))

    def constant(self, value: Coefficient) -> Polynomial:
        return {(0,) * self.nvars: value} if value != 0 else {}

    def variable(self, index: int) -> Polynomial:
        mono = [0] * self.nvars
        mono[index] = 1
        return {tuple(mono): Fraction(1)} if self.weights[index] <= self.max_weight else {}

    def linear(self, coefficients: Sequence[Coefficient]) -> Polynomial:
        """``sum_i coefficients[i] s_i``."""
        out: Polynomial = {}
        for i, c in enumerate(coefficients):
            if c != 0 and self.weights[i] <= self.max_weight:
                mono = [0] * self.nvars
                mono[i] = 1
                out[tuple(mono)] = c
        return out

    def add(self, p: Polynomial, q: Polynomial, scale: Coefficient = 1) -> Polynomial:
        out = dict(p)
        for m, c in q.items():
            value = out.get(m, 0) + scale * c
            if value == 0:
                out.pop(m, None)
            else:
                out[m] = value
        return out

    def scale(self, p: Polynomial, factor: Coefficient) -> Polynomial:
        if factor == 0:
            return {}
        return {m: c * factor for m, c in p.items()}

    def mul(self, p: Polynomial, q: Polynomial) -> Polynomial:
        if not p or not q:
            return {}
        if len(p) < len(q):
            p, q = q, p
        limit = self.max_weight
        weight = self.weight
        q_items = sorted(((weight(m), m, c) for m, c in q.items()), key=lambda t: t[0])
        out: Polynomial = {}
        for m1, c1 in p.items():
            w1 = weight(m1)
            for w2, m2, c2 in q_items:
                if w1 + w2 > limit:
                    break
                m = tuple(a + b for a, b in zip(m1, m2))
                out[m] = out.get(m, 0) + c1 * c2
        return {m: c for m, c in out.items() if c != 0}

    def power(self, p: Polynomial, exponent: int) -> Polynomial:
        result = self.constant(Fraction(1))
        base = p
        while exponent:
            if exponent & 1:
                result = self.mul(result, base)
            exponent >>= 1
            if exponent:
                base = self.mul(base, base)
        return result

    def split_constant(self, p: Polynomial) -> tuple[Coefficient, Polynomial]:
        zero = (0,) * self.nvars
        rest = dict(p)
        return rest.pop(zero, Fraction(0)), rest

    def min_weight(self, p: Polynomial) -> int:
        return min((self.weight(m) for m in p), default=self.max_weight + 1)

    def compose_series(self, coefficients: Sequence[Coefficient], p: Polynomial) -> Polynomial:
        """``sum_k coefficients[k] p^k`` by Horner's rule (``p`` without constant term)."""
        result = self.constant(coefficients[-1])
        for c in reversed(coefficients[:-1]):
            result = self.add(self.mul(result, p), self.constant(c))
        return result

    def homogeneous(self, p: Polynomial, degree: int) -> Polynomial:
        return {m: c for m, c in p.items() if self.weight(m) == degree}

    def truncate(self, p: Polynomial, max_weight: int) -> Polynomial:
        return {m: c for m, c in p.items() if self.weight(m) <= max_weight}


def is_exact(value: Coefficient) -> bool:
    """True for an exact (rational) coefficient, False for a float."""
    return isinstance(value, Fraction)


def number_coefficient(expr: sp.Expr) -> Coefficient:
    """A sympy number as a :data:`Coefficient` (exact when rational).

    :raises NotAnalyticError: a number that is not a finite real one.
    """
    if expr.is_Rational:
        return Fraction(int(expr.p), int(expr.q))
    value = complex(sp.N(expr, 30))
    if not (math.isfinite(value.real) and math.isfinite(value.imag)) or abs(value.imag) > 1e-12 * max(
        1.0, abs(value.real)
    ):
        raise NotAnalyticError(f"the constant {expr} is not a finite real number")
    return float(value.real)


def to_coefficient(value: float) -> Coefficient:
    """Exact fraction when ``value`` is a simple fraction (denominator <= 1000), else the float."""
    if abs(value) < 1e-13:
        return Fraction(0)
    frac = Fraction(value).limit_denominator(1000)
    if abs(float(frac) - value) <= 1e-12 * max(1.0, abs(value)):
        return frac
    return float(value)


def coefficient_to_sympy(value: Coefficient) -> sp.Expr:
    """A coefficient as a sympy number (``Rational`` when exact, else ``Float``)."""
    if isinstance(value, Fraction):
        return sp.Rational(value.numerator, value.denominator)
    return sp.Float(float(value))


@lru_cache(maxsize=1)
def _not_smooth() -> tuple[type, ...]:
    """The sympy functions without a Taylor series (built on first use: sympy is imported lazily)."""
    return (
        sp.Abs,
        sp.sign,
        sp.Heaviside,
        sp.Piecewise,
        sp.Min,
        sp.Max,
        sp.floor,
        sp.ceiling,
        sp.frac,
        sp.re,
        sp.im,
        sp.arg,
        sp.DiracDelta,
    )


@lru_cache(maxsize=4096)
def _univariate_coefficients(func: type, point: Coefficient, count: int) -> tuple[Coefficient, ...]:
    """Taylor coefficients ``g^(k)(point) / k!``, ``k < count``, of a one-argument sympy function."""
    t = sp.Dummy("t")
    if point == 0 and hasattr(func, "taylor_term"):
        # sympy's own Maclaurin terms (sin, cos, exp, atanh, tanh, atan, ...): much faster than
        # differentiating repeatedly, whose expressions grow with every derivative.
        try:
            terms = [sp.sympify(func.taylor_term(k, t)) for k in range(count)]
            values = [sp.expand(term / t**k) for k, term in enumerate(terms)]
            if all(v.is_number for v in values):
                return tuple(number_coefficient(v) for v in values)
        except (TypeError, ValueError, NotImplementedError, AttributeError):
            pass
    at = coefficient_to_sympy(point) if is_exact(point) else sp.Float(point, 30)
    expr = func(t)
    out: list[Coefficient] = []
    for k in range(count):
        value = expr.subs(t, at)
        if value.has(sp.zoo, sp.oo, -sp.oo, sp.nan) or not value.is_number:
            raise NotAnalyticError(f"{func.__name__} has no Taylor series at {at} (derivative {k} is {value})")
        out.append(number_coefficient(value / sp.factorial(k)))
        if k + 1 < count:
            expr = sp.diff(expr, t)
    return tuple(out)


def _power_coefficients(point: Coefficient, exponent: sp.Expr, count: int) -> list[Coefficient]:
    """Taylor coefficients of ``t^exponent`` at ``t = point != 0``: ``binom(exponent, k) point^(exponent-k)``."""
    at = coefficient_to_sympy(point) if is_exact(point) else sp.Float(point, 30)
    if not exponent.is_integer and at.is_negative:
        raise NotAnalyticError(f"t**{exponent} is not real near t = {at}")
    return [number_coefficient(sp.binomial(exponent, k) * at ** (exponent - k)) for k in range(count)]


def as_sympy(value: Any) -> Any:
    """``value`` (a number, a sympy object, or lists of them) made sympy; strings are refused.

    ``sympy.sympify`` evaluates strings as Python, so this module never hands it one: plant
    strings are parsed safely by :mod:`etc_gym.plants.expressions` before they get here.

    :raises TypeError: a string anywhere in ``value``.
    """
    if isinstance(value, str):
        raise InvalidTypeError(
            f"expected a sympy expression or a number, got the string {value[:60]!r} (strings are not parsed here)"
        )
    if isinstance(value, (list, tuple)):
        return [as_sympy(v) for v in value]
    return sp.sympify(value)


class _TaylorEvaluator:
    """Evaluates sympy expressions into truncated polynomials (memoized per subexpression)."""

    def __init__(self, ring: TruncatedRing, leaves: Mapping[sp.Symbol, Polynomial]) -> None:
        self.ring = ring
        self.memo: dict[sp.Expr, Polynomial] = dict(leaves)

    def __call__(self, expr: sp.Expr) -> Polynomial:
        expr = as_sympy(expr)
        cached = self.memo.get(expr)
        if cached is not None:
            return cached
        result = self._evaluate(expr)
        self.memo[expr] = result
        return result

    def _series_of(self, argument: Polynomial) -> tuple[Coefficient, Polynomial, int]:
        c, p = self.ring.split_constant(argument)
        if not p:
            return c, p, 1
        return c, p, self.ring.max_weight // self.ring.min_weight(p) + 1

    def _evaluate(self, expr: sp.Expr) -> Polynomial:
        ring = self.ring
        if expr.is_Symbol:
            raise NotAnalyticError(f"unknown symbol {expr} (not a state or an input)")
        if expr.is_number:
            return ring.constant(number_coefficient(expr))
        if expr.is_Add:
            out: Polynomial = {}
            for arg in expr.args:
                out = ring.add(out, self(arg))
            return out
        if expr.is_Mul:
            out = ring.constant(Fraction(1))
            for arg in expr.args:
                out = ring.mul(out, self(arg))
                if not out:
                    break
            return out
        if expr.is_Pow:
            base, exponent = expr.args
            if exponent.is_Integer and exponent >= 0:
                return ring.power(self(base), int(exponent))
            if exponent.is_number:
                c, p, count = self._series_of(self(base))
                if c == 0:
                    raise NotAnalyticError(f"{expr} has no Taylor series at the origin (its base vanishes there)")
                coefficients = _power_coefficients(c, exponent, count)
                return ring.compose_series(coefficients, p)
            return self(sp.exp(exponent * sp.log(base)))
        if isinstance(expr, _not_smooth()):
            raise NotAnalyticError(
                f"{expr} is not smooth at the origin ({type(expr).__name__}): the center-manifold "
                "series needs a vector field with a Taylor expansion at the origin"
            )
        if isinstance(expr, sp.Function) and len(expr.args) == 1:
            c, p, count = self._series_of(self(expr.args[0]))
            return ring.compose_series(list(_univariate_coefficients(expr.func, c, count)), p)
        if isinstance(expr, sp.Function):
            return self._multivariate_function(expr)
        raise NotAnalyticError(f"cannot expand {expr} ({type(expr).__name__}) in a Taylor series")

    def _multivariate_function(self, expr: sp.Function) -> Polynomial:
        """``g(c + p)`` for a function of several arguments: ``sum_alpha D^alpha g(c) / alpha! p^alpha``."""
        ring = self.ring
        parts = [ring.split_constant(self(a)) for a in expr.args]
        dummies = sp.symbols(f"_t0:{len(parts)}", cls=sp.Dummy)
        at = {d: (coefficient_to_sympy(c) if is_exact(c) else sp.Float(c, 30)) for d, (c, _) in zip(dummies, parts)}
        generic = expr.func(*dummies)
        min_w = [ring.min_weight(p) for _, p in parts]
        out: Polynomial = {}
        ranges = [range(ring.max_weight // w + 1) if p else range(1) for w, (_, p) in zip(min_w, parts)]
        for alpha in itertools.product(*ranges):
            if sum(a * w for a, w in zip(alpha, min_w) if a) > ring.max_weight:
                continue
            derivative = generic
            for d, a in zip(dummies, alpha):
                if a:
                    derivative = sp.diff(derivative, d, a)
            value = derivative.subs(at)
            if value.has(sp.zoo, sp.oo, -sp.oo, sp.nan) or not value.is_number:
                raise NotAnalyticError(f"{expr} has no Taylor series at the origin")
            coefficient = number_coefficient(value / sp.prod([sp.factorial(a) for a in alpha]))
            if coefficient == 0:
                continue
            term = ring.constant(coefficient)
            for a, (_, p) in zip(alpha, parts):
                if a:
                    term = ring.mul(term, ring.power(p, a))
            out = ring.add(out, term)
        return out


def taylor_polynomials(
    exprs: Iterable[sp.Expr],
    ring: TruncatedRing,
    leaves: Mapping[sp.Symbol, Polynomial],
) -> list[Polynomial]:
    """Truncated Taylor polynomials of ``exprs`` after substituting each symbol by its polynomial.

    :param exprs: sympy expressions in the symbols of ``leaves``.
    :param ring: the truncation (variables, weights, maximal weighted degree).
    :param leaves: polynomial substituted for each symbol (e.g. ``x = M s``: one linear
        polynomial per state; an input may map to the controller's polynomial).
    :raises NotAnalyticError: for a non-smooth construct or a function without a Taylor series
        at the expansion point.
    """
    evaluate = _TaylorEvaluator(ring, leaves)
    return [evaluate(e) for e in exprs]


def polynomial_to_sympy(p: Polynomial, symbols: Sequence[sp.Symbol]) -> sp.Expr:
    """The polynomial as a sympy expression in ``symbols``."""
    terms = []
    for mono, c in sorted(p.items()):
        term = coefficient_to_sympy(c)
        for s, a in zip(symbols, mono):
            if a:
                term = term * s**a
        terms.append(term)
    return sp.Add(*terms)


def homogeneous_part(expr: sp.Expr, y: tuple[sp.Symbol, ...], degree: int) -> sp.Expr:
    """Degree-``degree`` homogeneous part of the Taylor expansion of ``expr`` in ``y`` at 0."""
    ring = TruncatedRing((1,) * len(y), degree)
    leaves = {s: ring.variable(i) for i, s in enumerate(y)}
    (poly,) = taylor_polynomials([expr], ring, leaves)
    return polynomial_to_sympy(ring.homogeneous(poly, degree), y)
