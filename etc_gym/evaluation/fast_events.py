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
* the triggering function of a threshold rule (:class:`~etc_gym.baselines.rules.ThresholdRule`)
  is generated as scalar code from the rule's own condition: its ``error_term``,
  ``threshold_term`` and ``dead_zone_term`` called with quantities that write source
  (:class:`~etc_gym.evaluation.fast_terms.SourceQuantities`, the float twin of :class:`~etc_gym.baselines.rules.Quantities`),
  so the formula is written once, in the rule.  A rule that is not a threshold rule, declares
  ``compiles = False`` (:class:`~etc_gym.baselines.rules.Trig4`) or overrides the array methods
  falls back to ``rule.trigger_function`` on ``(1, n)`` arrays.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from etc_gym.evaluation.fast_codegen import (
    dense_output_lines,
    euclidean_norm_source,
    generate_dop853,
    generate_dop853_dense_output,
    generate_initial_step,
    inline_vector_field,
    linear_combination_source,
    solver_manifold_name,
    vector_field_call,
    vector_field_definition,
)
from etc_gym.evaluation.fast_terms import Source, SourceQuantities, compiles
from etc_gym.evaluation.metrics import EpisodeRecord
from etc_gym.plants.codegen import const_scalar, float_function
from etc_gym.plants.numeric import Plant

__all__ = ["simulate_fast"]

_EPS = float(np.finfo(float).eps)
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
_ORDER = 7  # DOP853's error estimator order
_ERR_EXP = -1.0 / (_ORDER + 1)

_ARITH = (ArithmeticError, ValueError, TypeError)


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
            ns["_" + fqn.replace(".", "_")] = float_function(fqn)
        ns["_const"] = const_scalar
        exec(compile("\n".join(src.lines), "<fast_events plant kernels>", "exec"), ns)
        for order in self._orders:
            ns[solver_manifold_name(order)] = ns[names[order]]
        return ns

    def _build(self) -> None:
        n = self.n
        xs = [f"x{i}" for i in range(n)]
        lines: list[str] = []
        for closed in (False, True):
            generate_dop853(lines, n, closed)
            generate_initial_step(lines, n, closed)
            name = "_rhs_cl" if closed else "_rhs_held"
            lines.append(f"def {name}(X, U):")
            lines.append(f"    {', '.join(xs)}, = X[:{n}]")
            lines.append(f"    return {vector_field_call(xs, closed)} + ({' + '.join(f'{v}*{v}' for v in xs)},)")
            lines.append("")
        generate_dop853_dense_output(lines, n)
        fdef = vector_field_definition(self.plant)
        if fdef is not None and len(fdef.args.args) == n + self.plant.m:
            lines = inline_vector_field(lines, fdef, n)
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
            lines.append(
                f"    m = min(m, {r0!r} - {euclidean_norm_source(ys_)}, {r1!r} - {euclidean_norm_source(ws_)})"
            )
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
        if not compiles(rule) or getattr(rule, "plant", None) is not self.plant:
            return self._fallback_trigger(rule)
        try:
            q = SourceQuantities()
            error, threshold = Source.of(rule.error_term(q)), Source.of(rule.threshold_term(q))
            dead_zone = rule.dead_zone_term(q)
            dead_zone = None if dead_zone is None else Source.of(dead_zone)
        except (TypeError, ValueError, NotImplementedError):  # a term the source quantities cannot write
            return self._fallback_trigger(rule)
        manifold = rule.manifold_knowledge
        xs = [f"x{i}" for i in range(n)]
        ys = [f"y{i}" for i in range(k)]
        vs = [f"v{i}" for i in range(n - k)]
        hy = [f"hy{i}" for i in range(k)]
        hv = [f"hv{i}" for i in range(n - k)]
        m_inv = np.asarray(self.plant.analysis.M_inv, dtype=float)
        body = [f"    {c} = {linear_combination_source(m_inv[i].tolist(), xs)}" for i, c in enumerate(ys + vs)]
        if manifold == "v":
            ws = vs
        else:
            order = None if manifold == "exact" else rule.order
            self.plant.kernels.for_order(order)  # generates the manifold function if needed
            if order not in self._orders:
                self._orders.add(order)
                self._compile()
            hname = solver_manifold_name(order)
            ws = [f"w{j}" for j in range(n - k)]
            body.append(f"    hm = {hname}({', '.join(ys)})")
            body += [f"    w{j} = v{j} - hm[{j}]" for j in range(n - k)]
        body += [f"    ey{i} = hy{i} - y{i}" for i in range(k)]
        body += [f"    ev{j} = hv{j} - v{j}" for j in range(n - k)]
        eys = [f"ey{i}" for i in range(k)]
        evs = [f"ev{j}" for j in range(n - k)]
        norms = {
            "ny": euclidean_norm_source(ys),
            "nw": euclidean_norm_source(ws),
            "ney": euclidean_norm_source(eys),
            "nev": euclidean_norm_source(evs),
            "ne": f"_sqrt(({' + '.join(f'{e}*{e}' for e in eys + evs)}))",
            "nx": euclidean_norm_source(xs),
        }
        body += [f"    {name} = {norms[name]}" for name in norms if name in q.used]
        body.append(f"    g = {error.text} - {threshold.wrapped}")
        if dead_zone is not None:
            body.append(f"    g = min(g, {dead_zone.text})")
        body.append("    return g")
        held = ", ".join(hy + hv)
        src = f"def _trig({held}, tau, {', '.join(xs)}):\n" + "\n".join(body) + "\n\n"
        # the same at a point of a step's dense output (one call per root-finder iteration)
        src += f"def _trig_dense({held}, X, F, th, h, tau):\n" + "\n".join(dense_output_lines(n) + body) + "\n"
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
