"""Optional JIT for the batched nominal step: one compiled loop over the episodes (numba).

Off by default: the numpy path of :class:`~etc_gym.envs.core.EventTriggeredCore` is the
reference and runs whether or not numba is installed.  Set ``ETC_GYM_JIT=1`` (and ``pip install
"etc-gym[fast]"``) to run batches of two or more nominal episodes through :func:`nominal_step`
instead: the plant's generated float kernels (:meth:`PlantKernels.scalar_source`, the very text
the numpy path runs) compiled by numba, fused with the update-or-hold logic, the held-input RK4
loop with its domain checks, the diagnostics, the observation, the reward terms and the
violation flags, one pass per episode.  The logarithmic observation features stay numpy's (its
SIMD ``log10``).  ``ETC_GYM_JIT_THREADS=k`` (default 1) splits the episodes over ``k`` threads
(:func:`jit_threads`): the same bits, on more cores.  The shield's batched predictions of ``V``
(:func:`shield_predictions`) are compiled from the same source too.

Equality with the numpy path (tests/test_fast_paths.py): the arithmetic is the same IEEE
operations in the same order (numba does not reassociate or fuse without ``fastmath``), so plants
built from ``+ - * /``, ``sqrt`` and functions whose numpy and libm results agree (Examples 1
and 2, polynomial user plants) give the same bits; numpy's SIMD ``arctanh`` (the MIP) and other
SVML functions may differ from libm in the last ulp, so there the trajectories agree to a
relative 1e-12 per step, not bit for bit.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import numpy as np

from etc_gym.plants.codegen import _resolve

if TYPE_CHECKING:
    from etc_gym.plants.numeric import Plant

__all__ = ["jit_requested", "jit_available", "jit_threads", "nominal_step", "shield_predictions", "store_log_features"]

_COMPILED: dict[Any, Any] = {}


def jit_available() -> bool:
    """numba is importable."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def jit_requested() -> bool:
    """``ETC_GYM_JIT=1`` is set (a request without numba is an error at first use)."""
    return os.environ.get("ETC_GYM_JIT", "0").strip() not in ("", "0")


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
    the float operations of the numpy step in its order.

    :param threads: 1 for the serial loop, more for the ``prange`` loop on that many threads
        (numba's thread count is per process: the last core built sets it).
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
        numba.set_num_threads(threads)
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


def _compiled(plant: Plant, parallel: bool) -> dict[str, Any]:
    key = (plant.fingerprint, parallel)
    if key not in _COMPILED:
        _COMPILED[key] = _compile(plant, parallel=parallel)
    return _COMPILED[key]


def _compile(plant: Plant, parallel: bool = False) -> Any:
    import numba

    from etc_gym.envs.observation import LOG_FLOOR

    kernels = plant.kernels
    n, m = plant.n, plant.m
    xs = [f"x{i}" for i in range(n)]
    zs = [f"z{i}" for i in range(n)]
    us = [f"u{i}" for i in range(m)]
    ns_ = [f"n{i}" for i in range(n)]
    body = [
        "def _nominal_step(X, Z, U, T, TL, S, VB, update, h, substeps, dt, weights, Xo, Zo, Uo, To, TLo, So, inter,"
        " cost, failed, non_finite, diag, obs, logs, terms, reward, threshold, violation):",
        "    update_cost, state_cost, failure_cost, error_cost, sigma, tolerance = (",
        "        -weights[0], -weights[1], -weights[2], -weights[3], weights[4], 1.0 + weights[5])",
        f"    for b in {'numba.prange' if parallel else 'range'}(X.shape[0]):",
        *[f"        x{i} = X[b, {i}]" for i in range(n)],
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
        "        c = 0.0",
        "        fail = False",
        "        nonfin = False",
        "        for s in range(substeps):",
        f"            {', '.join(ns_)}, ok, inc = _substep({', '.join(xs + us)}, h)",
        "            if not ok:",
        "                fail = True",
        f"                if not ({' and '.join(f'np.isfinite({v})' for v in ns_)}):",
        "                    nonfin = True",
        *[f"                    n{i} = x{i}" for i in range(n)],
        f"                    sq = {' + '.join(f'{x}*{x}' for x in xs)}",
        "                    inc = (0.5 * h) * (sq + sq)",
        "            c = inc if s == 0 else c + inc",
        *[f"            x{i} = n{i}" for i in range(n)],
        "            if fail:",
        "                break",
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
    namespace: dict[str, Any] = {"np": np, "numba": numba}
    for fqn in src.printer.names | {"numpy.sqrt"}:
        namespace["_" + fqn.replace(".", "_")] = _resolve(fqn, False)  # numba compiles numpy's scalar functions
    namespace["_const"] = _const
    text = "\n".join(src.lines) + "\n\n" + "\n".join(body) + "\n"
    exec(compile(text, f"<etc_gym jit {plant.name}>", "exec"), namespace)
    options: dict[str, Any] = {"cache": False, "nogil": True, "error_model": "numpy"}  # x / 0 is inf, as numpy
    jit = numba.njit(**options)
    names = [line[4 : line.index("(")] for line in text.splitlines() if line.startswith("def ")]
    for name in names:  # compile every generated function; calls between them resolve to the compiled ones
        namespace[name] = (numba.njit(parallel=True, **options) if parallel and name == "_nominal_step" else jit)(
            namespace[name]
        )
    namespace["_const"] = jit(_const)
    return {name: namespace[name] for name in names}


def store_log_features() -> Any:
    """The compiled ``store(logs, low, high, obs, first)``: ``obs[:, first + j] = clip(logs[j])``.

    ``logs`` ``(3, B)`` holds numpy's ``log10`` of the log features; each is clipped to
    ``[low, high]`` as ``np.maximum`` then ``np.minimum`` do it (NaN stays NaN) and stored as
    float32 (the rounding of ``astype``).
    """
    if "store_log_features" not in _COMPILED:
        import numba

        _COMPILED["store_log_features"] = numba.njit(cache=False, nogil=True)(_store_log_features)
    return _COMPILED["store_log_features"]


def _store_log_features(logs: Any, low: float, high: float, obs: Any, first: int) -> None:
    for b in range(logs.shape[1]):
        for j in range(logs.shape[0]):
            v = logs[j, b]
            obs[b, first + j] = low if v < low else (high if v > high else v)


def _const(_ref: float, value: float) -> float:
    return value
