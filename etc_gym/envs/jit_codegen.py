"""The generated source of a plant's compiled loops (the batched nominal step, the shield's
predictions) and its staged form.
"""

from __future__ import annotations

import inspect
from typing import TYPE_CHECKING, Any

import numpy as np

from etc_gym.envs.reward import error_term, error_term_one, reward_terms
from etc_gym.plants.codegen import numpy_function

if TYPE_CHECKING:
    from etc_gym.plants.numeric import Plant
from etc_gym.envs.jit_module import _module


def _compile(plant: Plant, parallel: bool = False) -> dict[str, Any]:
    import numba

    from etc_gym.envs.observation import LOG_FLOOR

    kernels = plant.kernels
    n, m = plant.n, plant.m
    xs = [f"x{i}" for i in range(n)]
    zs = [f"z{i}" for i in range(n)]
    us = [f"u{i}" for i in range(m)]
    ns_ = [f"n{i}" for i in range(n)]
    loop = f"    for b in {'numba.prange' if parallel else 'range'}(X.shape[0]):"
    load_x = [f"        x{i} = X[b, {i}]" for i in range(n)]
    weights = [
        "    update_cost, state_cost, failure_cost, error_cost, sigma, tolerance = (",
        "        weights[0], weights[1], weights[2], weights[3], weights[4], 1.0 + weights[5])",
    ]
    select = [  # update (u = K(x), t_i = t) or hold, per episode
        "        upd = update[b]",
        "        if upd:",
        *[f"            z{i} = x{i}" for i in range(n)],
        f"            {', '.join(us)}, = _control({', '.join(xs)})",
        "            inter[b] = T[b] - TL[b]",
        "            tl = T[b]",
        "        else:",
        *[f"            z{i} = Z[b, {i}]" for i in range(n)],
        *[f"            u{j} = U[b, {j}]" for j in range(m)],
        "            inter[b] = np.nan",
        "            tl = TL[b]",
    ]

    def substep_outcome(indent: str) -> list[str]:
        """After an RK4 step to ``n..`` with ``ok`` and ``inc``: as integrate_held_unchecked."""
        return [
            f"{indent}if not ok:",
            f"{indent}    fail = True",
            f"{indent}    if not ({' and '.join(f'np.isfinite({v})' for v in ns_)}):",
            f"{indent}        nonfin = True",
            *[f"{indent}        n{i} = x{i}" for i in range(n)],
            f"{indent}        sq = {' + '.join(f'{x}*{x}' for x in xs)}",
            f"{indent}        inc = (0.5 * h) * (sq + sq)",
        ]

    integrate = [
        "        c = 0.0",
        "        fail = False",
        "        nonfin = False",
        "        for s in range(substeps):",
        f"            {', '.join(ns_)}, ok, inc = _substep({', '.join(xs + us)}, h)",
        *substep_outcome("            "),
        "            c = inc if s == 0 else c + inc",
        *[f"            x{i} = n{i}" for i in range(n)],
        "            if fail:",
        "                break",
    ]
    outputs = [
        f"        v, en, ev, ts, yw = _diagnostics({', '.join(xs + zs)})",
        *[f"        Xo[b, {i}] = x{i}" for i in range(n)],
        *[f"        Zo[b, {i}] = z{i}" for i in range(n)],
        *[f"        Uo[b, {j}] = u{j}" for j in range(m)],
        "        t = T[b] + dt",
        "        To[b] = t",
        "        TLo[b] = tl",
        "        So[b] = S[b] + 1",
        "        cost[b] = c",
        "        failed[b] = fail",
        "        non_finite[b] = nonfin",
        "        diag[0, b] = v",
        "        diag[1, b] = en",
        "        diag[2, b] = ev",
        "        diag[3, b] = ts",
        "        diag[4, b] = yw",
        *[f"        obs[b, {i}] = x{i}" for i in range(n)],
        *[f"        obs[b, {n + i}] = z{i} - x{i}" for i in range(n)],
        f"        obs[b, {2 * n}] = t - tl",
        f"        logs[0, b] = ev + {LOG_FLOOR!r}",
        f"        logs[1, b] = ts + {LOG_FLOOR!r}",
        f"        logs[2, b] = yw + {LOG_FLOOR!r}",
        # the reward of etc_gym.envs.reward, compiled from its source (as the numpy and float steps compute it)
        "        t_error = error_term_one(fail, en, error_cost, dt)",
        "        t_update, t_state, t_failure, t_error, r = reward_terms(",
        "            upd, c, fail, t_error, update_cost, state_cost, failure_cost)",
        "        terms[0, b] = t_update",
        "        terms[1, b] = t_state",
        "        terms[2, b] = t_failure",
        "        terms[3, b] = t_error",
        "        reward[b] = r",
        "        threshold[b] = sigma * ts",
        "        violation[b] = v > VB[b] * tolerance + 1e-12",
    ]
    outputs_args = (
        "dt, weights, Xo, Zo, Uo, To, TLo, So, inter, cost, failed, non_finite, diag, obs, logs, terms, reward, "
        "threshold, violation"
    )
    body = [
        f"def _nominal_step(X, Z, U, T, TL, S, VB, update, h, substeps, {outputs_args}):",
        *weights,
        loop,
        *load_x,
        *select,
        *integrate,
        *outputs,
        "",
        "def _shield_now_and_held(X, Z, h, v_now, v_held):",
        "    for b in range(X.shape[0]):",
        f"        v_now[b], v_held[b] = _lyapunov_now_and_held({', '.join(f'X[b, {i}]' for i in range(n))}, "
        f"{', '.join(f'Z[b, {i}]' for i in range(n))}, h)",
        "",
        "def _shield_updated(X, h, v_updated):",
        "    for b in range(X.shape[0]):",
        f"        v_updated[b] = _lyapunov_updated({', '.join(f'X[b, {i}]' for i in range(n))}, h)[0]",
    ]
    src = kernels.scalar_source()
    hoisted = _hoist_vector_field(src, n)
    if hoisted is not None:
        # The RK4 stages in passes over the batch, numpy's ufuncs between them (see _staged_step).
        f_text, groups = hoisted
        k = groups[-1][2]
        hs = ", ".join(f"H[{i}, b]" for i in range(k))
        ks = [f"k{i}" for i in range(n)]
        qs = [f"q{i}" for i in range(n)]

        def next_point(scale: str) -> list[str]:
            """The next stage point ``x + scale k`` (as _substep's), into P, and its arguments into A."""
            return [
                *[f"        q{i} = x{i} + {scale}*k{i}" for i in range(n)],
                *[f"        P[b, {i}] = q{i}" for i in range(n)],
                f"        _a = _f_args({', '.join(qs)})",
                *[f"        A[{i}, b] = _a[{i}]" for i in range(k)],
            ]

        def stage_one() -> list[str]:
            """Stage 1 at x (its arguments' values in H), once u is known."""
            return [
                f"        {', '.join(ks)}, = _f_h({', '.join(xs + us)}, {hs})",
                *[f"        K1[b, {i}] = k{i}" for i in range(n)],
                *next_point("hh"),
            ]

        def stage_four(points: str) -> list[str]:
            return [
                f"        {', '.join(ks)}, = _f_h({points}, {', '.join(us)}, {hs})",
                *[f"        n{i} = x{i} + h6*(K1[b, {i}] + 2.0*S2[b, {i}] + k{i})" for i in range(n)],
            ]

        p_row = ", ".join(f"P[b, {i}]" for i in range(n))
        body += [
            "",
            f_text,
            "",
            "def _staged_args(X, A):",
            "    for b in range(X.shape[0]):",
            f"        _a = _f_args({', '.join(f'X[b, {i}]' for i in range(n))})",
            *[f"        A[{i}, b] = _a[{i}]" for i in range(k)],
            "",
            "def _staged_first(X, Z, U, T, TL, update, Zo, Uo, TLo, inter, H, P, K1, A, h):",
            "    hh = 0.5*h",
            loop,
            *load_x,
            *select,
            *[f"        Zo[b, {i}] = z{i}" for i in range(n)],
            *[f"        Uo[b, {j}] = u{j}" for j in range(m)],
            "        TLo[b] = tl",
            *stage_one(),
            "",
            "def _staged_stage(j, X, Uo, H, P, K1, S2, A, h):  # stages 2 and 3",
            "    hh = 0.5*h",
            "    scale = hh if j == 2 else h",
            loop,
            *load_x,
            *[f"        u{j} = Uo[b, {j}]" for j in range(m)],
            f"        {', '.join(ks)}, = _f_h({p_row}, {', '.join(us)}, {hs})",
            "        if j == 2:",
            *[f"            S2[b, {i}] = k{i}" for i in range(n)],
            "        else:",
            *[f"            S2[b, {i}] = S2[b, {i}] + k{i}" for i in range(n)],
            *next_point("scale"),
            "",
            f"def _staged_final(X, T, S, VB, update, H, P, K1, S2, h, {outputs_args}, A):",
            *weights,
            "    hh = 0.5*h",
            "    h6 = h/6.0",
            loop,
            *load_x,
            *[f"        z{i} = Zo[b, {i}]" for i in range(n)],
            *[f"        u{j} = Uo[b, {j}]" for j in range(m)],
            "        tl = TLo[b]",
            "        upd = update[b]",
            *stage_four(p_row),
            f"        ok, = _inside({', '.join(ns_)})",
            f"        inc = hh*(({' + '.join(f'{x}*{x}' for x in xs)}) + ({' + '.join(f'n{i}*n{i}' for i in range(n))}))",
            "        fail = False",
            "        nonfin = False",
            *substep_outcome("        "),
            "        c = inc",
            *[f"        x{i} = n{i}" for i in range(n)],
            *[
                line for line in outputs if not line.startswith(("        Zo[", "        Uo[", "        TLo["))
            ],  # first's
            f"        _a = _f_args({', '.join(xs)})  # the next step's first arguments",
            *[f"        A[{i}, b] = _a[{i}]" for i in range(k)],
            "",
            # the shield's predictions V(x) and V(x + one RK4 step with K(z) held), staged alike
            "def _shield_first(X, Z, Uo, H, P, K1, A, h):",
            "    hh = 0.5*h",
            "    for b in range(X.shape[0]):",
            *load_x,
            f"        {', '.join(us)}, = _control({', '.join(f'Z[b, {i}]' for i in range(n))})",
            *[f"        Uo[b, {j}] = u{j}" for j in range(m)],
            *stage_one(),
            "",
            "def _shield_final(X, Uo, H, P, K1, S2, h, v_now, v_held):",
            "    h6 = h/6.0",
            "    for b in range(X.shape[0]):",
            *load_x,
            *[f"        u{j} = Uo[b, {j}]" for j in range(m)],
            *stage_four(p_row),
            f"        v_now[b] = _lyapunov({', '.join(xs)})[0]",
            f"        v_held[b] = _lyapunov({', '.join(ns_)})[0]",
        ]
    aliases = [  # numba compiles numpy's functions as libm calls
        f"_{fqn.replace('.', '_')} = numpy_function({fqn!r})" for fqn in sorted(src.names | {"numpy.sqrt"})
    ]
    text = "\n".join(
        [
            f'"""The compiled step of plant {plant.name!r}, generated by etc_gym.envs.jit (rewritten when it differs)."""',
            "",
            "from __future__ import annotations",
            "",
            "from typing import Any",
            "",
            "import numba",
            "import numpy as np",
            "",
            "from etc_gym.plants.codegen import numpy_function",
            "",
            *aliases,
            "",
            "",
            "def _const(_ref, value):",
            "    return value",
            "",
            *(inspect.getsource(fn) for fn in (reward_terms, error_term, error_term_one)),
            *src.lines,
            "",
            *body,
            "",
        ]
    )
    namespace, on_disk = _module(text)
    options: dict[str, Any] = {"cache": on_disk, "nogil": True, "error_model": "numpy"}  # x / 0 is inf, as numpy
    jit = numba.njit(**options)
    loops = ("_nominal_step", "_staged_first", "_staged_stage", "_staged_final")
    names = [line[4 : line.index("(")] for line in text.splitlines() if line.startswith("def ")]
    for name in names:  # compile every generated function; calls between them resolve to the compiled ones
        namespace[name] = (numba.njit(parallel=True, **options) if parallel and name in loops else jit)(namespace[name])
    compiled = {name: namespace[name] for name in names}
    if hoisted is not None:
        compiled["_nominal_step"] = _staged_step(compiled, hoisted[1], n)
        compiled["_shield_now_and_held"], compiled["_shield_updated"] = _staged_shield(compiled, hoisted[1], n, m)
    return compiled


def _hoist_vector_field(src: Any, n: int) -> tuple[str, list[tuple[np.ufunc, int, int]]] | None:
    """``_f`` with its calls of numpy functions that libm does not reproduce (numpy's SIMD
    ``arctanh``, ...) taken out: the text of ``_f_h(x.., u.., h0, ..)`` (the calls replaced by the
    values ``h0, ..``, in the order of their rows) and ``_f_args(x..)`` (their arguments, in
    that order), and the ufuncs with their rows ``(fn, first, stop)``; None if ``_f`` has none.
    Only calls whose arguments are arithmetic of the state are taken out (the others stay in the
    loop, as libm calls)."""
    import ast

    choice = src.function_choice
    numpy_only = {
        "_" + fqn.replace(".", "_"): fqn
        for fqn in src.names
        if choice.get(fqn) == "numpy" and isinstance(numpy_function(fqn), np.ufunc)
    }
    if not numpy_only:
        return None
    module = ast.parse("\n".join(src.lines))
    f_def = next((node for node in module.body if isinstance(node, ast.FunctionDef) and node.name == "_f"), None)
    if f_def is None:
        return None
    param_names = [arg.arg for arg in f_def.args.args]
    # The state's parameters only: then the next step's first arguments are known at the end of a step.
    params = set(param_names[:n])
    taken: list[tuple[str, ast.expr]] = []

    class TakeOut(ast.NodeTransformer):
        def visit_Call(self, node: ast.Call) -> ast.AST:
            if (
                isinstance(node.func, ast.Name)
                and node.func.id in numpy_only
                and len(node.args) == 1
                and not node.keywords
                and all(
                    isinstance(
                        sub, (ast.Name, ast.Constant, ast.BinOp, ast.UnaryOp, ast.operator, ast.unaryop, ast.Load)
                    )
                    and (not isinstance(sub, ast.Name) or sub.id in params)
                    for sub in ast.walk(node.args[0])
                )
            ):
                taken.append((node.func.id, node.args[0]))
                return ast.Name(id=f"_h{len(taken) - 1}", ctx=ast.Load())
            return self.generic_visit(node)

    f_h = TakeOut().visit(f_def)
    if not taken:
        return None
    # The values' rows grouped by function (one ufunc call per function and stage): ``_h{i}`` is
    # row ``rows[i]`` of the argument and value blocks.
    order = sorted(range(len(taken)), key=lambda i: taken[i][0])
    f_h.name = "_f_h"
    f_h.args.args += [ast.arg(arg=f"_h{i}") for i in order]
    args_text = ", ".join(ast.unparse(taken[i][1]) for i in order)
    f_args = f"def _f_args({', '.join(param_names[:n])}):\n    return ({args_text},)"
    groups: list[tuple[np.ufunc, int, int]] = []
    for row, i in enumerate(order):
        fn = numpy_function(numpy_only[taken[i][0]])
        if groups and groups[-1][0] is fn:
            groups[-1] = (fn, groups[-1][1], row + 1)
        else:
            groups.append((fn, row, row + 1))
    return ast.unparse(ast.fix_missing_locations(f_h)) + "\n\n" + f_args, groups


def _ufunc_values(groups: list[tuple[np.ufunc, int, int]]) -> Any:
    """``values(A, H)``: ``H = fn(A)`` row group by row group (one call on the whole block where a
    single function covers every row); the caller sets numpy's errstate."""
    if len(groups) == 1:
        fn = groups[0][0]

        def whole(A: np.ndarray, H: np.ndarray) -> None:
            fn(A, out=H)

        return whole

    def by_group(A: np.ndarray, H: np.ndarray) -> None:
        for fn, start, stop in groups:
            fn(A[start:stop], out=H[start:stop])

    return by_group


def _middle_stages(stage: Any, values: Any) -> Any:
    """``middle(X, U, H, P, K1, S2, A, h)``: RK4 stages 2 and 3, each after numpy's values at its
    point, then the fourth stage's values (what the final pass of the step and the shield reads)."""

    def middle(X, U, H, P, K1, S2, A, h):  # type: ignore[no-untyped-def]
        for j in (2, 3):
            values(A, H)
            stage(j, X, U, H, P, K1, S2, A, h)
        values(A, H)

    return middle


def _staged_step(compiled: dict[str, Any], groups: list[tuple[np.ufunc, int, int]], n: int) -> Any:
    """The nominal step with the vector field's numpy-only functions evaluated by numpy between
    passes over the batch: ``_staged_first`` (update or hold, the first RK4 stage), two
    ``_staged_stage`` passes (stages 2 and 3), ``_staged_final`` (the fourth stage, the new state
    and every output); each pass writes the next stage point and its functions' arguments, and
    numpy's SIMD ufunc on those contiguous arguments gives the numpy step's own values.  The final
    pass also writes the arguments at the new state, which the next step's first stage needs:
    ``step(..., violation, args=None)`` takes them back (None: computed here) and returns them.
    One RK4 step per check period (more substeps run the single loop, with libm's values)."""
    single, arguments = compiled["_nominal_step"], compiled["_staged_args"]
    first, stage, final = compiled["_staged_first"], compiled["_staged_stage"], compiled["_staged_final"]
    k = groups[-1][2]

    values = _ufunc_values(groups)
    middle = _middle_stages(stage, values)

    def step(X, Z, U, T, TL, S, VB, update, h, substeps, dt, weights, Xo, Zo, Uo, To, TLo, So, inter, *out, args=None):  # type: ignore[no-untyped-def]
        if substeps != 1:
            single(X, Z, U, T, TL, S, VB, update, h, substeps, dt, weights, Xo, Zo, Uo, To, TLo, So, inter, *out)
            return None
        b = X.shape[0]
        A, H = np.empty((k, b)), np.empty((k, b))
        P, K1, S2 = np.empty((b, n)), np.empty((b, n)), np.empty((b, n))
        with np.errstate(all="ignore"):  # numpy's ufuncs, as the numpy step (under errstate(all="ignore")) runs them
            if args is None:
                arguments(X, A)
                values(A, H)
            else:
                values(args, H)
            first(X, Z, U, T, TL, update, Zo, Uo, TLo, inter, H, P, K1, A, h)
            middle(X, Uo, H, P, K1, S2, A, h)
            final(X, T, S, VB, update, H, P, K1, S2, h, dt, weights, Xo, Zo, Uo, To, TLo, So, inter, *out, A)
        return A

    step.staged = True  # type: ignore[attr-defined]
    return step


def _staged_shield(
    compiled: dict[str, Any], groups: list[tuple[np.ufunc, int, int]], n: int, m: int
) -> tuple[Any, Any]:
    """The shield's predictions staged as :func:`_staged_step` (numpy's values of the vector
    field's numpy-only functions): ``now_and_held(X, Z, h, v_now, v_held)`` and
    ``updated(X, h, v_updated)`` (updating is holding ``K(x)``)."""
    arguments, first = compiled["_staged_args"], compiled["_shield_first"]
    stage, final = compiled["_staged_stage"], compiled["_shield_final"]
    k = groups[-1][2]
    values = _ufunc_values(groups)
    middle = _middle_stages(stage, values)

    def now_and_held(X, Z, h, v_now, v_held):  # type: ignore[no-untyped-def]
        b = X.shape[0]
        A, H, U = np.empty((k, b)), np.empty((k, b)), np.empty((b, m))
        P, K1, S2 = np.empty((b, n)), np.empty((b, n)), np.empty((b, n))
        with np.errstate(all="ignore"):  # as the numpy shield's predictions
            arguments(X, A)
            values(A, H)
            first(X, Z, U, H, P, K1, A, h)
            middle(X, U, H, P, K1, S2, A, h)
            final(X, U, H, P, K1, S2, h, v_now, v_held)

    def updated(X, h, v_updated):  # type: ignore[no-untyped-def]
        now_and_held(X, X, h, np.empty(X.shape[0]), v_updated)

    return now_and_held, updated
