"""The result of the paper's analysis of one plant, as plain numbers and sympy polynomials.

The numbers and the series' coefficients are plain data; the sympy forms (the symbols ``y``, ``v``,
the series as sympy matrices, the exact manifold) are built from them on first use, so an analysis
read from the cache costs no symbolic work until a symbolic attribute is read.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.plants.spec import PlantSpec, center_symbols, stable_symbols
from etc_gym.theory.bounds import sigma_bound_sigma_sf, sigma_bound_trig_4_simple
from etc_gym.theory.center_manifold import CenterManifoldSeries, PolynomialSeries
from etc_gym.theory.taylor import coefficient_to_sympy, to_coefficient

__all__ = ["PlantAnalysis"]


def _to_sympy_matrix(array: np.ndarray) -> sp.Matrix:
    array = np.atleast_2d(array)
    return sp.Matrix(
        array.shape[0], array.shape[1], [coefficient_to_sympy(to_coefficient(float(a))) for a in array.ravel()]
    )


@dataclass(frozen=True, eq=False)
class PlantAnalysis:
    """The paper's theory for one plant, as plain numbers and sympy polynomials.

    Coordinates: ``x = T (y; z)`` (eq. ``nocenter``), ``v = z - E y`` (eq. ``finde``), so
    ``x = M (y; v)`` with ``M = T [[I, 0], [E, I]]``; ``w = v - h(y)``.

    :param taylor_degree: degree to which a non-polynomial closed loop was expanded (``None`` for
        a polynomial plant).
    :param reduced_exponent: ``p``: the lowest degree ``>= 2`` of the reduced dynamics.
    :param reduced_leading: for ``k = 1`` the ``c`` of the leading term ``c y^p``; for ``k > 1``
        the leading coefficient (lexicographic order) of each component of the degree-``p`` part.
    :param series_data: the center-manifold series as coefficient dictionaries (what
        :attr:`series` shows as sympy matrices).
    :param zero_tolerance: coefficients of the reduced dynamics at most this large count as zero.
    :param has_exact_manifold: the spec gives the exact manifold (:attr:`exact_manifold`).
    """

    spec_name: str
    k: int
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    closed_loop_eigenvalues: np.ndarray
    T: np.ndarray
    A1: np.ndarray
    A2: np.ndarray
    B2: np.ndarray
    K11: np.ndarray
    K12: np.ndarray
    A21: np.ndarray
    A_K: np.ndarray
    E: np.ndarray
    M: np.ndarray
    M_inv: np.ndarray
    K1: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    reduced_exponent: int
    reduced_leading: np.ndarray
    is_polynomial: bool
    taylor_degree: int | None
    spec: PlantSpec = field(repr=False)
    series_data: PolynomialSeries = field(repr=False)
    zero_tolerance: float = 0.0
    has_exact_manifold: bool = False

    @cached_property
    def y_symbols(self) -> tuple[sp.Symbol, ...]:
        """The center coordinates ``y`` as sympy symbols."""
        return center_symbols(self.k)

    @cached_property
    def v_symbols(self) -> tuple[sp.Symbol, ...]:
        """The stable coordinates ``v`` as sympy symbols."""
        return stable_symbols(self.A.shape[0] - self.k)

    @cached_property
    def series(self) -> CenterManifoldSeries:
        """The center-manifold series and the reduced dynamics as sympy matrices in :attr:`y_symbols`."""
        return self.series_data.to_sympy(self.y_symbols, self.zero_tolerance)

    @cached_property
    def exact_manifold(self) -> sp.Matrix | None:
        """The spec's exact manifold ``h(y)`` as an ``(n - k, 1)`` matrix (checked against eq.
        ``partial`` when the analysis was computed), or None."""
        given = self.spec.exact_manifold if self.has_exact_manifold else None
        if given is None:
            return None
        return sp.Matrix(given(self.y_symbols)).reshape(self.A.shape[0] - self.k, 1)

    @property
    def B2K1(self) -> np.ndarray:
        """Gain with which the error ``e = (e_y; e_v)`` enters the ``w`` dynamics (eq. ``final``)."""
        return self.B2 @ self.K1

    def sigma_bound_trig_4_simple(self) -> float:
        """Admissible ``sigma`` of eq. ``trig_4_simple`` for this plant's ``P`` and ``Q``."""
        return sigma_bound_trig_4_simple(self.P, self.Q, self.B2K1)

    def sigma_bound_sigma_sf(self, s_f: float) -> float:
        """Admissible ``sigma`` of eq. ``sigma_sf`` for this plant's ``P``, ``Q`` and a given ``s_f``."""
        return sigma_bound_sigma_sf(self.P, self.Q, self.B2K1, s_f)

    def manifold(self, order: int | None = None) -> sp.Matrix:
        """``h`` (exact if known and ``order is None``) or ``h^a`` truncated at ``order``."""
        if order is None and self.exact_manifold is not None:
            return self.exact_manifold
        return self.series.manifold(order)

    @cached_property
    def closed_loop_yv(self) -> sp.Matrix:
        """The closed loop ``(y'; v') = M^{-1} f(M (y; v), K(M (y; v)))`` as sympy expressions (built on demand)."""
        m_sym = _to_sympy_matrix(self.M)
        s = sp.Matrix([*self.y_symbols, *self.v_symbols])
        subs_x = dict(zip(self.spec.states, m_sym * s))
        u_of_s = self.spec.controller.xreplace(subs_x)
        subs_all = {**subs_x, **dict(zip(self.spec.inputs, u_of_s))}
        return (m_sym.inv() * self.spec.vector_field.xreplace(subs_all)).applyfunc(sp.expand)

    @property
    def a1_is_zero(self) -> bool:
        """True when ``A1 = 0`` (the first condition of the paper's Assumption 2)."""
        return bool(np.all(self.A1 == 0))

    @property
    def k1_has_paper_structure(self) -> bool:
        """True when ``K1 = [K12 + E K11, K11] = [0, K11]`` (the controller condition of Assumption 2)."""
        return bool(np.max(np.abs(self.K1[:, : self.k]), initial=0.0) <= 1e-9 * max(1.0, np.max(np.abs(self.K1))))

    @property
    def reduced_stable(self) -> bool:
        """True when the leading part ``g_p`` of the reduced dynamics is stabilizing (Assumption 2).

        For ``k = 1``: ``p`` odd and ``c < 0``.  For ``k > 1``: ``y . g_p(y) < 0`` at 2000 points
        of the unit sphere (a numerical check of ``y' g_1 <= -k_6 |y|^(p+1)``).
        """
        if self.k == 1:
            return self.reduced_exponent % 2 == 1 and float(self.reduced_leading[0]) < 0
        lead = self.series.reduced_parts[self.reduced_exponent]
        fn = sp.lambdify(self.y_symbols, list(lead), modules="numpy")
        directions = np.random.default_rng(0).normal(size=(2000, self.k))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        values = np.stack([np.broadcast_to(np.asarray(c, float), (2000,)) for c in fn(*directions.T)], axis=1)
        return bool(np.all(np.sum(values * directions, axis=1) < 0))

    @property
    def satisfies_assumption_2(self) -> bool:
        """The paper's Assumption 2: ``A1 = 0``, a stabilizing leading term with ``p > 1``, ``K1 = [0 K11]``."""
        return self.a1_is_zero and self.reduced_stable and self.k1_has_paper_structure
