"""The generated functions of one plant (:class:`PlantKernels`), used by the integrator and the core."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from etc_gym.plants.analysis import analyze
from etc_gym.plants.codegen import Kernel, Source, lincomb, norm_source, power_source

if TYPE_CHECKING:
    from etc_gym.plants.numeric import Plant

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
    * ``substep(x, u, h) -> (x_new, inside(x_new), h/2 (|x|^2 + |x_new|^2))``: one RK4 step with
      ``u`` held, its domain check and the trapezoidal state-cost increment;
    * ``closed_loop_substep(x, h) -> (x_new, inside(x_new), h/2 (|x|^2 + |x_new|^2))``: one RK4
      step of the continuous controller's closed loop ``x' = f(x, K(x))`` (``K`` recomputed at
      every stage), generated from the same expressions as ``_substep``;
    * ``rk4(x, u, h) -> x_new`` and ``closed_loop_rk4(x, h) -> x_new``: the new states of ``substep``
      and ``closed_loop_substep`` alone (the same generated lines, without the domain check and the
      cost), for predictions (the shield);
    * ``lyapunov_now_and_held(x, z, h) -> (V(x), V(rk4(x, K(z), h)))`` and ``lyapunov_updated(x, h) ->
      (V(rk4(x, K(x), h)),)``: the shield's one-step predictions, composed of the functions above;
    * ``diagnostics(x, z) -> (V, |z - x|, |e_v|, |w| + |y|^(p+1), |(y; w)|)`` with ``z`` the held state.
    """

    def __init__(self, plant: Plant, source: Source | None = None) -> None:
        self.plant = plant
        n, m, k = plant.n, plant.m, plant.k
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
            default = plant._resolve_order("default")
            self._manifold_names[default] = _manifold_name(default)
        self._compile()
        self.vector_field = self._kernel("_f", n)
        self.control = self._kernel("_control", m)
        self.to_yv = self._kernel("_to_yv", n)
        self.from_yv = self._kernel("_from_yv", n)
        self.to_yw = self._kernel("_to_yw", n)
        self.lyapunov = self._kernel("_lyapunov", 1)
        self.inside = self._kernel("_inside", 1)
        self.substep = self._kernel("_substep", n + 2)
        self.closed_loop_substep = self._kernel("_closed_loop_substep", n + 2)
        self.rk4 = self._kernel("_rk4", n)
        self.closed_loop_rk4 = self._kernel("_closed_loop_rk4", n)
        self.lyapunov_now_and_held = self._kernel("_lyapunov_now_and_held", 2)
        self.lyapunov_updated = self._kernel("_lyapunov_updated", 1)
        self.diagnostics = self._kernel("_diagnostics", 5)
        self._order_kernels: dict[Any, tuple[Kernel, Kernel, Kernel]] = {}

    def _generate(self) -> None:
        """The source of every kernel, from the plant's equations and analysis (sympy work)."""
        plant, src = self.plant, self._src
        spec, analysis = plant.spec, plant.analysis
        n, m, k = plant.n, plant.m, plant.k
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
            f"    ny = {norm_source(ys)}\n"
            + "".join(f"    r{i} = {lincomb(r[i], ws)}\n" for i in range(n - k))
            + f"    return ny + {norm_source([f'r{i}' for i in range(n - k)])}, ny"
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
                f"    ok = ok & ({norm_source(ys)} <= {float(spec.yw_domain[0])!r}) & ({norm_source(ws)} <= {float(spec.yw_domain[1])!r})\n"
            )
        src.raw(inside + "    return (ok,)")
        args = ", ".join(xs + us)

        def stage(j: int, scale: str, prev: int) -> str:
            shifted = ", ".join(f"{x} + {scale}*k{prev}_{i}" for i, x in enumerate(xs))
            return f"    {', '.join(f'k{j}_{i}' for i in range(n))}, = _f({shifted}, {', '.join(us)})\n"

        held_stages = (
            "    hh = 0.5*h\n"
            f"    {', '.join(f'k1_{i}' for i in range(n))}, = _f({args})\n"
            + stage(2, "hh", 1)
            + stage(3, "hh", 2)
            + stage(4, "h", 3)
            + "    h6 = h/6.0\n"
            + "".join(f"    n{i} = {x} + h6*(k1_{i} + 2.0*(k2_{i} + k3_{i}) + k4_{i})\n" for i, x in enumerate(xs))
        )
        new_states = ", ".join(f"n{i}" for i in range(n))
        check_and_cost = (
            f"    ok, = _inside({new_states})\n"
            + f"    inc = hh*(({' + '.join(f'{x}*{x}' for x in xs)}) + ({' + '.join(f'n{i}*n{i}' for i in range(n))}))\n"
            + f"    return ({new_states}, ok, inc)"
        )
        src.raw(f"def _substep({args}, h):\n" + held_stages + check_and_cost)
        src.raw(f"def _rk4({args}, h):\n" + held_stages + f"    return ({new_states},)")

        def closed_loop_stage(j: int, base: list[str]) -> str:
            return (
                f"    {', '.join(f'c{j}_{i}' for i in range(m))}, = _control({', '.join(base)})\n"
                f"    {', '.join(f'k{j}_{i}' for i in range(n))}, = _f({', '.join(base)}, "
                f"{', '.join(f'c{j}_{i}' for i in range(m))})\n"
            )

        def shifted(scale: str, prev: int) -> tuple[list[str], str]:
            return [f"a{prev}_{i}" for i in range(n)], "".join(
                f"    a{prev}_{i} = {x} + {scale}*k{prev}_{i}\n" for i, x in enumerate(xs)
            )

        a1, s1 = shifted("hh", 1)
        a2, s2 = shifted("hh", 2)
        a3, s3 = shifted("h", 3)
        closed_loop_stages = (
            "    hh = 0.5*h\n"
            + closed_loop_stage(1, xs)
            + s1
            + closed_loop_stage(2, a1)
            + s2
            + closed_loop_stage(3, a2)
            + s3
            + closed_loop_stage(4, a3)
            + "    h6 = h/6.0\n"
            + "".join(f"    n{i} = {x} + h6*(k1_{i} + 2.0*(k2_{i} + k3_{i}) + k4_{i})\n" for i, x in enumerate(xs))
        )
        src.raw(f"def _closed_loop_substep({', '.join(xs)}, h):\n" + closed_loop_stages + check_and_cost)
        src.raw(f"def _closed_loop_rk4({', '.join(xs)}, h):\n" + closed_loop_stages + f"    return ({new_states},)")
        new_states_list = [f"n{i}" for i in range(n)]
        src.raw(
            f"def _lyapunov_now_and_held({', '.join(xs + zs)}, h):\n"
            f"    {', '.join(us)}, = _control({', '.join(zs)})\n"
            f"    {', '.join(new_states_list)}, = _rk4({args}, h)\n"
            f"    return (_lyapunov({', '.join(xs)})[0], _lyapunov({new_states})[0])"
        )
        src.raw(
            f"def _lyapunov_updated({', '.join(xs)}, h):\n"
            f"    {', '.join(us)}, = _control({', '.join(xs)})\n"
            f"    {', '.join(new_states_list)}, = _rk4({args}, h)\n"
            f"    return (_lyapunov({new_states})[0],)"
        )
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

    @property
    def function_choice(self) -> dict[str, str]:
        """How each transcendental function of the kernels is evaluated, ``"libm"`` or ``"numpy"``
        (:data:`etc_gym.plants.codegen.FUNCTION_CHOICES`), fixed when the plant was built."""
        return self._src.function_choice

    @property
    def forced_choice(self) -> str | dict[str, str] | None:
        """The choice forced by :func:`~etc_gym.plants.codegen.forced_function_choice` when the
        plant was built, None under the probe; copies keep it."""
        return self._src.forced_choice

    def _kernel(self, name: str, n_out: int) -> Kernel:
        return Kernel(name, self._array_ns[name], self._scalar_ns[name], n_out)

    def _manifold_function(self, order: int | None) -> None:
        if order in self._manifold_names:
            return
        name = _manifold_name(order)
        plant = self.plant
        if order is not None and order > plant.analysis.series_data.order:
            expr = analyze(plant.spec, int(order)).manifold(order)
        else:
            expr = plant.analysis.manifold(order)
        self._src.expression_function(name, self._y, list(expr), list(plant.analysis.y_symbols))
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
