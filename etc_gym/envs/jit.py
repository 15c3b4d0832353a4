"""The JIT of the batched nominal step: one compiled loop over the episodes (numba).

On by default where numba is installed (``pip install "etc-gym[fast]"``): batches of two or more
nominal episodes run through :func:`nominal_step`, the plant's generated float kernels
(:meth:`PlantKernels.scalar_source`, the very text the numpy path runs) compiled by numba, fused
with the update-or-hold logic, the held-input RK4 loop with its domain checks, the diagnostics,
the observation, the reward terms and the violation flags, one pass per episode.  The logarithmic
observation features stay numpy's (its SIMD ``log10``).  ``ETC_GYM_JIT=0`` runs the numpy path of
:class:`~etc_gym.envs.core.EventTriggeredCore`, the reference, which is also what runs without
numba; ``ETC_GYM_JIT=1`` insists on the JIT (an error without numba) (:func:`jit_requested`).
The shield's batched predictions of ``V`` (:func:`shield_predictions`) are compiled from the same
source too, and its decisions (:func:`shield_decisions`).

Compiled once per machine, not per process: the generated module is written to
``<cache>/jit/etc_gym_jit_<hash of its text>.py`` (:func:`etc_gym.plants.cache.trusted_folder`:
a folder only the user can write) and compiled with numba's ``cache=True``, so numba keeps the
machine code in ``<cache>/jit/__pycache__`` (or ``$NUMBA_CACHE_DIR``) and a second process loads
it instead of compiling (``benchmarks/startup.py``: cold and warm first steps).  The module that
runs is always compiled from the text generated in this process: the file is rewritten when its
text differs and is never executed itself.  numba's own cache files (``.nbi``, ``.nbc``) hold
pickled data and are trusted as Python trusts its ``.pyc`` files: that is why the folder must be
the user's alone; elsewhere (a refused folder, with a warning) the JIT compiles in memory, every
process again.

Threads: ``ETC_GYM_JIT_THREADS=k`` (default 1) splits the episodes over ``k`` threads
(:func:`jit_threads`): the same bits, on more cores.  It stays off by default because a
parallel step waits for its slowest thread, and a step is short (about 0.15 ms for Example 1 at
N = 1024): on a machine whose cores are busy with other processes a thread that loses its core
stalls every step.  numba's OpenMP threads also spin while they wait, against those processes:
on the 2-core machine at load 3 to 6, two threads gave 0.02x to 0.2x of one thread's env-steps
per second, and 0.7x to 0.8x with ``OMP_WAIT_POLICY=PASSIVE`` (set it before the first threaded
step); with no free core a second thread cannot gain (``benchmarks/throughput.py``, ``jit x2``).

Equality with the numpy path (tests/test_fast_paths.py): the arithmetic is the same IEEE
operations in the same order (numba does not reassociate or fuse without ``fastmath``), so plants
built from ``+ - * /``, ``sqrt`` and functions whose numpy and libm results agree (Examples 1
and 2, polynomial user plants; ``sin`` and ``cos``) give the same bits.  A vector field that calls
a function numpy computes otherwise than libm (numpy's SIMD ``arctanh`` in the MIP, other SVML
functions) runs staged with one RK4 step per check period (:func:`_staged_step`): the loop stops
at each RK4 stage, numpy evaluates those calls on the stage's arguments for the whole batch, and
the next pass goes on; that gives numpy's bits too (when every such call in the vector field has
an argument computed from the state alone and the other kernels call none, as in the MIP), and
is faster (numpy's SIMD ``arctanh`` costs a quarter of libm's).  Calls on other arguments stay in
the loop as libm calls, and so do all of them with more than one substep per check period:
there the values agree with numpy's to a relative 1e-12 per step, not bit for bit.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import sys
import types
from typing import TYPE_CHECKING, Any

import numpy as np

from etc_gym.atomic import atomic_write_text
from etc_gym.plants import cache
from etc_gym.plants.codegen import numpy_function

if TYPE_CHECKING:
    from etc_gym.plants.numeric import Plant

__all__ = [
    "JIT_SETTINGS",
    "jit_requested",
    "jit_available",
    "jit_threads",
    "use_threads",
    "nominal_step",
    "shield_decisions",
    "shield_predictions",
    "store_log_features",
]

_COMPILED: dict[Any, Any] = {}


JIT_SETTINGS = ("0", "1")
"""The values of ``ETC_GYM_JIT``: ``"0"`` the numpy path, ``"1"`` the JIT (numba required); unset or
empty: the JIT where numba is installed."""


def jit_available() -> bool:
    """numba is installed (looked up without importing it)."""
    return importlib.util.find_spec("numba") is not None


def jit_requested() -> bool:
    """Whether the batched nominal step runs compiled: ``ETC_GYM_JIT=1``; unset (the default): where
    numba is installed; ``ETC_GYM_JIT=0``: never (the numpy path).

    :raises ValueError: for another value of ``ETC_GYM_JIT``.
    :raises ImportError: for ``ETC_GYM_JIT=1`` without numba.
    """
    setting = os.environ.get("ETC_GYM_JIT", "").strip()
    if setting == "":
        return jit_available()
    if setting not in JIT_SETTINGS:
        raise ValueError(
            f"ETC_GYM_JIT must be 0 (the numpy step), 1 (the compiled step, needs numba) or unset (compiled "
            f"where numba is installed), got {setting!r}"
        )
    if setting == "1" and not jit_available():
        raise ImportError('ETC_GYM_JIT=1 needs numba: pip install "etc-gym[fast]"')
    return setting == "1"


def jit_threads() -> int:
    """Threads of the compiled step: ``ETC_GYM_JIT_THREADS`` (default 1, a serial loop).

    With 2 or more the episodes of a batch are split over that many threads (numba's ``prange``);
    every episode is computed by the same operations either way, so the results are the same bits.

    :raises ValueError: if the variable is not a positive integer.
    """
    text = os.environ.get("ETC_GYM_JIT_THREADS", "1").strip() or "1"
    try:
        threads = int(text)
    except ValueError:
        threads = 0
    if threads < 1:
        raise ValueError(f"ETC_GYM_JIT_THREADS must be a positive integer (1 = serial), got {text!r}")
    return threads


def use_threads(threads: int) -> None:
    """Run the next ``prange`` loops of the calling thread on ``threads`` threads (numba keeps the
    count per calling thread)."""
    import numba

    numba.set_num_threads(threads)


def nominal_step(plant: Plant, threads: int = 1) -> Any:
    """The compiled batched nominal step of ``plant`` (compiled once per plant, thread mode and process).

    ``step(X, Z, U, T, TL, S, VB, update, h, substeps, dt, weights, Xo, Zo, Uo, To, TLo, So, inter,
    cost, failed, non_finite, diag, obs, logs, terms, reward, threshold, violation)`` reads the batch
    (state, held state and input, time, last event time, steps, ``V`` before the step, the update
    mask) and ``weights`` = ``(update_cost, state_cost, failure_penalty, error_cost, sigma,
    violation_tolerance)``, and writes every output array in place: the new state, held state,
    input, time, last event time and steps; the inter-event time (NaN where not updated), state
    cost, failure flags; ``diag`` ``(5, B)``: ``V, |e|, |e_v|, |w| + |y|^(p+1), |(y; w)|``; ``obs``
    ``(B, 2 n + 4)`` float32: the observation's physical part (the log features are left to the
    caller, which takes numpy's ``log10`` of ``logs``, their ``(3, B)`` arguments with the floor
    added); ``terms`` ``(4, B)``: the reward terms in :data:`~etc_gym.envs.core.REWARD_TERMS` order,
    and ``reward``, ``threshold`` (``sigma`` times the threshold scale) and ``violation``, each with
    the float operations of the numpy step in its order.  For a staged plant (:func:`_staged_step`,
    attribute ``staged``) it also takes ``args=`` (the arguments its last call returned for this
    state, or None) and returns the next step's.

    :param threads: 1 for the serial loop, more for the ``prange`` loop (numba's thread count is
        per calling thread: call :func:`use_threads` before each step).
    :raises ImportError: without numba.
    :raises ValueError: for more threads than numba has.
    """
    if threads > 1:
        import numba

        available = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
        if threads > available:
            raise ValueError(
                f"ETC_GYM_JIT_THREADS={threads} is more than numba's {available} threads "
                "(this machine's cores, or NUMBA_NUM_THREADS)"
            )
    return _compiled(plant, parallel=threads > 1)["_nominal_step"]


def shield_predictions(plant: Plant) -> tuple[Any, Any]:
    """The compiled batched predictions of the shield (:class:`etc_gym.baselines.certified.Shield`)
    for one RK4 step: ``now_and_held(X, Z, h, v_now, v_held)`` writes ``V(x)`` and ``V`` after
    holding ``K(z)`` (:attr:`PlantKernels.lyapunov_now_and_held` per row), and
    ``updated(X, h, v_updated)`` ``V`` after updating (:attr:`PlantKernels.lyapunov_updated`).

    :raises ImportError: without numba.
    """
    compiled = _compiled(plant, parallel=False)
    return compiled["_shield_now_and_held"], compiled["_shield_updated"]


def _module(text: str) -> tuple[dict[str, Any], bool]:
    """The namespace of the generated module ``text``, and whether numba may cache it on disk.

    In the trusted cache folder the text is kept as ``etc_gym_jit_<sha256>.py`` (written, or
    rewritten if the file's text differs); the module runs the text given here, compiled with the
    file's name, so numba's cache keys its machine code on that file.  Without the folder (refused
    or read-only) the text runs from memory and numba does not cache.
    """
    name = "etc_gym_jit_" + hashlib.sha256(text.encode()).hexdigest()[:32]
    folder = cache.code_folder("jit")
    path = None if folder is None else folder / f"{name}.py"
    if path is not None and cache.read_owned_text(path) != text:
        try:
            atomic_write_text(path, text)
        except OSError:
            path = None
    module = types.ModuleType(name)
    module.__file__ = str(path) if path is not None else f"<{name}>"
    sys.modules[name] = module  # numba looks the module up by name when it loads from its cache
    exec(compile(text, module.__file__, "exec"), module.__dict__)
    return module.__dict__, path is not None


def _compiled(plant: Plant, parallel: bool) -> dict[str, Any]:
    key = (plant.fingerprint, parallel, tuple(plant.kernels.function_choice.items()))
    if key not in _COMPILED:
        _COMPILED[key] = _compile(plant, parallel=parallel)
    return _COMPILED[key]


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
        "        -weights[0], -weights[1], -weights[2], -weights[3], weights[4], 1.0 + weights[5])",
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
        # the reward terms as EventTriggeredCore._outputs computes them (a bool is 0.0 or 1.0 there)
        "        t_update = update_cost * (1.0 if upd else 0.0)",
        "        t_state = state_cost * c",
        "        t_failure = failure_cost * (1.0 if fail else 0.0)",
        "        t_error = 0.0 if (fail or error_cost == 0.0) else error_cost * (en * en) * dt",
        "        terms[0, b] = t_update",
        "        terms[1, b] = t_state",
        "        terms[2, b] = t_failure",
        "        terms[3, b] = t_error",
        "        reward[b] = ((t_update + t_state) + t_failure) + t_error",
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


def shield_decisions() -> tuple[Any, Any]:
    """The compiled ``(decode, decide)`` of the shield's batched decisions (``rho = 0``,
    ``on_unavoidable="update"``; :meth:`etc_gym.baselines.certified.Shield.predict`):

    * ``decode(obs, x, z)``: the states ``x = obs[:, :n]`` and the held states
      ``z = x + obs[:, n:2n]`` in float64 (the codec's decode), into ``(B, n)`` arrays;
    * ``decide(v_now, v_held, margin, actions, x, kept_x, kept_target, count) -> (count, forced)``:
      where holding breaks the certificate (``V_held`` not finite or above ``V``, or above
      ``V - margin |V|``) a proposed hold (``actions[b] == 0``) becomes an update, and the state
      and its target are kept at ``kept_x[count]``, ``kept_target[count]`` for the count of
      unavoidable breaches; returns the new ``count`` and the number of forced updates.
    """
    return _compiled_once("shield_decisions", _shield_decode, _shield_decide)


def _shield_decode(obs: Any, x: Any, z: Any) -> None:
    n = x.shape[1]
    for b in range(obs.shape[0]):
        for i in range(n):
            xi = np.float64(obs[b, i])
            x[b, i] = xi
            z[b, i] = xi + np.float64(obs[b, n + i])


def _shield_decide(
    v_now: Any, v_held: Any, margin: float, actions: Any, x: Any, kept_x: Any, kept_target: Any, count: int
) -> tuple[int, int]:
    forced = 0
    for b in range(v_now.shape[0]):
        v, target = v_held[b], v_now[b]  # rho = 0: the target is V itself
        ok = np.isfinite(v) and v <= target
        if margin != 0.0:
            ok = ok and v <= target - margin * abs(target)
        if not ok:
            for i in range(x.shape[1]):
                kept_x[count, i] = x[b, i]
            kept_target[count] = target
            count += 1
            if actions[b] == 0:
                actions[b] = 1
                forced += 1
    return count, forced


def store_log_features() -> Any:
    """The compiled ``store(logs, low, high, obs, first)``: ``obs[:, first + j] = clip(logs[j])``.

    ``logs`` ``(3, B)`` holds numpy's ``log10`` of the three log features; each is clipped to
    ``[low, high]`` as ``np.maximum`` then ``np.minimum`` do it (NaN stays NaN) and stored as
    float32 (the rounding of ``astype``).
    """
    return _compiled_once("store_log_features", _store_log_features)[0]


def _compiled_once(key: str, *functions: Any) -> tuple[Any, ...]:
    """``functions`` (of this module, plant-independent) compiled by numba once per process (kept
    under ``key``), from a generated module of their source (:func:`_module`: cached on disk).

    The source is read from this module's file; where it no longer gives the very functions that
    were loaded (the file was edited since), they are compiled as they are, in memory.
    """
    if key not in _COMPILED:
        import numba

        text = "\n\n".join(
            [
                f'"""etc_gym.envs.jit\'s {key}, generated (rewritten when it differs)."""',
                "from __future__ import annotations\n\nfrom typing import Any\n\nimport numpy as np",
                *(inspect.getsource(fn) for fn in functions),
            ]
        )
        namespace: dict[str, Any] = {}
        exec(compile(text, "<etc_gym jit check>", "exec"), namespace)
        if all(_same_code(namespace.get(fn.__name__), fn) for fn in functions):
            namespace, on_disk = _module(text)
            functions = tuple(namespace[fn.__name__] for fn in functions)
        else:
            on_disk = False
        jit = numba.njit(cache=on_disk, nogil=True)
        _COMPILED[key] = tuple(jit(fn) for fn in functions)
    return _COMPILED[key]


def _same_code(made: Any, loaded: Any) -> bool:
    """Whether two functions have the same bytecode, constants and names."""
    if made is None:
        return False
    a, b = made.__code__, loaded.__code__
    return (a.co_code, a.co_consts, a.co_names, a.co_varnames) == (b.co_code, b.co_consts, b.co_names, b.co_varnames)


def _store_log_features(logs: Any, low: float, high: float, obs: Any, first: int) -> None:
    for b in range(logs.shape[1]):  # the three features unrolled (twice as fast as a loop over them)
        v0, v1, v2 = logs[0, b], logs[1, b], logs[2, b]
        obs[b, first] = low if v0 < low else (high if v0 > high else v0)
        obs[b, first + 1] = low if v1 < low else (high if v1 > high else v1)
        obs[b, first + 2] = low if v2 < low else (high if v2 > high else v2)
