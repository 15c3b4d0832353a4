"""A polynomial Lyapunov certificate for the MIP's transient, fitted from the plant's model (helper of
``benchmarks/mip_certificate.py``; form b of its table).

Coordinates (the paper's, from ``plant.analysis``)::

    (y; v) = M_inv x,        w = v - h(y),        z = (y, w)            (k = 1 for the MIP)

with ``h`` the center-manifold series of the plant's default order (for the MIP, order 3:
``h(y) = (1.9716 y^2, 0, 0, -0.5 y^2, -0.5477 y^3)``).

Certificate::

    V(x) = a y^2 + w' P w + sum_i c_i z^(e_i)                                          (1)

* ``P`` is the analysis' Lyapunov matrix (``A_K' P + P A_K = -Q``, ``Q = I``): the paper's ``P``.
* ``a`` weights the reduced dynamics' Lyapunov function ``y^2``.
* The monomials ``z^e`` are those of degree <= ``max_degree`` (pure powers of ``y`` up to
  ``max_y_degree``) whose **weighted degree** (``y`` counts 1, ``w`` counts (p + 1) / 2 = 2 for
  the reduced exponent p = 3) is at least 5, or pure powers ``y^k`` with ``k >= 3``.

**Local part (why (1) is a Lyapunov function near the origin whatever the c_i are).**  Near the
origin, with ``y ~ eps`` and ``w ~ eps^2``, the closed loop is

    y' = c_r y^3 + y (l . w) + O(eps^4),       w' = A_K w + O(eps^3),

``c_r = plant.analysis.reduced_leading`` (-0.9858) and ``l`` the bilinear ``y w`` gain of ``y'``
(:func:`cross_gain`, sympy, ``l = (-0.5, 0, 0, 0, 0)``).  The leading part of ``dV/dt`` (weighted
degree 4) is then

    dV/dt = 2 a c_r y^4 + 2 a y^2 (l . w) - w' Q w + O(eps^5),

a quadratic form in ``(y^2, w)`` that is negative definite iff ``c_r < 0`` and
``a < a_crit = 2 |c_r| / (l' Q^-1 l)`` (Schur complement; 7.886 for the MIP).  Every fitted
monomial has weighted degree >= 5 and a derivative of weighted degree >= 5 (``d/dt`` of ``y^k``
has weight k + 2, of a monomial with a ``w`` factor its own weight), so it changes neither ``V``'s
positive-definite leading part ``a y^2 + w'Pw`` nor the negative-definite leading part of
``dV/dt``: (1) is a Lyapunov function on a neighbourhood of the origin for ``0 < a < a_crit``,
whatever the ``c_i``.

**Fitted part (the transient).**  The ``c_i`` and ``a`` (in ``[a_min, a_fraction * a_crit]``)
solve a linear program (scipy's HiGHS) on sampled states ``x_s``:

    minimise   sum_s omega_s t_s
    subject to (dV/dt)(x_s) / m(z_s) <= -eps + t_s          (decrease, closed loop x' = f(x, K(x)))
               V(x_s) / n(z_s)       >= eps_pos - t_s       (positivity, weight omega_pos)
               t_s >= 0,  |c_i| s^(e_i) <= bound

with ``m(z) = y^4 + |w|^2`` and ``n(z) = y^2 + |w|^2`` (the weighted-homogeneous scales of
``dV/dt`` and ``V``), ``s`` the per-coordinate scales of :attr:`Settings.scales` (the bound is on
the coefficients of the scaled monomials).  ``dV/dt`` and ``V`` are linear in ``(a, c)``, so each
sample is one row.  The samples (:func:`sample_states`): from a grid of starts at rest covering
the MIP's starts (``x1, x2`` in ``(-1, 1)``, the other states 0; *not* the benchmark's starts),
the continuous closed loop, time-triggered holds, and (from the second round on) the greedy
certified rule under the previous round's ``V`` (the states a certified trigger visits: it holds
wherever ``V`` does not grow, so ``V`` must decrease under updates there); plus a cloud of states
near the origin (``|y|`` in [1e-3, 0.3], ``|w|`` in [1e-7, 0.3], log-uniform) and a box of states
for positivity.  The LP is solved by row generation (:func:`_lp`).

**What it is and is not.**  Near the origin, (1) is a Lyapunov function by the argument above.
On the transient it is a Lyapunov function *on the sampled states* (where the LP's slack is 0),
checked afterwards on the benchmark's starts (``benchmarks/mip_certificate.py``); nothing is proven between samples.
``V`` is positive on every sampled state; it is not proven globally positive.

:func:`construct` builds it from a :class:`~etc_gym.plants.numeric.Plant`; :func:`V` evaluates it
on one state with ``+ - *`` only; :func:`python_source` prints straight-line code for a kernel.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import scipy.optimize as so
import scipy.sparse as sps
import sympy as sp

__all__ = ["Certificate", "Settings", "construct", "V", "V_batch", "python_source", "cross_gain", "a_critical"]


# -- the certificate -------------------------------------------------------------------------------
@dataclass
class Certificate:
    """The numbers that define ``V`` (eq. (1) of the module docstring)."""

    m_inv: list[list[float]]  # (y; v) = M_inv x
    manifold: list[list[float]]  # h_j(y) = sum_d manifold[j][d-1] y^d
    P: list[list[float]]  # the paper's P (Lyapunov equation of A_K, Q = I)
    a: float  # weight of y^2
    exponents: list[list[int]]  # e_i (of z = (y, w0..w_{n-k-1}))
    coefficients: list[float]  # c_i (of the unscaled monomials)
    a_crit: float = math.nan
    info: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> Certificate:
        return cls(**json.loads(text))


def to_yw(x: list[float] | tuple[float, ...], cert: Certificate) -> list[float]:
    """``z = (y, w)`` of one state (k = 1): ``(y; v) = M_inv x``, ``w = v - h(y)``."""
    n = len(x)
    yv = [sum(cert.m_inv[i][j] * x[j] for j in range(n)) for i in range(n)]
    y = yv[0]
    z = [y]
    for j, row in enumerate(cert.manifold):
        h, p = 0.0, 1.0
        for c in row:
            p *= y
            h += c * p
        z.append(yv[1 + j] - h)
    return z


def V(x: list[float] | tuple[float, ...], cert: Certificate) -> float:
    """``V(x)`` of eq. (1) on one state, with + - * only (plain Python floats)."""
    z = to_yw(x, cert)
    w = z[1:]
    s = cert.a * z[0] * z[0]
    for i, wi in enumerate(w):
        for j, wj in enumerate(w):
            s += cert.P[i][j] * wi * wj
    for e, c in zip(cert.exponents, cert.coefficients):
        t = c
        for zj, ej in zip(z, e):
            for _ in range(ej):
                t *= zj
        s += t
    return s


def python_source(cert: Certificate, name: str = "_lyapunov_poly") -> str:
    """Straight-line Python source of ``V`` on component values ``x0..x{n-1}`` (+ - * only): what
    a generated kernel ``_lyapunov`` would contain."""
    n = len(cert.m_inv)
    xs = [f"x{i}" for i in range(n)]
    lines = [f"def {name}({', '.join(xs)}):"]

    def lin(row: list[float]) -> str:
        terms = [f"{c!r}*{x}" for c, x in zip(row, xs) if c != 0.0]
        return " + ".join(terms) if terms else "0.0"

    lines.append(f"    y = {lin(cert.m_inv[0])}")
    max_pow = max([2, len(cert.manifold[0]) if cert.manifold else 0] + [e[0] for e in cert.exponents])
    for d in range(2, max_pow + 1):
        lines.append(f"    y{d} = y{d - 1 if d > 2 else ''}*y")
    for j, row in enumerate(cert.manifold):
        h = " + ".join(f"{c!r}*{'y' if d == 0 else f'y{d + 1}'}" for d, c in enumerate(row) if c != 0.0) or "0.0"
        lines.append(f"    w{j} = ({lin(cert.m_inv[1 + j])}) - ({h})")
    names = ["y"] + [f"w{j}" for j in range(len(cert.manifold))]
    # powers of the w's that the monomials need
    need: dict[int, int] = {}
    for e in cert.exponents:
        for j in range(1, len(e)):
            need[j] = max(need.get(j, 0), e[j])
    for j, d_max in need.items():
        for d in range(2, d_max + 1):
            prev = names[j] if d == 2 else f"{names[j]}_{d - 1}"
            lines.append(f"    {names[j]}_{d} = {prev}*{names[j]}")

    def power(j: int, d: int) -> str:
        if j == 0:
            return "y" if d == 1 else f"y{d}"
        return names[j] if d == 1 else f"{names[j]}_{d}"

    terms = [f"{cert.a!r}*y2"]
    k = len(cert.P)
    for i in range(k):
        for j in range(k):
            if cert.P[i][j] != 0.0:
                terms.append(f"{cert.P[i][j]!r}*w{i}*w{j}")
    for e, c in zip(cert.exponents, cert.coefficients):
        factors = [power(j, d) for j, d in enumerate(e) if d]
        terms.append(f"{c!r}*" + "*".join(factors))
    lines.append("    return (" + "\n        + ".join(terms) + ",)")
    return "\n".join(lines)


def V_batch(X: np.ndarray, cert: Certificate) -> np.ndarray:
    """``V`` of eq. (1) for states ``X`` ``(B, n)`` (numpy; the same sums up to rounding)."""
    co = _Coords.of(cert)
    Z = co.z(np.asarray(X, float))
    W = Z[:, 1:]
    E = np.asarray(cert.exponents, int).reshape(-1, Z.shape[1])
    return (
        cert.a * Z[:, 0] ** 2
        + np.einsum("si,ij,sj->s", W, np.asarray(cert.P), W)
        + _features(Z, E) @ np.asarray(cert.coefficients, float)
    )


# -- construction settings --------------------------------------------------------------------------
@dataclass
class Settings:
    """The construction's settings (the defaults are the fit that ``benchmarks/mip_certificate.py`` reports)."""

    starts: str = "draws"  # fitting starts: "draws" (seeded draws, see fitting_starts) or "grid"
    draws: tuple[int, int, int] = (60, 30, 30)  # task distribution, scaled (out-like), uniform square
    grid: int = 11  # "grid": grid x grid of planar positions (lateral, longitudinal) at rest
    edge: float = 3.3  # the grid's half width [m]: x1, x2 = tanh(position), up to tanh(3.3) = 0.9973
    rounds: int = 4  # LP rounds (the greedy rule's states added after each)
    max_degree: int = 4  # of the fitted monomials in z
    max_y_degree: int = 6  # of the fitted pure powers y^k
    eps: float = 0.05  # decrease margin: dV/dt <= -eps (y^4 + |w|^2)
    eps_pos: float = 1e-3  # positivity margin: V >= eps_pos (y^2 + |w|^2)
    weight_pos: float = 10.0  # weight of the positivity rows (their mean) against the decrease rows'
    bound: float = 100.0  # |coefficient| of a scaled monomial
    scales: tuple[float, ...] = (1.0, 1.0, 0.1, 0.1, 0.3, 0.5)  # typical |z_j| on the transient
    a_min: float = 1e-3
    a_fraction: float = 0.9  # a <= a_fraction * a_crit
    horizon: float = 50.0
    dt: float = 0.002
    hold_periods: tuple[int, ...] = (25, 150)  # time-triggered samples (check periods per update)
    sample_every: tuple[int, int, float] = (100, 1000, 15.0)  # every k1 checks before t1 s, k2 after
    greedy_every: tuple[int, int, float] = (40, 400, 15.0)
    cloud: int = 4000
    box: int = 20000
    box_half_width: tuple[float, ...] = (1.0, 1.0, 0.1, 0.2, 0.4, 0.6)
    seed: int = 12345
    lp_start_rows: int = 4000
    lp_add_rows: int = 4000
    lp_max_rounds: int = 25
    lp_stop_fraction: float = 1e-3  # stop row generation when fewer new violated rows than this share


# -- model: vector field, controller, RK4 -------------------------------------------------------------
class _Model:
    """The plant's vector field and controller from its sympy spec (numpy, batched), RK4."""

    def __init__(self, plant: Any) -> None:
        spec = plant.spec
        xs, us = list(spec.states), list(spec.inputs)
        self.n, self.m = len(xs), len(us)
        self._f = sp.lambdify(xs + us, list(spec.vector_field), modules="numpy")
        self._k = sp.lambdify(xs, list(spec.controller), modules="numpy")
        self.low = np.asarray(spec.domain_low, float)
        self.high = np.asarray(spec.domain_high, float)

    def f(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        out = self._f(*X.T, *U.T)
        return np.column_stack([np.broadcast_to(np.asarray(o, float), (X.shape[0],)) for o in out])

    def K(self, X: np.ndarray) -> np.ndarray:
        out = self._k(*X.T)
        return np.column_stack([np.broadcast_to(np.asarray(o, float), (X.shape[0],)) for o in out])

    def fcl(self, X: np.ndarray) -> np.ndarray:
        return self.f(X, self.K(X))

    def rk4_held(self, X: np.ndarray, U: np.ndarray, h: float) -> np.ndarray:
        k1 = self.f(X, U)
        k2 = self.f(X + 0.5 * h * k1, U)
        k3 = self.f(X + 0.5 * h * k2, U)
        k4 = self.f(X + h * k3, U)
        return X + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)

    def rk4_cl(self, X: np.ndarray, h: float) -> np.ndarray:
        k1 = self.fcl(X)
        k2 = self.fcl(X + 0.5 * h * k1)
        k3 = self.fcl(X + 0.5 * h * k2)
        k4 = self.fcl(X + h * k3)
        return X + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)

    def inside(self, X: np.ndarray) -> np.ndarray:
        return np.all(np.isfinite(X), axis=1) & np.all((X > self.low) & (X < self.high), axis=1)


# -- coordinates ---------------------------------------------------------------------------------------
def _manifold_coefficients(plant: Any) -> np.ndarray:
    """``H[j, d-1]``: the coefficient of ``y^d`` in ``h_j`` (the analysis' default order)."""
    a = plant.analysis
    if a.k != 1:
        raise ValueError("this construction is written for one center coordinate (k = 1)")
    y = a.y_symbols[0]
    h = a.manifold()
    terms = [sp.Poly(sp.expand(h[j]), y).terms() for j in range(h.shape[0])]
    order = max([d for t in terms for (d,), c in t if c != 0] + [1])
    H = np.zeros((h.shape[0], order))
    for j, t in enumerate(terms):
        for (d,), c in t:
            if c != 0:
                if d == 0:
                    raise ValueError("the manifold has a constant term")
                H[j, d - 1] = float(c)
    return H


class _Coords:
    def __init__(self, m_inv: np.ndarray, H: np.ndarray) -> None:
        self.m_inv = np.asarray(m_inv, float)
        self.m = np.linalg.inv(self.m_inv)
        self.H = np.asarray(H, float)

    @classmethod
    def of(cls, cert: Certificate) -> _Coords:
        return cls(np.asarray(cert.m_inv), np.asarray(cert.manifold))

    def h(self, y: np.ndarray) -> np.ndarray:
        return sum(self.H[:, d] * (y[:, None] ** (d + 1)) for d in range(self.H.shape[1]))

    def dh(self, y: np.ndarray) -> np.ndarray:
        return sum((d + 1) * self.H[:, d] * (y[:, None] ** d) for d in range(self.H.shape[1]))

    def z(self, X: np.ndarray) -> np.ndarray:
        yv = X @ self.m_inv.T
        return np.column_stack([yv[:, 0], yv[:, 1:] - self.h(yv[:, 0])])

    def zdot(self, X: np.ndarray, F: np.ndarray) -> np.ndarray:
        yv = X @ self.m_inv.T
        yd = F @ self.m_inv[0]
        wd = F @ self.m_inv[1:].T - self.dh(yv[:, 0]) * yd[:, None]
        return np.column_stack([yd, wd])

    def x_of_z(self, Z: np.ndarray) -> np.ndarray:
        return np.column_stack([Z[:, 0], Z[:, 1:] + self.h(Z[:, 0])]) @ self.m.T


def _features(Z: np.ndarray, E: np.ndarray) -> np.ndarray:
    """``z^e`` for every row of ``Z`` and every exponent row of ``E``, ``(S, N)``."""
    out = np.ones((Z.shape[0], E.shape[0]))
    for j in range(Z.shape[1]):
        for d in range(1, int(E[:, j].max(initial=0)) + 1):
            cols = E[:, j] == d
            if cols.any():
                out[:, cols] *= (Z[:, j] ** d)[:, None]
    return out


def _feature_rates(Z: np.ndarray, Zd: np.ndarray, E: np.ndarray) -> np.ndarray:
    """``d/dt z^e = sum_j e_j z^(e - 1_j) zdot_j``, ``(S, N)``."""
    out = np.zeros((Z.shape[0], E.shape[0]))
    for j in range(Z.shape[1]):
        Ej = E.copy()
        has = Ej[:, j] > 0
        if not has.any():
            continue
        Ej[has, j] -= 1
        out += _features(Z, Ej) * E[:, j][None, :] * Zd[:, j : j + 1]
    return out


# -- the local analysis ------------------------------------------------------------------------------------
def cross_gain(plant: Any) -> np.ndarray:
    """``l`` with ``y' = c_r y^3 + y (l . w) + ...``: ``l_j = d^2 y' / (dy dw_j)`` at the origin, from
    the closed loop written in ``(y, w)`` (sympy, the plant's own equations)."""
    spec, a = plant.spec, plant.analysis
    y = sp.Symbol("y_")
    ws = sp.symbols(f"w_0:{a.A.shape[0] - 1}")
    h = [sp.expand(e.subs(a.y_symbols[0], y)) for e in a.manifold()]
    M = sp.Matrix(np.asarray(a.M, float))
    xs = M * sp.Matrix([y] + [ws[j] + h[j] for j in range(len(ws))])
    sub = dict(zip(spec.states, list(xs)))
    u = [c.subs(sub) for c in spec.controller]
    f = [e.subs(sub).subs(dict(zip(spec.inputs, u))) for e in spec.vector_field]
    ydot = sum(float(a.M_inv[0, j]) * f[j] for j in range(len(f)) if a.M_inv[0, j] != 0)
    at0 = {y: 0, **{wk: 0 for wk in ws}}
    return np.array([float(sp.diff(ydot, y, wj).subs(at0)) for wj in ws])


def a_critical(plant: Any) -> float:
    """``a_crit = 2 |c_r| / (l' Q^-1 l)``: ``a y^2 + w'Pw`` has a negative-definite leading ``dV/dt``
    for ``0 < a < a_crit`` (module docstring); ``inf`` where ``l = 0``."""
    a = plant.analysis
    if a.reduced_exponent != 3:
        raise ValueError("the weights used here assume the reduced exponent p = 3")
    c_r = float(np.asarray(a.reduced_leading).ravel()[0])
    if c_r >= 0:
        raise ValueError("the reduced dynamics is not stable at leading order")
    ell = cross_gain(plant)
    q_inv_l = np.linalg.solve(np.asarray(a.Q, float), ell)
    denom = float(ell @ q_inv_l)
    return math.inf if denom == 0 else 2 * abs(c_r) / denom


def fitted_exponents(n: int, max_degree: int, max_y_degree: int, w_weight: int = 2) -> np.ndarray:
    """Monomials ``z^e`` whose value and derivative have weighted degree >= 5 (module docstring)."""
    out = []
    for d in range(2, max(max_degree, max_y_degree) + 1):
        for combo in itertools.combinations_with_replacement(range(n), d):
            e = [0] * n
            for j in combo:
                e[j] += 1
            n_w = sum(e[1:])
            if n_w == 0:
                if 3 <= d <= max_y_degree:
                    out.append(e)
            elif d <= max_degree and e[0] + w_weight * n_w >= 5:
                out.append(e)
    return np.array(out, int)


# -- sampling ------------------------------------------------------------------------------------------
def _keep(steps: int, every: tuple[int, int, float], dt: float) -> np.ndarray:
    k = np.arange(steps + 1)
    k1, k2, t1 = every
    return ((k * dt < t1) & (k % k1 == 0)) | ((k * dt >= t1) & (k % k2 == 0))


def fitting_starts(plant: Any, s: Settings) -> np.ndarray:
    """A grid of starts at rest: ``x1, x2 = tanh(p)`` for planar positions ``p`` on a grid over
    ``(-edge, edge)^2`` metres (the origin left out).  The MIP's starts are poses at rest within
    3 m (in) or their states scaled up to the domain's edge (out): ``x1, x2`` anywhere in
    ``(-1, 1)``; a grid uniform in metres puts its rows where the distance is, near ``|x| = 1``."""
    if s.starts == "draws":
        return _drawn_starts(plant, s)
    g = np.tanh(np.linspace(-s.edge, s.edge, s.grid))
    rows = [(a, b) for a in g for b in g if abs(a) + abs(b) > 1e-12]
    X = np.zeros((len(rows), plant.n))
    X[:, :2] = rows
    return X


def _drawn_starts(plant: Any, s: Settings) -> np.ndarray:
    """Seeded fitting starts, none of them the benchmark's (other seeds): ``draws[0]`` draws of the
    task's initial distribution (``plant.initial_state``: within 3 m, any heading, at rest),
    ``draws[1]`` of them scaled by 2 as the benchmark's "out" set is built (the scale shrunk toward 1
    until inside the domain, dropped below 1.2), ``draws[2]`` uniform on ``(x1, x2)`` in
    ``(-0.998, 0.998)^2`` at rest."""
    rng = np.random.default_rng(np.random.SeedSequence(s.seed, spawn_key=(1,)))
    rows = [np.asarray(plant.initial_state(rng), float) for _ in range(s.draws[0])]
    scaled: list[np.ndarray] = []
    while len(scaled) < s.draws[1]:
        x = np.asarray(plant.initial_state(rng), float)
        k = 2.0
        while k >= 1.2 and not bool(plant.in_domain(k * x)):
            k = 1.0 + 0.8 * (k - 1.0)
        if k >= 1.2:
            scaled.append(k * x)
    square = np.zeros((s.draws[2], plant.n))
    square[:, :2] = rng.uniform(-0.998, 0.998, size=(s.draws[2], 2))
    return np.vstack([np.array(rows).reshape(-1, plant.n), np.array(scaled).reshape(-1, plant.n), square])


def sample_states(
    model: _Model, X0: np.ndarray, s: Settings, Vfun: Callable[[np.ndarray], np.ndarray] | None = None
) -> np.ndarray:
    """States from ``X0`` (batched): the continuous closed loop and time-triggered holds, or (with
    ``Vfun``) the greedy certified rule under ``V``: hold iff ``V(rk4(x, K(z))) <= V(x)``."""
    steps = int(round(s.horizon / s.dt))
    out = []
    if Vfun is None:
        keep = _keep(steps, s.sample_every, s.dt)
        X = X0.copy()
        for k in range(steps + 1):
            if keep[k]:
                out.append(X.copy())
            X = model.rk4_cl(X, s.dt)
        for period in s.hold_periods:
            X = X0.copy()
            alive = np.ones(len(X), bool)
            U = model.K(X)
            for k in range(steps + 1):
                if keep[k]:
                    out.append(X[alive].copy())
                if k % period == 0:
                    U = model.K(X)
                X = model.rk4_held(X, U, s.dt)
                alive &= model.inside(X)
                X[~alive] = X0[~alive]
    else:
        keep = _keep(steps, s.greedy_every, s.dt)
        X = X0.copy()
        Z = X0.copy()
        alive = np.ones(len(X), bool)
        for k in range(steps + 1):
            if keep[k]:
                out.append(X[alive].copy())
            v = Vfun(X)
            Xh = model.rk4_held(X, model.K(Z), s.dt)
            hold = Vfun(Xh) <= v
            Xu = model.rk4_held(X, model.K(X), s.dt)
            Z = np.where(hold[:, None], Z, X)
            X = np.where(hold[:, None], Xh, Xu)
            alive &= model.inside(X)
            X[~alive] = X0[~alive]
            Z[~alive] = X0[~alive]
    return np.vstack(out)


# -- the linear program ---------------------------------------------------------------------------------
def _lp(
    G: np.ndarray,
    h: np.ndarray,
    w: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    s: Settings,
    work: np.ndarray | None,
    log: Callable[[str], None],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``min w . t`` s.t. ``G theta - t <= h``, ``t >= 0``, ``lo <= theta <= hi`` by row generation:
    solve on a working set of rows, add the most violated rows outside it, until fewer than
    ``lp_stop_fraction`` of the rows are newly violated.  Returns theta, the slacks, the working set."""
    N, p = G.shape
    if work is None or len(work) != N:
        old = work
        work = np.zeros(N, bool)
        if old is not None:
            work[: len(old)] = old
        if not work.any():
            work[np.random.default_rng(s.seed).choice(N, size=min(s.lp_start_rows, N), replace=False)] = True
    theta = None
    for rnd in range(s.lp_max_rounds):
        idx = np.flatnonzero(work)
        A = sps.hstack([sps.csr_matrix(G[idx]), -sps.identity(len(idx), format="csr")]).tocsc()
        t0 = time.time()
        res = so.linprog(
            np.concatenate([np.zeros(p), w[idx]]),
            A_ub=A,
            b_ub=h[idx],
            bounds=list(zip(lo, hi)) + [(0, None)] * len(idx),
            method="highs",
        )
        if res.status != 0:
            raise RuntimeError(f"LP failed: {res.message}")
        theta = res.x[:p]
        r = G @ theta - h
        new = (r > 1e-9) & ~work
        log(
            f"    LP round {rnd}: {len(idx)} rows, {time.time() - t0:.1f} s, violated {(r > 1e-9).sum()} of {N} ({new.sum()} new)"
        )
        if new.sum() <= s.lp_stop_fraction * N:
            break
        cand = np.flatnonzero(new)
        if len(cand) > s.lp_add_rows:
            cand = cand[np.argsort(-r[cand] * w[cand])[: s.lp_add_rows]]
        work[cand] = True
    return theta, np.maximum(G @ theta - h, 0.0), work


def construct(plant: Any, settings: Settings | None = None, log: Callable[[str], None] = print) -> Certificate:
    """The certificate of eq. (1) for ``plant`` (module docstring), from its model alone."""
    s = Settings() if settings is None else settings
    t_start = time.time()
    a_an = plant.analysis
    model = _Model(plant)
    H = _manifold_coefficients(plant)
    co = _Coords(np.asarray(a_an.M_inv, float), H)
    P = np.asarray(a_an.P, float)
    n = plant.n
    a_crit = a_critical(plant)
    a_max = s.a_fraction * a_crit
    E = fitted_exponents(n, s.max_degree, s.max_y_degree)
    scale = np.prod(np.asarray(s.scales, float)[None, :] ** E, axis=1)  # s^e
    log(f"a_crit = {a_crit:.6g}; {len(E)} fitted monomials")
    rng = np.random.default_rng(np.random.SeedSequence(s.seed))

    def rows_decrease(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = X[model.inside(X)]
        Z = co.z(X)
        Zd = co.zdot(X, model.fcl(X))
        W, Wd = Z[:, 1:], Zd[:, 1:]
        m = Z[:, 0] ** 4 + np.sum(W**2, axis=1)
        G = np.column_stack([2 * Z[:, 0] * Zd[:, 0], _feature_rates(Z, Zd, E) / scale]) / m[:, None]
        return G, -s.eps - 2 * np.einsum("si,ij,sj->s", W, P, Wd) / m

    def rows_positive(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = X[model.inside(X)]
        Z = co.z(X)
        W = Z[:, 1:]
        nz = Z[:, 0] ** 2 + np.sum(W**2, axis=1)
        G = -np.column_stack([Z[:, 0] ** 2, _features(Z, E) / scale]) / nz[:, None]
        return G, -s.eps_pos + np.einsum("si,ij,sj->s", W, P, W) / nz

    X0 = fitting_starts(plant, s)
    Xs = sample_states(model, X0, s)
    k = n - 1
    y = rng.choice([-1.0, 1.0], s.cloud) * 10 ** rng.uniform(-3, -0.5, s.cloud)
    dirs = rng.normal(size=(s.cloud, k))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    Xc = co.x_of_z(np.column_stack([y, dirs * (10 ** rng.uniform(-7, -0.5, s.cloud))[:, None]]))
    half = np.asarray(s.box_half_width, float)
    Xb = rng.uniform(-half, half, size=(s.box, n))
    Gd, hd = rows_decrease(np.vstack([Xs, Xc]))
    Gp, hp = rows_positive(np.vstack([Xs, Xc, Xb]))
    log(f"samples: {len(hd)} decrease rows, {len(hp)} positivity rows ({time.time() - t_start:.0f} s)")
    lo = np.array([s.a_min] + [-s.bound] * len(E))
    hi = np.array([a_max] + [s.bound] * len(E))
    work = None
    n_d_old = 0  # decrease rows of the previous round
    cert = None
    history = []
    for rnd in range(s.rounds):
        G = np.vstack([Gd, Gp])
        h = np.concatenate([hd, hp])
        w = np.concatenate([np.ones(len(hd)) / len(hd), s.weight_pos * np.ones(len(hp)) / len(hp)])
        # the working set: decrease rows first, then positivity rows (kept across rounds)
        if work is not None:
            wd, wp = work[:n_d_old], work[n_d_old:]
            work = np.concatenate([wd, np.zeros(len(hd) - n_d_old, bool), wp, np.zeros(len(hp) - len(wp), bool)])
        theta, slack, work = _lp(G, h, w, lo, hi, s, work, log)
        n_d_old = len(hd)
        cert = Certificate(
            m_inv=np.asarray(a_an.M_inv, float).tolist(),
            manifold=H.tolist(),
            P=P.tolist(),
            a=float(theta[0]),
            exponents=E.tolist(),
            coefficients=(theta[1:] / scale).tolist(),
            a_crit=a_crit,
        )
        viol_d = int(np.count_nonzero(slack[: len(hd)] > 1e-9))
        viol_p = int(np.count_nonzero(slack[len(hd) :] > 1e-9))
        history.append(
            dict(
                round=rnd,
                a=float(theta[0]),
                decrease_rows=len(hd),
                violated_decrease=viol_d,
                positivity_rows=len(hp),
                violated_positivity=viol_p,
                seconds=round(time.time() - t_start, 1),
            )
        )
        log(
            f"round {rnd}: a = {theta[0]:.5g}, violated decrease rows {viol_d}/{len(hd)}, positivity {viol_p}/{len(hp)} ({time.time() - t_start:.0f} s)"
        )
        if rnd + 1 < s.rounds:
            Xg = sample_states(model, X0, s, Vfun=lambda X, c=cert: V_batch(X, c))
            g2, h2 = rows_decrease(Xg)
            gp2, hp2 = rows_positive(Xg)
            Gd, hd = np.vstack([Gd, g2]), np.concatenate([hd, h2])
            Gp, hp = np.vstack([Gp, gp2]), np.concatenate([hp, hp2])
    assert cert is not None
    cert.info = dict(settings=asdict(s), history=history, seconds=round(time.time() - t_start, 1))
    return cert


if __name__ == "__main__":  # python benchmarks/mip_certificate_fit.py OUT.json: fit the MIP's certificate
    import os
    import sys

    from etc_gym.plants import get_plant

    cert = construct(get_plant("mip"), log=lambda m: print(m, flush=True))
    path = sys.argv[1] if len(sys.argv) > 1 else "mip_certificate_fit.json"
    with open(path + ".tmp", "w") as fh:
        fh.write(cert.to_json())
    os.replace(path + ".tmp", path)
    print(f"wrote {path} ({cert.info['seconds']} s)")
