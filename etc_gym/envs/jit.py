"""Optional JIT for the batched nominal step: one compiled loop over the episodes (numba).

Off by default: the numpy path of :class:`~etc_gym.envs.core.EventTriggeredCore` is the
reference and runs whether or not numba is installed.  Set ``ETC_GYM_JIT=1`` (and ``pip install
"etc-gym[fast]"``) to run batches of two or more nominal episodes through :func:`nominal_step`
instead: the plant's generated float kernels (:meth:`PlantKernels.scalar_source`, the very text
the numpy path runs) compiled by numba, fused with the update-or-hold logic, the held-input RK4
loop with its domain checks and the diagnostics, one pass per episode.  The logarithmic
observation features stay numpy's (its SIMD ``log10``).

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

__all__ = ["jit_requested", "jit_available", "nominal_step"]

_COMPILED: dict[str, Any] = {}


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


def nominal_step(plant: Plant) -> Any:
    """The compiled batched nominal step of ``plant`` (compiled once per plant and process).

    ``step(X, Z, U, T, TL, update, h, substeps, Xo, Zo, Uo, TLo, inter, cost, failed, non_finite,
    diag, head, logs)`` reads the batch (state, held state and input, time, last event time, the
    update mask) and writes every output array in place: the new state, held state, input and
    last event time; the inter-event time (NaN where not updated), state cost, failure flags;
    ``diag`` ``(5, B)``: ``V, |e|, |e_v|, |w| + |y|^(p+1), |(y; w)|``; ``head`` ``(B, 2 n + 1)``:
    the observation's physical part (time since update from the time after the step); ``logs``
    ``(3, B)``: the three log features' arguments (floor added).

    :raises ImportError: without numba.
    """
    key = plant.fingerprint
    if key not in _COMPILED:
        _COMPILED[key] = _compile(plant)
    return _COMPILED[key]


def _compile(plant: Plant) -> Any:
    import numba

    from etc_gym.envs.observation import LOG_FLOOR

    kernels = plant.kernels
    n, m = plant.n, plant.m
    xs = [f"x{i}" for i in range(n)]
    zs = [f"z{i}" for i in range(n)]
    us = [f"u{i}" for i in range(m)]
    ns_ = [f"n{i}" for i in range(n)]
    body = [
        "def _nominal_step(X, Z, U, T, TL, update, h, substeps, dt, Xo, Zo, Uo, TLo, inter, cost, failed, non_finite,"
        " diag, head, logs):",
        "    for b in range(X.shape[0]):",
        *[f"        x{i} = X[b, {i}]" for i in range(n)],
        "        if update[b]:",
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
        "        TLo[b] = tl",
        "        cost[b] = c",
        "        failed[b] = fail",
        "        non_finite[b] = nonfin",
        "        diag[0, b] = v",
        "        diag[1, b] = en",
        "        diag[2, b] = ev",
        "        diag[3, b] = ts",
        "        diag[4, b] = yw",
        *[f"        head[b, {i}] = x{i}" for i in range(n)],
        *[f"        head[b, {n + i}] = z{i} - x{i}" for i in range(n)],
        f"        head[b, {2 * n}] = (T[b] + dt) - tl",
        f"        logs[0, b] = ev + {LOG_FLOOR!r}",
        f"        logs[1, b] = ts + {LOG_FLOOR!r}",
        f"        logs[2, b] = yw + {LOG_FLOOR!r}",
    ]
    src = kernels.scalar_source()
    namespace: dict[str, Any] = {"np": np}
    for fqn in src.printer.names | {"numpy.sqrt"}:
        namespace["_" + fqn.replace(".", "_")] = _resolve(fqn, False)  # numba compiles numpy's scalar functions
    namespace["_const"] = _const
    text = "\n".join(src.lines) + "\n\n" + "\n".join(body) + "\n"
    exec(compile(text, f"<etc_gym jit {plant.name}>", "exec"), namespace)
    jit = numba.njit(cache=False, nogil=True, error_model="numpy")  # x / 0 is inf, as numpy gives
    names = [line[4 : line.index("(")] for line in text.splitlines() if line.startswith("def ")]
    for name in names:  # compile every generated function; calls between them resolve to the compiled ones
        namespace[name] = jit(namespace[name])
    namespace["_const"] = jit(_const)
    return namespace["_nominal_step"]


def _const(_ref: float, value: float) -> float:
    return value
