"""Fast continuous monitoring: the solver behind :func:`etc_gym.evaluation.continuous.simulate_exact`.

Same semantics as the ``solve_ivp`` reference (``simulate_exact(..., solver="solve_ivp")``):
segments of the held-input ODE between events, the event at the first upward zero crossing of
the rule's triggering function, leaving the domain is terminal, ``V`` growth on the sample grid
from dense output, ``J = int |x|^2 dt`` as an extra state.  Everything runs on Python floats in
code generated for the plant:

* the stepper is scipy's DOP853 re-done on floats: the same tableau (read from
  ``scipy.integrate._ivp.dop853_coefficients``), the same error norm over the ``n + 1`` states
  incl. ``J``, the same step controller (safety 0.9, factors 0.2..10, no growth after a
  rejection, ``min_step``), the same 7th-order dense output (3 extra stages, computed only for
  steps with an event or a grid sample), and every segment starts with scipy's
  ``select_initial_step``, as ``solve_ivp`` restarted at each event does.  So the step sequence
  and the truncation errors are the reference's: event times agree to ~1e-11 s on Example 1.
  One generated function does a whole step (12 stages, error norm), another the dense
  coefficients; the vector field is the plant's generated kernel source
  (:meth:`~etc_gym.plants.kernels.PlantKernels.scalar_source`) inlined at every stage, with
  ``math`` functions in place of numpy ufuncs.
* events: after each accepted step the triggering function (and the domain margin) is evaluated
  at the step end; an upward crossing (``g_old <= 0 <= g_new``; the margin: downward) is located
  by Brent's method (a port of scipy's ``brentq``, ``xtol = rtol = 4 eps``) on the step's dense
  output, as ``solve_ivp`` does; the earliest root of the step ends the segment (a tie is the
  trigger's).
* the triggering function of the threshold rules of :mod:`etc_gym.baselines.rules`
  (:class:`SigmaSF`, :class:`RemarkProp3`, :class:`Trig4Simple`, :class:`Imp2`, matched by exact
  class, from their public parameters) is generated as scalar code; any other rule falls back
  to ``rule.trigger_function`` on ``(1, n)`` arrays.
"""

from __future__ import annotations

import ast
import copy
import math
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from etc_gym.baselines.rules import Imp2, RemarkProp3, SigmaSF, Trig4Simple
from etc_gym.evaluation.metrics import EpisodeRecord
from etc_gym.plants.codegen import _const_scalar, _resolve
from etc_gym.plants.numeric import Plant

__all__ = ["simulate_fast"]

_EPS = float(np.finfo(float).eps)
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
_ORDER = 7  # DOP853's error estimator order
_ERR_EXP = -1.0 / (_ORDER + 1)

# numpy functions of the plant's kernel source -> math equivalents on floats
_MATH_NAMES = {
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
_ARITH = (ArithmeticError, ValueError, TypeError)


def _lin(coefs: list[float], names: list[str]) -> str:
    terms = [f"{c!r}*{v}" for c, v in zip(coefs, names) if c != 0.0]
    return " + ".join(terms) if terms else "0.0"


def _norm_src(names: list[str]) -> str:
    if len(names) == 1:
        return f"abs({names[0]})"
    return "_sqrt(" + " + ".join(f"{v}*{v}" for v in names) + ")"


def _gen_initial_step(lines: list[str], n: int, closed: bool) -> None:
    """scipy's ``select_initial_step`` (``max_step = inf``) as straight-line code; ``p = 1/(order+1)``."""
    m = n + 1
    tag = "cl" if closed else "held"
    lines.append(f"def _init_{tag}(X, F0, U, interval, rtol, atol, p):")
    lines.append("    if interval == 0.0:")
    lines.append("        return 0.0")
    lines.append(f"    {', '.join(f'X{i}' for i in range(m))}, = X")
    lines.append(f"    {', '.join(f'F{i}' for i in range(m))}, = F0")
    for i in range(m):
        lines.append(f"    c{i} = atol + abs(X{i})*rtol")
    lines.append(f"    d0 = _sqrt(({' + '.join(f'(X{i}/c{i})**2' for i in range(m))})/{float(m)!r})")
    lines.append(f"    d1 = _sqrt(({' + '.join(f'(F{i}/c{i})**2' for i in range(m))})/{float(m)!r})")
    lines.append("    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01*d0/d1")
    lines.append("    if h0 > interval:")
    lines.append("        h0 = interval")
    ys = [f"Y{i}" for i in range(n)]
    for i in range(n):
        lines.append(f"    Y{i} = X{i} + h0*F{i}")
    lines.append(f"    {', '.join(f'G{i}' for i in range(n))}, = {_f_call(ys, closed)}")
    lines.append(f"    G{n} = {' + '.join(f'{v}*{v}' for v in ys)}")
    lines.append(f"    d2 = _sqrt(({' + '.join(f'((G{i} - F{i})/c{i})**2' for i in range(m))})/{float(m)!r})/h0")
    lines.append("    if d1 <= 1e-15 and d2 <= 1e-15:")
    lines.append("        h1 = max(1e-6, h0*1e-3)")
    lines.append("    else:")
    lines.append("        h1 = (0.01/max(d1, d2))**p")
    lines.append("    return min(100*h0, h1, interval)")
    lines.append("")


def _interp_lines(n: int) -> list[str]:
    """Lines setting ``x0..`` to the dense output at ``th`` (as ``_interp_x``)."""
    out = ["    th1 = 1 - th"]
    for i in range(n):
        b = 7 * i
        out.append(
            f"    x{i} = ((((((F[{b + 6}]*th + F[{b + 5}])*th1 + F[{b + 4}])*th + F[{b + 3}])*th1 + F[{b + 2}])*th"
            f" + F[{b + 1}])*th1 + F[{b}])*th + X[{i}]"
        )
    return out


def _f_definition(plant: Any) -> Any:
    """The AST of the plant's generated ``_f`` (straight-line code), or None."""
    src = plant.kernels.scalar_source()
    try:
        tree = ast.parse("\n".join(src.lines))
    except SyntaxError:
        return None
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == "_f":
            body = node.body
            ok = (
                all(
                    isinstance(st, ast.Assign) and len(st.targets) == 1 and isinstance(st.targets[0], ast.Name)
                    for st in body[:-1]
                )
                and isinstance(body[-1], ast.Return)
                and isinstance(body[-1].value, ast.Tuple)
            )
            return node if ok else None
    return None


def _inline_vector_field(lines: list[str], fdef: Any, n: int) -> list[str]:
    """Replace the lines ``K.., = _f(a.., *U)`` / ``_f(a.., *_control(a..))`` by the body of ``_f``
    (temporaries renamed per site): saves a call and a tuple per stage."""
    params = [a.arg for a in fdef.args.args]
    mu = len(params) - n
    held_u = [f"U_{j}" for j in range(mu)]
    out: list[str] = []
    site = 0

    class Rename(ast.NodeTransformer):
        def __init__(self, mapping: dict[str, str]) -> None:
            self.mapping = mapping

        def visit_Name(self, node: ast.Name) -> ast.Name:
            return ast.copy_location(ast.Name(id=self.mapping.get(node.id, node.id), ctx=node.ctx), node)

    for line in lines:
        stripped = line.strip()
        if line.startswith("def ") and "_held(" in line and mu:
            out.append(line)
            out.append(f"    {', '.join(held_u)}, = U")
            continue
        if "= _f(" not in stripped or stripped.startswith("return"):
            out.append(line)
            continue
        node: Any = ast.parse(stripped).body[0]
        call = node.value
        targets = [e.id for e in node.targets[0].elts]
        xargs = [ast.unparse(a) for a in call.args[:-1]]
        star = call.args[-1].value
        indent = line[: len(line) - len(line.lstrip())]
        site += 1
        if isinstance(star, ast.Name):
            uargs = held_u
        else:
            uargs = [f"_u{j}_{site}" for j in range(mu)]
            out.append(f"{indent}{', '.join(uargs)}, = {ast.unparse(star)}")
        mapping = dict(zip(params, xargs + uargs))
        body = copy.deepcopy(fdef.body)
        for st in body[:-1]:
            mapping[st.targets[0].id] = f"{st.targets[0].id}_{site}"
        body = [Rename(mapping).visit(st) for st in body]
        for st in body[:-1]:
            out.append(indent + ast.unparse(st))
        out.append(f"{indent}{', '.join(targets)}, = {ast.unparse(body[-1].value)}")
    return out


def _manifold_name(order: Any) -> str:
    return "_h_exact" if order is None else f"_h_{int(order)}"


def _f_call(args: list[str], closed: bool) -> str:
    if closed:
        return f"_f({', '.join(args)}, *_control({', '.join(args)}))"
    return f"_f({', '.join(args)}, *U)"


def _stage_lines(lines: list[str], n: int, closed: bool, s: int, coefs: list[float]) -> None:
    """Stage ``s`` (0-based): ``K_s = f(X + (sum_j a_j K_j) h)`` with ``|x|^2`` as last component."""
    for i in range(n):  # the cost state J does not enter f: its stage value is not needed
        comb = " + ".join(f"{c!r}*K{j}_{i}" for j, c in enumerate(coefs) if c != 0.0) or "0.0"
        lines.append(f"    a{i} = X{i} + ({comb})*h")
    ax = [f"a{i}" for i in range(n)]
    lines.append(f"    {', '.join(f'K{s}_{i}' for i in range(n))}, = {_f_call(ax, closed)}")
    lines.append(f"    K{s}_{n} = {' + '.join(f'{v}*{v}' for v in ax)}")


def _dop853_coefficients() -> Any:
    from scipy.integrate._ivp import dop853_coefficients as d  # the tableau only (data)

    return d


def _gen_dop853(lines: list[str], n: int, closed: bool) -> None:
    """DOP853 step as scipy's: returns ``err, Y, f(Y), K`` (the 13 stages, flat, for the dense output)."""
    d = _dop853_coefficients()
    m = n + 1
    ns = d.N_STAGES
    A, B, E3, E5, D, C = (np.asarray(v, dtype=float) for v in (d.A, d.B, d.E3, d.E5, d.D, d.C))
    tag = "cl" if closed else "held"
    X = [f"X{i}" for i in range(m)]
    lines.append(f"def _step_{tag}(h, X, K0, U, rtol, atol):")
    lines.append(f"    {', '.join(X)}, = X")
    lines.append(f"    {', '.join(f'K0_{i}' for i in range(m))}, = K0")
    for s in range(1, ns):
        _stage_lines(lines, n, closed, s, A[s, :s].tolist())
    for i in range(m):
        comb = " + ".join(f"{c!r}*K{j}_{i}" for j, c in enumerate(B.tolist()) if c != 0.0)
        lines.append(f"    Y{i} = X{i} + h*({comb})")
    ys = [f"Y{i}" for i in range(n)]
    lines.append(f"    {', '.join(f'K{ns}_{i}' for i in range(n))}, = {_f_call(ys, closed)}")
    lines.append(f"    K{ns}_{n} = {' + '.join(f'{v}*{v}' for v in ys)}")
    for i in range(m):
        lines.append(f"    sc = abs(X{i})")
        lines.append(f"    sy = abs(Y{i})")
        lines.append("    if sy > sc:")
        lines.append("        sc = sy")
        lines.append("    sc = atol + sc*rtol")
        for tagE, E in (("e5", E5), ("e3", E3)):
            comb = " + ".join(f"{c!r}*K{j}_{i}" for j, c in enumerate(E.tolist()) if c != 0.0)
            lines.append(f"    {tagE}_{i} = ({comb})/sc")
    lines.append(f"    s5 = {' + '.join(f'e5_{i}*e5_{i}' for i in range(m))}")
    lines.append(f"    s3 = {' + '.join(f'e3_{i}*e3_{i}' for i in range(m))}")
    lines.append("    if s5 == 0.0 and s3 == 0.0:")
    lines.append("        err = 0.0")
    lines.append("    else:")
    lines.append(f"        err = abs(h)*s5/_sqrt((s5 + 0.01*s3)*{float(m)!r})")
    kflat = ", ".join(f"K{s}_{i}" for s in range(ns + 1) for i in range(m))
    lines.append(
        f"    return err, ({', '.join(f'Y{i}' for i in range(m))},), "
        f"({', '.join(f'K{ns}_{i}' for i in range(m))},), ({kflat},)"
    )
    lines.append("")
    # dense output: three extra stages and the 7 interpolation rows F (scipy's Dop853DenseOutput)
    lines.append(f"def _dense_{tag}(h, X, Y, K, U):")
    lines.append(f"    {', '.join(X)}, = X")
    lines.append(f"    {', '.join(f'K{s}_{i}' for s in range(ns + 1) for i in range(m))}, = K")
    for s in range(ns + 1, d.N_STAGES_EXTENDED):
        _stage_lines(lines, n, closed, s, A[s, :s].tolist())
    outs = []
    for i in range(m):
        lines.append(f"    F0_{i} = Y[{i}] - X{i}")
        lines.append(f"    F1_{i} = h*K0_{i} - F0_{i}")
        lines.append(f"    F2_{i} = 2*F0_{i} - h*(K{ns}_{i} + K0_{i})")
        for r in range(D.shape[0]):
            comb = " + ".join(f"{c!r}*K{j}_{i}" for j, c in enumerate(D[r].tolist()) if c != 0.0)
            lines.append(f"    F{3 + r}_{i} = h*({comb})")
        outs += [f"F{r}_{i}" for r in range(d.INTERPOLATOR_POWER)]
    lines.append(f"    return ({', '.join(outs)},)")
    lines.append("")


def _gen_dop853_interp(lines: list[str], n: int) -> None:
    """scipy's ``Dop853DenseOutput``: Horner in ``x`` and ``1 - x`` alternately over ``F6 .. F0``."""
    for name, count in (("_interp", n + 1), ("_interp_x", n)):
        lines.append(f"def {name}(x, h, X, F):")
        lines.append("    x1 = 1 - x")
        outs = []
        for i in range(count):
            b = 7 * i
            outs.append(
                f"((((((F[{b + 6}]*x + F[{b + 5}])*x1 + F[{b + 4}])*x + F[{b + 3}])*x1 + F[{b + 2}])*x"
                f" + F[{b + 1}])*x1 + F[{b}])*x + X[{i}]"
            )
        lines.append(f"    return ({', '.join(outs)},)")
        lines.append("")


class _PlantCode:
    """Float code for one plant: the plant's kernel source with ``math`` functions plus the
    generated stepper, dense output, domain margin and triggering functions."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.n, self.k = plant.n, plant.k
        self._orders: set[Any] = set()
        self._build()

    # -- compilation -------------------------------------------------------------------------
    def _plant_namespace(self) -> dict[str, Any]:
        """``_f``, ``_control``, ``_to_yv``, ``_to_yw`` and ``_h_<order>`` (manifolds) on floats.

        The plant's generated kernel source (:meth:`PlantKernels.scalar_source`) executed with
        ``math`` functions in place of numpy ufuncs (about 3x faster on floats).
        """
        kern = self.plant.kernels
        names = {order: kern.manifold_function_name(order) for order in self._orders}
        src = kern.scalar_source()
        ns: dict[str, Any] = {}
        for fqn in src.names | {"numpy.sqrt"}:
            ns["_" + fqn.replace(".", "_")] = _MATH_NAMES.get(fqn) or _resolve(fqn, True)
        ns["_const"] = _const_scalar
        exec(compile("\n".join(src.lines), "<fast_events plant kernels>", "exec"), ns)
        for order in self._orders:
            ns[_manifold_name(order)] = ns[names[order]]
        return ns

    def _build(self) -> None:
        n = self.n
        xs = [f"x{i}" for i in range(n)]
        lines: list[str] = []
        for closed in (False, True):
            _gen_dop853(lines, n, closed)
            _gen_initial_step(lines, n, closed)
            name = "_rhs_cl" if closed else "_rhs_held"
            lines.append(f"def {name}(X, U):")
            lines.append(f"    {', '.join(xs)}, = X[:{n}]")
            lines.append(f"    return {_f_call(xs, closed)} + ({' + '.join(f'{v}*{v}' for v in xs)},)")
            lines.append("")
        _gen_dop853_interp(lines, n)
        fdef = _f_definition(self.plant)
        if fdef is not None and len(fdef.args.args) == n + self.plant.m:
            lines = _inline_vector_field(lines, fdef, n)
        # domain margin (as exact_events.domain_margin)
        plant = self.plant
        terms = []
        for i, x in enumerate(xs):
            lo, hi = float(plant.domain_low[i]), float(plant.domain_high[i])
            if math.isfinite(lo):
                terms.append(f"{x} - {lo!r}")
            if math.isfinite(hi):
                terms.append(f"{hi!r} - {x}")
        lines.append(f"def _margin({', '.join(xs)}):")
        if not terms:
            terms = ["float('inf')"]
        lines.append(f"    m = min({', '.join(terms)}, float('inf'))")
        if plant.spec.yw_domain is not None:
            k = self.k
            ys_ = [f"y{i}" for i in range(k)]
            ws_ = [f"w{i}" for i in range(n - k)]
            r0, r1 = (float(r) for r in plant.spec.yw_domain)
            lines.append(f"    {', '.join(ys_ + ws_)}, = _to_yw({', '.join(xs)})")
            lines.append(f"    m = min(m, {r0!r} - {_norm_src(ys_)}, {r1!r} - {_norm_src(ws_)})")
        lines.append("    return m")
        lines.append("")
        self._own_lines = lines
        self._compile()

    def _compile(self) -> None:
        ns = self._plant_namespace()
        ns["_sqrt"] = math.sqrt
        exec(compile("\n".join(self._own_lines), "<fast_events stepper>", "exec"), ns)
        self.ns = ns
        self.step_held = ns["_step_held"]
        self.step_cl = ns["_step_cl"]
        self.init_held = ns["_init_held"]
        self.init_cl = ns["_init_cl"]
        self.dense_held = ns["_dense_held"]
        self.dense_cl = ns["_dense_cl"]
        self.interp = ns["_interp"]
        self.interp_x = ns["_interp_x"]
        self.rhs_held = ns["_rhs_held"]
        self.rhs_cl = ns["_rhs_cl"]
        self.margin = ns["_margin"]
        self.control = ns["_control"]
        self.to_yv = ns["_to_yv"]

    # -- triggering functions --------------------------------------------------------------
    def trigger_factory(self, rule: Any) -> Callable[[tuple], tuple[Callable, Callable]]:
        """``make(x_held) -> (g, g_dense)``: the rule's triggering function ``g(tau, *x)`` and the
        same at a dense-output point, ``g_dense(X, F, th, h, tau)``
        (generated afresh on every call, ~1 ms: the rule's parameters are read each time)."""
        return self._make_trigger(rule)

    def _make_trigger(self, rule: Any) -> Callable[[tuple], tuple[Callable, Callable]]:
        n, k = self.n, self.k
        kind = type(rule)
        if kind not in (SigmaSF, RemarkProp3, Trig4Simple, Imp2) or getattr(rule, "plant", None) is not self.plant:
            return self._fallback_trigger(rule)
        manifold = rule.manifold_knowledge
        xs = [f"x{i}" for i in range(n)]
        ys = [f"y{i}" for i in range(k)]
        vs = [f"v{i}" for i in range(n - k)]
        hy = [f"hy{i}" for i in range(k)]
        hv = [f"hv{i}" for i in range(n - k)]
        m_inv = np.asarray(self.plant.analysis.M_inv, dtype=float)
        body = [f"    {c} = {_lin(m_inv[i].tolist(), xs)}" for i, c in enumerate(ys + vs)]
        if manifold == "v":
            ws = vs
        else:
            order = None if manifold == "exact" else rule.order
            self.plant.kernels.for_order(order)  # generates the manifold function if needed
            if order not in self._orders:
                self._orders.add(order)
                self._compile()
            hname = _manifold_name(order)
            ws = [f"w{j}" for j in range(n - k)]
            body.append(f"    hm = {hname}({', '.join(ys)})")
            body += [f"    w{j} = v{j} - hm[{j}]" for j in range(n - k)]
        body += [f"    ey{i} = hy{i} - y{i}" for i in range(k)]
        body += [f"    ev{j} = hv{j} - v{j}" for j in range(n - k)]
        body.append(f"    ny = {_norm_src(ys)}")
        body.append(f"    nw = {_norm_src(ws)}")
        eys = [f"ey{i}" for i in range(k)]
        evs = [f"ev{j}" for j in range(n - k)]
        sigma = float(rule.sigma)
        full_err = f"_sqrt(({' + '.join(f'{e}*{e}' for e in eys + evs)}))"
        if kind in (SigmaSF, RemarkProp3):
            body.append(f"    g = {_norm_src(evs)} - {sigma!r}*(nw + ny**{float(rule.exponent)!r})")
            if rule.dead_zone_radius is not None:
                body.append(f"    g = min(g, ny - {float(rule.dead_zone_radius)!r})")
        elif kind is Trig4Simple:
            if manifold == "exact":
                body.append(f"    g = {full_err} - {sigma!r}*_sqrt(ny*ny + nw*nw)")
            else:
                body.append(f"    g = {full_err} - {sigma!r}*(ny + nw)")
        else:  # Imp2
            body.append(f"    g = {full_err} - {sigma!r}*(nw + ny**{float(rule.p + 1)!r})")
            body.append(f"    g = min(g, _sqrt(ny*ny + nw*nw) - {float(rule.ball_radius)!r})")
        body.append("    return g")
        held = ", ".join(hy + hv)
        src = f"def _trig({held}, tau, {', '.join(xs)}):\n" + "\n".join(body) + "\n\n"
        # the same at a point of a step's dense output (one call per root-finder iteration)
        src += f"def _trig_dense({held}, X, F, th, h, tau):\n" + "\n".join(_interp_lines(n) + body) + "\n"
        ns = dict(self.ns)
        exec(compile(src, f"<fast_events trigger {rule.name}>", "exec"), ns)
        trig, trig_dense, to_yv = ns["_trig"], ns["_trig_dense"], self.to_yv

        def make(x_held: tuple) -> tuple[Callable, Callable]:
            yv = to_yv(*x_held)
            return partial(trig, *yv), partial(trig_dense, *yv)

        return make

    def _fallback_trigger(self, rule: Any) -> Callable[[tuple], tuple[Callable, Callable]]:
        fn, interp_x = rule.trigger_function, self.interp_x

        def make(x_held: tuple) -> tuple[Callable, Callable]:
            held = np.array([x_held], dtype=float)

            def g(tau: float, *x: float) -> float:
                return float(fn(np.array([x], dtype=float), held, np.array([tau]))[0])

            def g_dense(X: tuple, F: tuple, th: float, h: float, tau: float) -> float:
                return g(tau, *interp_x(th, h, X, F))

            return g, g_dense

        return make


_CODE: dict[int, tuple[Plant, _PlantCode]] = {}


def _plant_code(plant: Plant) -> _PlantCode:
    """The generated code of ``plant`` (cached per plant object)."""
    entry = _CODE.get(id(plant))
    if entry is None or entry[0] is not plant:
        entry = (plant, _PlantCode(plant))
        _CODE[id(plant)] = entry
    return entry[1]


def _brentq(f: Callable[[float], float], xa: float, xb: float, fa: float, fb: float) -> float:
    """Brent's root finder on ``[xa, xb]`` with known end values (port of scipy's C ``brentq``,
    ``xtol = rtol = 4 eps``)."""
    xtol = rtol = 4 * _EPS
    xpre, xcur, fpre, fcur = xa, xb, fa, fb
    if fpre == 0.0:
        return xpre
    if fcur == 0.0:
        return xcur
    xblk = fblk = spre = scur = 0.0
    for _ in range(100):
        if fpre != 0.0 and fcur != 0.0 and ((fpre < 0.0) != (fcur < 0.0)):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (xtol + rtol * abs(xcur)) / 2
        sbis = (xblk - xcur) / 2
        if fcur == 0.0 or abs(sbis) < delta:
            return xcur
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:
                stry = -fcur * (xcur - xpre) / (fcur - fpre)
            else:
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2 * abs(stry) < min(abs(spre), 3 * abs(sbis) - delta):
                spre, scur = scur, stry
            else:
                spre = scur = sbis
        else:
            spre = scur = sbis
        xpre, fpre = xcur, fcur
        if abs(scur) > delta:
            xcur += scur
        else:
            xcur += delta if sbis > 0 else -delta
        fcur = f(xcur)
    return xcur


def _rms(values: list[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values))


def _initial_step(
    rhs: Callable, y0: tuple, f0: tuple, u: Any, interval: float, rtol: float, atol: float, order: int
) -> float:
    """scipy's ``select_initial_step`` (``order``: the error estimator's)."""
    if interval == 0:
        return 0.0
    scale = [atol + abs(v) * rtol for v in y0]
    d0 = _rms([v / s for v, s in zip(y0, scale)])
    d1 = _rms([v / s for v, s in zip(f0, scale)])
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    h0 = min(h0, interval)
    y1 = tuple(v + h0 * d for v, d in zip(y0, f0))
    f1 = rhs(y1, u)
    d2 = _rms([(a - b) / s for a, b, s in zip(f1, f0, scale)]) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1 / (order + 1))
    return min(100 * h0, h1, interval)


def simulate_fast(
    rule: Any,
    kind: str,
    plant: Plant,
    x0: np.ndarray,
    horizon: float,
    sample_period: float,
    rtol: float,
    atol: float,
    zeno_floor: float,
    max_events: int,
    violation_tolerance: float,
    record_trajectory: bool,
) -> EpisodeRecord:
    """One episode of ``rule`` (monitored as ``kind``) with exact event detection.

    The engine of :func:`etc_gym.evaluation.continuous.simulate_exact` (which checks the
    arguments and documents them); the ``solve_ivp`` reference there has the same semantics.
    """
    n = plant.n
    horizon = float(horizon)
    grid_arr = np.arange(0.0, horizon + 0.5 * sample_period, sample_period)
    grid_arr = grid_arr[grid_arr <= horizon + 1e-12]
    grid = grid_arr.tolist()
    n_grid = len(grid)
    samples: list[tuple] = []  # grid states, in grid order
    sample_held: list[tuple] = []

    code = _plant_code(plant)
    interp, interp_x, margin, control = code.interp, code.interp_x, code.margin, code.control
    closed = kind == "continuous"
    step = code.step_cl if closed else code.step_held
    dense = code.dense_cl if closed else code.dense_held
    init = code.init_cl if closed else code.init_held
    p_init = 1.0 / (_ORDER + 1)
    rhs = code.rhs_cl if closed else code.rhs_held
    make_trigger = code.trigger_factory(rule) if kind == "event" else None
    period = float(rule.period) if kind == "periodic" else 0.0

    t = 0.0
    X: tuple = tuple(x0.tolist()) + (0.0,)
    event_times = [0.0]
    next_sample = 0
    failed = False
    truncated = False
    inf = math.inf
    while t < horizon:
        held = X[:n]
        t_i = t
        U = () if closed else control(*held)
        t_end = min(horizon, t_i + period) if kind == "periodic" else horizon
        g, gd = make_trigger(held) if make_trigger is not None else (None, None)
        try:
            K1 = rhs(X, U)
        except _ARITH:
            K1 = (math.nan,) * (n + 1)
        g_old = g(0.0, *held) if g is not None else -inf
        m_old = margin(*held)
        # every segment starts with select_initial_step, as solve_ivp restarted at each event
        try:
            h_abs = init(X, K1, U, t_end - t, rtol, atol, p_init)
        except _ARITH:
            h_abs = _initial_step(rhs, X, K1, U, t_end - t, rtol, atol, _ORDER)
        while True:  # steps of one segment
            rejected = False
            min_step = 10 * abs(math.nextafter(t, inf) - t)
            if h_abs < min_step:
                h_abs = min_step
            while True:
                if h_abs < min_step:
                    raise RuntimeError(f"simulate_exact: step size too small at t={t:.6g}")
                t_new = t + h_abs
                if t_new > t_end:
                    t_new = t_end
                h = t_new - t
                h_abs = abs(h)
                try:
                    err, Y, K7, S = step(h, X, K1, U, rtol, atol)
                except _ARITH:
                    err = inf
                if err < 1:
                    if err == 0:
                        factor = _MAX_FACTOR
                    else:
                        factor = min(_MAX_FACTOR, _SAFETY * err**_ERR_EXP)
                    if rejected:
                        factor = min(1.0, factor)
                    h_abs *= factor
                    break
                h_abs *= max(_MIN_FACTOR, _SAFETY * (err**_ERR_EXP if err == err else 0.0))
                rejected = True
            Yx = Y[:n]
            g_new = g(t_new - t_i, *Yx) if g is not None else -inf
            m_new = margin(*Yx)
            t_root = inf
            hit_domain = False
            t_old = t
            Q = None
            if g_old <= 0.0 and g_new >= 0.0:
                Q = dense(h, X, Y, S, U)

                def gt(tt: float, _t0=t_old, _h=h, _X=X, _Q=Q, _ti=t_i, _gd=gd) -> float:
                    return _gd(_X, _Q, (tt - _t0) / _h, _h, tt - _ti)

                t_root = _brentq(gt, t_old, t_new, g_old, g_new)
            if m_old >= 0.0 and m_new <= 0.0:
                if Q is None:
                    Q = dense(h, X, Y, S, U)

                def mt(tt: float, _t0=t_old, _h=h, _X=X, _Q=Q) -> float:
                    return margin(*interp_x((tt - _t0) / _h, _h, _X, _Q))

                t_dom = _brentq(mt, t_old, t_new, m_old, m_new)
                if t_dom < t_root:  # scipy sorts the roots (stable: a tie is the trigger's)
                    hit_domain = True
                    t_root = t_dom
            if t_root < inf:
                t_stop = t_root
                X_stop = interp((t_root - t_old) / h, h, X, Q)
            else:
                t_stop = t_new
                X_stop = Y
            seg_end = t_root < inf or t_new >= t_end
            # grid samples of this step (slack 1e-12 at the end of a segment, as simulate_exact)
            limit = t_stop + 1e-12 if seg_end else t_stop
            while next_sample < n_grid and grid[next_sample] <= limit:
                ts = grid[next_sample]
                if ts < t_old:
                    ts = t_old
                elif ts > t_stop:
                    ts = t_stop
                if Q is None:
                    Q = dense(h, X, Y, S, U)
                samples.append(interp_x((ts - t_old) / h, h, X, Q))
                if record_trajectory:
                    sample_held.append(held)
                next_sample += 1
            t, X = t_stop, X_stop
            if seg_end:
                break
            K1, g_old, m_old = K7, g_new, m_new
        total = sum(X)  # finite iff every component is (the states are bounded by the domain)
        if hit_domain or total - total != 0.0:
            failed = True
            break
        if kind == "periodic" and t < horizon - 1e-12:
            event_times.append(t)
        elif kind == "event" and t_root < inf:
            event_times.append(t)
        if len(event_times) > max_events:
            truncated = True
            break
        if kind in ("continuous", "never"):
            break
    duration = t
    grid_states = np.array(samples, dtype=float).reshape(-1, n)
    valid = ~np.isnan(grid_states[:, 0])
    grid_states = grid_states[valid]
    if grid_states.shape[0]:
        v = plant.lyapunov(grid_states)
        growth = v[1:] > v[:-1] * (1.0 + violation_tolerance) + 1e-12
        violations = int(growth.sum())
    else:
        violations = 0
    trajectory = None
    if record_trajectory:
        trajectory = {
            "time": grid_arr[: valid.size][valid],
            "state": grid_states,
            "held_state": np.array(sample_held, dtype=float).reshape(-1, n)[valid],
        }
    return EpisodeRecord(
        initial_state=x0.copy(),
        event_times=np.array(event_times),
        floor_period=zeno_floor,
        duration=duration,
        steps=int(max(grid_states.shape[0] - 1, 0)),
        violations=violations,
        failed=failed,
        cost=float(X[n]),
        final_state=np.array(X[:n], dtype=float),
        trajectory=trajectory,
        truncated_by_max_events=truncated,
    )
