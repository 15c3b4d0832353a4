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

import importlib.util
import inspect
import os
from typing import TYPE_CHECKING, Any

import numpy as np

from etc_gym.envs.jit_codegen import _compile
from etc_gym.envs.jit_codegen import _hoist_vector_field as _hoist_vector_field  # (tested directly)
from etc_gym.envs.jit_module import _module
from etc_gym.errors import InvalidInputError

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
        raise InvalidInputError(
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
        raise InvalidInputError(f"ETC_GYM_JIT_THREADS must be a positive integer (1 = serial), got {text!r}")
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
    added); ``terms`` ``(4, B)``: the reward terms in :data:`~etc_gym.envs.reward.REWARD_TERMS` order,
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
            raise InvalidInputError(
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


def _compiled(plant: Plant, parallel: bool) -> dict[str, Any]:
    key = (plant.fingerprint, parallel, tuple(plant.kernels.function_choice.items()))
    if key not in _COMPILED:
        _COMPILED[key] = _compile(plant, parallel=parallel)
    return _COMPILED[key]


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
