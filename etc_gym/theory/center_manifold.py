"""Center-manifold series solver (sympy).

Given a closed loop already in the paper's ``(y; v)`` form (eq. ``final_tranf``)::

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
paper's Assumption 2) this is simply ``h_d = -A_K^{-1} [R]_d``.

The reduced dynamics (eq. ``dynamics_center``) ``y' = F_y(y, h(y))`` is then correct to degree
``N + 1``; its lowest nonzero degree is the exponent ``p`` of Assumption 2.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import sympy as sp

__all__ = ["CenterManifoldSeries", "ReducedDynamicsDegenerate", "solve_center_manifold", "homogeneous_part"]

_EPS = sp.Symbol("_epsilon_scale", positive=True)


class ReducedDynamicsDegenerate(ValueError):
    """The reduced dynamics vanish up to the requested order: a higher order is needed."""


@dataclass(frozen=True)
class CenterManifoldSeries:
    """Result of :func:`solve_center_manifold`.

    :param y: center coordinates (sympy symbols).
    :param parts: ``parts[d]`` is the homogeneous degree-``d`` part of ``h`` (a column Matrix),
        for ``d = 2 .. order``.
    :param order: the highest degree solved for.
    :param reduced_parts: homogeneous parts of the reduced vector field ``F_y(y, h(y))``, degrees
        ``1 .. order + 1``.
    """

    y: tuple[sp.Symbol, ...]
    parts: dict[int, sp.Matrix]
    order: int
    reduced_parts: dict[int, sp.Matrix]

    def manifold(self, order: int | None = None) -> sp.Matrix:
        """``h^a(y)`` truncated at ``order`` (default: all solved degrees)."""
        order = self.order if order is None else order
        if order > self.order:
            raise ValueError(f"manifold order {order} > solved order {self.order}")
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

    @property
    def exponent(self) -> int:
        """Lowest degree ``p`` with a nonzero term in the reduced dynamics (Assumption 2)."""
        for d in sorted(self.reduced_parts):
            if any(sp.simplify(c) != 0 for c in self.reduced_parts[d]):
                return d
        raise ReducedDynamicsDegenerate(
            f"the reduced dynamics vanish up to degree {self.order + 1}; ask for a higher manifold order"
        )


def homogeneous_part(expr: sp.Expr, y: tuple[sp.Symbol, ...], degree: int) -> sp.Expr:
    """Degree-``degree`` homogeneous part of the Taylor expansion of ``expr`` in ``y`` at 0."""
    scaled = expr.xreplace({yi: _EPS * yi for yi in y})
    if scaled.is_polynomial(_EPS):
        poly = sp.Poly(sp.expand(scaled), _EPS)
        return sp.expand(poly.coeff_monomial(_EPS**degree))
    series = sp.series(scaled, _EPS, 0, degree + 1).removeO()
    return sp.expand(sp.expand(series).coeff(_EPS, degree))


def _monomials(y: tuple[sp.Symbol, ...], degree: int) -> list[sp.Expr]:
    return [sp.Mul(*combo) for combo in itertools.combinations_with_replacement(y, degree)]


def solve_center_manifold(
    y: tuple[sp.Symbol, ...],
    v: tuple[sp.Symbol, ...],
    f_y: sp.Matrix,
    f_v: sp.Matrix,
    a1: sp.Matrix,
    a_k: sp.Matrix,
    order: int,
) -> CenterManifoldSeries:
    """Solve the invariance equation ``partial`` for ``h`` to degree ``order``.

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
        raise ValueError(f"manifold order must be at least 2, got {order}")
    y = tuple(y)
    v = tuple(v)
    dim_v = len(v)
    a_k = sp.Matrix(a_k)
    a1 = sp.Matrix(a1)
    a1_zero = all(entry == 0 for entry in a1)
    a_k_inv = a_k.inv() if a1_zero else None
    h = sp.zeros(dim_v, 1)
    parts: dict[int, sp.Matrix] = {}
    for d in range(2, order + 1):
        substituted_v = f_v.xreplace(dict(zip(v, h)))
        substituted_y = f_y.xreplace(dict(zip(v, h)))
        jac = h.jacobian(sp.Matrix(y)) if h.free_symbols else sp.zeros(dim_v, len(y))
        residual = substituted_v - jac * substituted_y
        rhs = sp.Matrix([homogeneous_part(r, y, d) for r in residual])
        if a1_zero:
            h_d = (-a_k_inv * rhs).applyfunc(sp.expand)
        else:
            h_d = _solve_homological(y, rhs, a1, a_k, d)
        parts[d] = h_d
        h = (h + h_d).applyfunc(sp.expand)
    reduced_full = f_y.xreplace(dict(zip(v, h)))
    reduced_parts = {d: sp.Matrix([homogeneous_part(r, y, d) for r in reduced_full]) for d in range(1, order + 2)}
    return CenterManifoldSeries(y=y, parts=parts, order=order, reduced_parts=reduced_parts)


def _solve_homological(
    y: tuple[sp.Symbol, ...], rhs: sp.Matrix, a1: sp.Matrix, a_k: sp.Matrix, degree: int
) -> sp.Matrix:
    """Solve ``A_K h_d - Dh_d A1 y = -rhs`` for a homogeneous ``h_d`` (general ``A1``)."""
    monomials = _monomials(y, degree)
    dim_v = a_k.shape[0]
    coeffs = sp.symbols(f"_c0:{dim_v * len(monomials)}")
    h_d = sp.Matrix([sum(coeffs[i * len(monomials) + j] * m for j, m in enumerate(monomials)) for i in range(dim_v)])
    lhs = a_k * h_d - h_d.jacobian(sp.Matrix(y)) * (a1 * sp.Matrix(y)) + rhs
    equations = []
    for component in lhs:
        poly = sp.Poly(sp.expand(component), *y)
        equations.extend(poly.coeffs())
    solution = sp.solve(equations, coeffs, dict=True)
    if not solution:
        raise ValueError(f"homological equation at degree {degree} has no solution (resonance)")
    return h_d.xreplace(solution[0]).applyfunc(sp.expand)
