"""The generated functions of one plant (:class:`PlantKernels`), used by the integrator and the core."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etc_gym.plants.analysis import analyze
from etc_gym.plants.codegen import Kernel, Source, lincomb, norm_source, power_source
from etc_gym.plants.record import PlantAnalysis
from etc_gym.plants.spec import PlantSpec

__all__ = ["PlantKernels"]


def _manifold_name(order: int | None) -> str:
    """The generated manifold function of ``order`` (None: the exact manifold)."""
    return "_manifold_exact" if order is None else f"_manifold_{order}"


class PlantKernels:
    """The generated component-wise functions of one plant (used by the simulator and the core).

    Names of inputs: states ``x0..x{n-1}``, held states ``z0..``, inputs ``u0..``, coordinates
    ``y0..``, ``v0..``, ``w0..``.  Functions (each a :class:`Kernel`):

    * ``vector_field(x, u) -> f``; ``control(x) -> u``; ``to_yv(x) -> (y, v)``; ``from_yv(y, v) -> x``;
    * ``to_yw(x) -> (y, w)`` (default manifold); ``lyapunov(x) -> (V,)``; ``inside(x) -> (ok,)``;
    * ``diagnostics(x, z) -> (V, |z - x|, |e_v|, |w| + |y|^(p+1), |(y; w)|)`` with ``z`` the held state.

    These are the plant's equations; the integration (RK4 with the input held), the step and the
    certificate's predictions are written once for every plant in :mod:`etc_gym.envs.step`,
    compiled with this source (:mod:`etc_gym.envs.compiled`).

    Made by :class:`~etc_gym.plants.numeric.Plant` from its parts:

    :param spec: the equations (of the integrated model: a mismatch's, see ``Plant.integrating``).
    :param analysis: the analysis the coordinates, the manifold and ``P`` come from.
    :param manifold_order: the default order of ``h^a`` (used where the manifold is not exact).
    :param domain: ``(low, high)`` corners of the domain box, ``(n,)`` each.
    :param source: the kernels' source generated before (a snapshot of the plant:
        :mod:`etc_gym.plants.snapshot`); None generates it from ``spec`` and ``analysis``.
    """

    def __init__(
        self,
        spec: PlantSpec,
        analysis: PlantAnalysis,
        manifold_order: int,
        domain: tuple[np.ndarray, np.ndarray],
        source: Source | None = None,
    ) -> None:
        self.spec, self.analysis = spec, analysis
        self.n, self.m = analysis.B.shape
        self.k = analysis.k
        self.default_order: int | None = None if analysis.has_exact_manifold else int(manifold_order)
        """The manifold order of ``to_yw`` and ``lyapunov`` (None: the exact manifold)."""
        self._domain_low, self._domain_high = domain
        n, m, k = self.n, self.m, self.k
        self._x = [f"x{i}" for i in range(n)]
        self._z = [f"z{i}" for i in range(n)]
        self._u = [f"u{i}" for i in range(m)]
        self._y = [f"y{i}" for i in range(k)]
        self._v = [f"v{i}" for i in range(n - k)]
        self._w = [f"w{i}" for i in range(n - k)]
        self._manifold_names: dict[Any, str] = {}
        if source is None:
            self._src = Source()
            self._generate()
        else:  # generated before (a snapshot of the plant: etc_gym.plants.snapshot)
            self._src = source
            self._manifold_names[self.default_order] = _manifold_name(self.default_order)
        self._compile()
        self.vector_field = self._kernel("_f", n)
        self.control = self._kernel("_control", m)
        self.to_yv = self._kernel("_to_yv", n)
        self.from_yv = self._kernel("_from_yv", n)
        self.to_yw = self._kernel("_to_yw", n)
        self.lyapunov = self._kernel("_lyapunov", 1)
        self.inside = self._kernel("_inside", 1)
        self.diagnostics = self._kernel("_diagnostics", 5)
        self._order_kernels: dict[Any, tuple[Kernel, Kernel, Kernel]] = {}

    def _generate(self) -> None:
        """The source of every kernel, from the plant's equations and analysis (sympy work)."""
        src, spec, analysis = self._src, self.spec, self.analysis
        n, k = self.n, self.k
        xs, zs, us, ys, vs, ws = self._x, self._z, self._u, self._y, self._v, self._w
        src.expression_function("_f", xs + us, list(spec.vector_field), [*spec.states, *spec.inputs])
        src.expression_function("_control", xs, list(spec.controller), list(spec.states))
        m_inv, m_mat = analysis.M_inv, analysis.M
        src.raw(
            f"def _to_yv({', '.join(xs)}):\n"
            + "".join(f"    {c} = {lincomb(m_inv[i], xs)}\n" for i, c in enumerate(ys + vs))
            + f"    return ({', '.join(ys + vs)},)"
        )
        src.raw(
            f"def _from_yv({', '.join(ys + vs)}):\n    return ("
            + ", ".join(lincomb(m_mat[i], ys + vs) for i in range(n))
            + ",)"
        )
        self._manifold_function(self.default_order)
        h_default = self._manifold_names[self.default_order]
        r = np.linalg.cholesky(analysis.P).T  # P = R^T R, sqrt(w'Pw) = |R w|
        p1 = analysis.reduced_exponent + 1
        src.raw(
            f"def _to_yw({', '.join(xs)}):\n"
            f"    {', '.join(ys + vs)}, = _to_yv({', '.join(xs)})\n"
            f"    h = {h_default}({', '.join(ys)})\n"
            + "".join(f"    {w} = {v} - h[{j}]\n" for j, (v, w) in enumerate(zip(vs, ws)))
            + f"    return ({', '.join(ys + ws)},)"
        )
        src.raw(
            f"def _lyapunov_yw({', '.join(ys + ws)}):\n"
            f"    ny = {norm_source(ys)}\n"
            + "".join(f"    r{i} = {lincomb(r[i], ws)}\n" for i in range(n - k))
            + f"    return ny + {norm_source([f'r{i}' for i in range(n - k)])}, ny"
        )
        src.raw(f"def _lyapunov({', '.join(xs)}):\n    return (_lyapunov_yw(*_to_yw({', '.join(xs)}))[0],)")
        checks = []
        for i, x in enumerate(xs):
            lo, hi = float(self._domain_low[i]), float(self._domain_high[i])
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
                f"    ok = ok & ({norm_source(ys)} <= {float(spec.yw_domain[0])!r}) & ({norm_source(ws)} <= {float(spec.yw_domain[1])!r})\n"
            )
        src.raw(inside + "    return (ok,)")
        es = [f"e{i}" for i in range(n)]
        src.raw(
            f"def _diagnostics({', '.join(xs + zs)}):\n"
            f"    {', '.join(ys + ws)}, = _to_yw({', '.join(xs)})\n"
            f"    V, ny = _lyapunov_yw({', '.join(ys + ws)})\n"
            f"    nw = {norm_source(ws)}\n"
            + "".join(f"    {e} = {z} - {x}\n" for e, z, x in zip(es, zs, xs))
            + "".join(f"    d{j} = {lincomb(m_inv[k + j], es)}\n" for j in range(n - k))
            + f"    return (V, {norm_source(es)}, {norm_source([f'd{j}' for j in range(n - k)])}, nw + {power_source('ny', p1)},"
            " _numpy_sqrt(ny*ny + nw*nw))"
        )

    def _compile(self) -> None:
        self._array_ns = self._src.compile(scalar=False)
        self._scalar_ns = self._src.compile(scalar=True)
        self.numpy_on_floats = self._src.numpy_on_floats()

    def _kernel(self, name: str, n_out: int) -> Kernel:
        return Kernel(name, self._array_ns[name], self._scalar_ns[name], n_out)

    def _manifold_function(self, order: int | None) -> None:
        if order in self._manifold_names:
            return
        name = _manifold_name(order)
        if order is not None and order > self.analysis.series_data.order:
            expr = analyze(self.spec, int(order)).manifold(order)
        else:
            expr = self.analysis.manifold(order)
        self._src.expression_function(name, self._y, list(expr), list(self.analysis.y_symbols))
        self._manifold_names[order] = name

    def scalar_source(self) -> Source:
        """The generated source of every kernel so far (straight-line functions of component values).

        For code generators that build on the plant's functions (e.g. the continuous-monitoring
        solver of :mod:`etc_gym.evaluation.fast_events`): ``_f(x.., u..)`` is the vector field,
        ``_control(x..)`` the controller, ``_to_yv`` / ``_to_yw`` the coordinates and
        :meth:`manifold_function_name` names the manifold functions.  The source grows when
        :meth:`for_order` generates a new order; treat it as read-only.
        """
        return self._src

    def manifold_function_name(self, order: int | None) -> str:
        """Name in :meth:`scalar_source` of the manifold function ``h(y..)`` of ``order`` (``None``: exact),
        generated on demand (as :meth:`for_order`)."""
        self.for_order(order)
        return self._manifold_names[order]

    def for_order(self, order: int | None) -> tuple[Kernel, Kernel, Kernel]:
        """``(manifold(y), to_yw(x), lyapunov(x))`` for manifold ``order`` (``None``: exact), generated on demand."""
        if order not in self._order_kernels:
            if order == self.default_order:
                h = self._manifold_names[order]
                self._order_kernels[order] = (self._kernel(h, self.n - self.k), self.to_yw, self.lyapunov)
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
                n, k = self.n, self.k
                self._order_kernels[order] = (
                    self._kernel(h, n - k),
                    self._kernel(f"_to_yw_{tag}", n),
                    self._kernel(f"_lyapunov_{tag}", 1),
                )
        return self._order_kernels[order]
