"""Center-manifold series solver on truncated Taylor polynomials.

Given a closed loop in the paper's ``(y; v)`` form (eq. ``final_tranf``)::

    y' = A1 y + g1(y, v)
    v' = A_K v + g2(y, v)

the center manifold ``v = h(y)`` solves the invariance equation ``partial``::

    0 = A_K h(y) + g2(y, h(y)) - Dh(y) (A1 y + g1(y, h(y)))

with ``h(0) = 0`` and ``Dh(0) = 0``.  We solve it degree by degree: writing
``h = h_2 + h_3 + ... + h_N`` with ``h_d`` homogeneous of degree ``d``, the degree-``d`` part of
the equation is linear in ``h_d``::

    A_K h_d - Dh_d A1 y = -[R(y; h_2 + ... + h_{d-1})]_d,
    R(y; h) = F_v(y, h(y)) - Dh(y) F_y(y, h(y))

because every nonlinear term is at least quadratic and ``h = O(|y|^2)``.  With ``A1 = 0`` (the
paper's Assumption 2) this is simply ``h_d = -A_K^{-1} [R]_d``; for any other ``A1`` whose
eigenvalues have zero real part the linear map on the left is invertible (its eigenvalues are
``lambda(A_K) - <a, mu(A1)>`` with ``Re lambda(A_K) < 0``), so ``h_d`` is unique.

The reduced dynamics (eq. ``dynamics_center``) ``y' = F_y(y, h(y))`` is then correct to degree
``N + 1``; its lowest nonzero nonlinear degree is the exponent ``p`` of Assumption 2.

How it is fast
--------------
Nothing here calls ``sympy.series``.  The closed loop is expanded *once* into a truncated
multivariate Taylor polynomial by walking its expression tree
(:func:`~etc_gym.theory.taylor.taylor_polynomials`):
sums and products are truncated polynomial arithmetic, and an analytic function ``g`` of an
argument ``c + p(s)`` (``c`` its constant term) becomes ``sum_k g^(k)(c) / k! p^k``.  The
truncation is *weighted*: ``y`` has weight 1 and ``v`` weight 2, because on the manifold
``v = h(y) = O(|y|^2)``, so a monomial ``y^a v^b`` contributes only from degree ``a + 2|b|`` on.
Coefficients are exact fractions while the plant's numbers are rational and Python floats
otherwise; the solver works on dictionaries ``{exponents: coefficient}`` and converts to sympy
only at the end.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.errors import EtcGymError, InvalidInputError
from etc_gym.moved import module_getattr
from etc_gym.theory.taylor import (
    Coefficient,
    Polynomial,
    TruncatedRing,
    as_sympy,
    coefficient_to_sympy,
    is_exact,
    number_coefficient,
    polynomial_to_sympy,
    taylor_polynomials,
)

__all__ = [
    "CenterManifoldSeries",
    "ReducedDynamicsDegenerate",
    "PolynomialSeries",
    "solve_center_manifold",
    "solve_center_manifold_polynomial",
    "compose",
    "jacobian_times",
]


class ReducedDynamicsDegenerate(EtcGymError, ValueError):
    """The reduced dynamics vanish up to the requested order: a higher order is needed."""


# ---------------------------------------------------------------------------------------------
# The series solver


@dataclass(frozen=True)
class CenterManifoldSeries:
    """Result of :func:`solve_center_manifold`.

    :param y: center coordinates (sympy symbols).
    :param parts: ``parts[d]`` is the homogeneous degree-``d`` part of ``h`` (a column Matrix),
        for ``d = 2 .. order``.
    :param order: the highest degree solved for.
    :param reduced_parts: homogeneous parts of the reduced vector field ``F_y(y, h(y))``, degrees
        ``1 .. order + 1``.
    :param zero_tolerance: coefficients of the reduced dynamics at most this large in magnitude
        count as zero when finding the exponent (``0`` for exact coefficients; a small multiple of
        the closed loop's coefficient scale when they are floats).
    """

    y: tuple[sp.Symbol, ...]
    parts: dict[int, sp.Matrix]
    order: int
    reduced_parts: dict[int, sp.Matrix]
    zero_tolerance: float = 0.0

    def manifold(self, order: int | None = None) -> sp.Matrix:
        """``h^a(y)`` truncated at ``order`` (default: all solved degrees)."""
        order = self.order if order is None else order
        if order > self.order:
            raise InvalidInputError(f"manifold order {order} > solved order {self.order}; analyse with a higher order")
        dim = next(iter(self.parts.values())).shape[0]
        total = sp.zeros(dim, 1)
        for d in range(2, order + 1):
            total += self.parts[d]
        return total

    def reduced(self, order: int | None = None) -> sp.Matrix:
        """The reduced vector field truncated at degree ``order`` (default ``self.order + 1``)."""
        order = self.order + 1 if order is None else order
        k = len(self.y)
        total = sp.zeros(k, 1)
        for d in range(1, order + 1):
            total += self.reduced_parts.get(d, sp.zeros(k, 1))
        return total

    def _is_zero(self, expr: sp.Expr) -> bool:
        expr = sp.expand(expr)
        if expr == 0:
            return True
        coefficients = sp.Poly(expr, *self.y).coeffs()
        return all(abs(complex(c)) <= self.zero_tolerance for c in coefficients)

    @property
    def exponent(self) -> int:
        """Lowest degree ``p >= 2`` with a nonzero term in the reduced dynamics (Assumption 2).

        The linear part ``A1 y`` (zero under Assumption 2) is not counted.

        :raises ReducedDynamicsDegenerate: every nonlinear term up to degree ``order + 1`` vanishes.
        """
        for d in sorted(self.reduced_parts):
            if d >= 2 and not all(self._is_zero(c) for c in self.reduced_parts[d]):
                return d
        raise ReducedDynamicsDegenerate(
            f"the reduced dynamics on the center manifold have no nonzero term up to degree "
            f"{self.order + 1} (center-manifold order {self.order}), so the exponent p of the "
            f"paper's Assumption 2 and the stability of the origin are not decided at this order; "
            f"ask for a higher manifold order (e.g. manifold_order={self.order + 2})"
        )


@dataclass(frozen=True)
class PolynomialSeries:
    """The solver's raw result: coefficient dictionaries per degree (see :func:`solve_center_manifold_polynomial`)."""

    k: int
    order: int
    parts: dict[int, list[Polynomial]]
    reduced_parts: dict[int, list[Polynomial]]

    def to_sympy(self, y: tuple[sp.Symbol, ...], zero_tolerance: float = 0.0) -> CenterManifoldSeries:
        return CenterManifoldSeries(
            y=y,
            parts={d: sp.Matrix([polynomial_to_sympy(p, y) for p in ps]) for d, ps in self.parts.items()},
            order=self.order,
            reduced_parts={
                d: sp.Matrix([polynomial_to_sympy(p, y) for p in ps]) for d, ps in self.reduced_parts.items()
            },
            zero_tolerance=zero_tolerance,
        )


def _monomials(k: int, degree: int) -> list[tuple[int, ...]]:
    out = []
    for combo in itertools.combinations_with_replacement(range(k), degree):
        mono = [0] * k
        for i in combo:
            mono[i] += 1
        out.append(tuple(mono))
    return out


def _all_exact(values: Iterable[Coefficient]) -> bool:
    return all(is_exact(v) for v in values)


def _solve_linear(matrix: list[list[Coefficient]], rhs: list[list[Coefficient]]) -> list[list[Coefficient]]:
    """``matrix^{-1} rhs`` (columns of ``rhs``), exactly when every number is a fraction."""
    flat = [v for row in matrix for v in row] + [v for row in rhs for v in row]
    if _all_exact(flat):
        a = sp.Matrix([[coefficient_to_sympy(v) for v in row] for row in matrix])
        b = sp.Matrix([[coefficient_to_sympy(v) for v in row] for row in rhs])
        x = a.LUsolve(b)
        return [[Fraction(int(v.p), int(v.q)) for v in x.row(i)] for i in range(x.rows)]
    x = np.linalg.solve(np.array(matrix, dtype=float), np.array(rhs, dtype=float))
    return [[float(v) for v in row] for row in x]


def compose(field: Sequence[Polynomial], k: int, h: Sequence[Polynomial], ring_y: TruncatedRing) -> list[Polynomial]:
    """``F(y, h(y))`` for polynomials ``F`` in ``(y; v)`` (``k`` center variables first)."""
    power_cache: dict[tuple[int, ...], Polynomial] = {(0,) * len(h): ring_y.constant(Fraction(1))}

    def h_power(b: tuple[int, ...]) -> Polynomial:
        cached = power_cache.get(b)
        if cached is None:
            j = max(i for i, e in enumerate(b) if e)
            smaller = list(b)
            smaller[j] -= 1
            cached = ring_y.mul(h_power(tuple(smaller)), h[j])
            power_cache[b] = cached
        return cached

    out = []
    limit = ring_y.max_weight
    for component in field:
        total: Polynomial = {}
        for mono, c in component.items():
            a, b = mono[:k], mono[k:]
            if sum(a) + 2 * sum(b) > limit:
                continue
            hb = h_power(b)
            for m, cm in hb.items():
                new = tuple(x + y for x, y in zip(a, m))
                if sum(new) <= limit:
                    value = total.get(new, 0) + c * cm
                    total[new] = value
        out.append({m: c for m, c in total.items() if c != 0})
    return out


def jacobian_times(h: Sequence[Polynomial], vector: Sequence[Polynomial], ring_y: TruncatedRing) -> list[Polynomial]:
    """``Dh(y) vector(y)`` for polynomials in ``y``."""
    k = ring_y.nvars
    out = []
    for component in h:
        total: Polynomial = {}
        for l_index in range(k):
            derivative: Polynomial = {}
            for mono, c in component.items():
                if mono[l_index]:
                    m = list(mono)
                    m[l_index] -= 1
                    derivative[tuple(m)] = c * mono[l_index]
            total = ring_y.add(total, ring_y.mul(derivative, vector[l_index]))
        out.append(total)
    return out


def solve_center_manifold_polynomial(
    field: Sequence[Polynomial],
    k: int,
    a1: Sequence[Sequence[Coefficient]],
    a_k: Sequence[Sequence[Coefficient]],
    order: int,
) -> PolynomialSeries:
    """Solve eq. ``partial`` on a closed loop given as truncated Taylor polynomials.

    :param field: ``n`` polynomials in ``(y; v)`` (``k`` center variables first), the closed
        loop ``(F_y; F_v)``, correct at least up to weighted degree ``order + 1`` with weights
        ``1`` for ``y`` and ``2`` for ``v``.  Its linear part must be ``diag(A1, A_K)``.
    :param k: number of center variables.
    :param a1: the ``k x k`` matrix ``A1`` (eigenvalues with zero real part).
    :param a_k: the Hurwitz matrix ``A_K``.
    :param order: highest degree of ``h`` (at least 2).
    :returns: ``h_2 .. h_order`` and the reduced dynamics' parts of degree ``1 .. order + 1``.
    """
    if order < 2:
        raise InvalidInputError(f"manifold order must be at least 2, got {order}")
    n = len(field)
    dim_v = n - k
    f_y, f_v = list(field[:k]), list(field[k:])
    a1_zero = all(v == 0 for row in a1 for v in row)
    h: list[Polynomial] = [{} for _ in range(dim_v)]
    parts: dict[int, list[Polynomial]] = {}
    if a1_zero:
        identity: list[list[Coefficient]] = [[Fraction(int(i == j)) for j in range(dim_v)] for i in range(dim_v)]
        a_k_inv = _solve_linear([list(r) for r in a_k], identity)
    for d in range(2, order + 1):
        ring_y = TruncatedRing((1,) * k, d)
        sub_y = compose(f_y, k, h, ring_y)
        sub_v = compose(f_v, k, h, ring_y)
        dh_fy = jacobian_times(h, sub_y, ring_y)
        residual = [ring_y.add(sv, dv, -1) for sv, dv in zip(sub_v, dh_fy)]
        rhs = [ring_y.homogeneous(r, d) for r in residual]
        monomials = _monomials(k, d)
        if a1_zero:
            h_d: list[Polynomial] = [{} for _ in range(dim_v)]
            for mono in monomials:
                r = [rhs[i].get(mono, 0) for i in range(dim_v)]
                if all(v == 0 for v in r):
                    continue
                for i in range(dim_v):
                    value = -sum(a_k_inv[i][j] * r[j] for j in range(dim_v))
                    if value != 0:
                        h_d[i][mono] = value
        else:
            h_d = _solve_homological(rhs, monomials, a1, a_k, k, dim_v)
        parts[d] = h_d
        h = [ring_y.add(hi, hdi) for hi, hdi in zip(h, h_d)]
    ring_y = TruncatedRing((1,) * k, order + 1)
    reduced_full = compose(f_y, k, h, ring_y)
    reduced_parts = {d: [ring_y.homogeneous(r, d) for r in reduced_full] for d in range(1, order + 2)}
    return PolynomialSeries(k=k, order=order, parts=parts, reduced_parts=reduced_parts)


def _solve_homological(
    rhs: list[Polynomial],
    monomials: list[tuple[int, ...]],
    a1: Sequence[Sequence[Coefficient]],
    a_k: Sequence[Sequence[Coefficient]],
    k: int,
    dim_v: int,
) -> list[Polynomial]:
    """Solve ``A_K h_d - Dh_d A1 y = -rhs`` for a homogeneous ``h_d`` (general ``A1``)."""
    index = {m: j for j, m in enumerate(monomials)}
    size = dim_v * len(monomials)
    matrix: list[list[Coefficient]] = [[Fraction(0)] * size for _ in range(size)]
    for i in range(dim_v):
        for j, mono in enumerate(monomials):
            col = i * len(monomials) + j
            for r in range(dim_v):
                matrix[r * len(monomials) + j][col] += a_k[r][i]
            # - d/dy_l (y^mono) (A1 y)_l = - mono_l y^(mono - e_l) sum_s A1[l][s] y_s
            for l_index in range(k):
                if not mono[l_index]:
                    continue
                for s in range(k):
                    if a1[l_index][s] == 0:
                        continue
                    target = list(mono)
                    target[l_index] -= 1
                    target[s] += 1
                    row = i * len(monomials) + index[tuple(target)]
                    matrix[row][col] -= mono[l_index] * a1[l_index][s]
    b = [[Fraction(0) - rhs[i].get(m, 0)] for i in range(dim_v) for m in monomials]
    solution = _solve_linear(matrix, b)
    out: list[Polynomial] = [{} for _ in range(dim_v)]
    for i in range(dim_v):
        for j, mono in enumerate(monomials):
            value = solution[i * len(monomials) + j][0]
            if value != 0:
                out[i][mono] = value
    return out


def solve_center_manifold(
    y: tuple[sp.Symbol, ...],
    v: tuple[sp.Symbol, ...],
    f_y: sp.Matrix,
    f_v: sp.Matrix,
    a1: sp.Matrix,
    a_k: sp.Matrix,
    order: int,
) -> CenterManifoldSeries:
    """Solve the invariance equation ``partial`` for ``h`` to degree ``order`` (sympy in and out).

    :param y: center coordinates, ``k`` symbols.
    :param v: stable coordinates, ``n - k`` symbols.
    :param f_y: closed-loop ``y'`` as expressions in ``(y, v)`` (linear part ``A1 y``).
    :param f_v: closed-loop ``v'`` as expressions in ``(y, v)`` (linear part ``A_K v``).
    :param a1: the ``k x k`` matrix ``A1``.
    :param a_k: the Hurwitz ``(n-k) x (n-k)`` matrix ``A_K``.
    :param order: highest degree of ``h`` to compute (at least 2).
    :returns: the manifold's homogeneous parts and the reduced dynamics to degree ``order + 1``.
    """
    if order < 2:
        raise InvalidInputError(f"manifold order must be at least 2, got {order}")
    y, v = tuple(y), tuple(v)
    k = len(y)
    ring = TruncatedRing((1,) * k + (2,) * len(v), order + 1)
    leaves = {s: ring.variable(i) for i, s in enumerate((*y, *v))}
    field = taylor_polynomials([*f_y, *f_v], ring, leaves)
    a1_c = [[number_coefficient(e) for e in sp.Matrix(as_sympy(a1)).row(i)] for i in range(k)]
    a_k_c = [[number_coefficient(e) for e in sp.Matrix(as_sympy(a_k)).row(i)] for i in range(len(v))]
    raw = solve_center_manifold_polynomial(field, k, a1_c, a_k_c, order)
    exact = all(is_exact(c) for p in field for c in p.values())
    return raw.to_sympy(y, 0.0 if exact else 1e-9 * _scale(field))


def _scale(field: Sequence[Polynomial]) -> float:
    return max([1.0, *(abs(float(c)) for p in field for c in p.values())])


__getattr__ = module_getattr(__name__)  # the names that moved away warn and resolve (etc_gym.moved.MOVED)
