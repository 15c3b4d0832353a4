"""The step of one check period, written once: update or hold, integrate, measure, reward.

Every path of etc-gym runs these functions: the single and the batched environments, the
evaluator, the event-level environment, the certified schedule search, the planner and the
shield (:mod:`etc_gym.envs.loops` holds the loops over them).  They are plain Python on tuples
of floats, in the subset numba compiles: :mod:`etc_gym.envs.compiled` compiles this module's
text together with a plant's generated kernels (:class:`~etc_gym.plants.kernels.PlantKernels`:
the vector field ``_f``, the controller ``_control``, ``_lyapunov``, ``_diagnostics``,
``_inside``), so one source gives every path the same floating-point operations in the same
order.  Nothing here knows a plant: a state is a tuple of ``n`` floats, an input one of ``m``.

* :func:`check_period`: one check period of one episode (the environment's step), nominal or
  under a scenario (input disturbance, measurement noise, model mismatch, delay, lost updates;
  the random numbers drawn ahead per episode, :mod:`etc_gym.envs.draws`);
* :func:`advance`: the fixed-step RK4 substeps with a held input and the failure rule
  (leaving the domain, or a non-finite state), the state cost on the way;
* :func:`hold_test`: the certificate's test, ``V`` after one check period with the input held
  against the target ``V - rho (V - V_cont(t + dt))``, with a margin;
* :func:`reward_terms` (:data:`REWARD_TERMS`), :func:`violation`; the observation's encoding
  (:func:`~etc_gym.envs.step_observation.write_observation`) is in :mod:`etc_gym.envs.step_observation`.

The functions named ``_f``, ``_true_f``, ``_control``, ``_lyapunov``, ``_diagnostics`` and
``_inside`` below are stand-ins: they document what a plant provides, and the compiled module
replaces them with the plant's generated kernels.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from etc_gym.moved import module_getattr

__all__ = [
    "REWARD_TERMS",
    "INFO_FIELDS",
    "NO_DISTURBANCE",
    "PIECEWISE_CONSTANT",
    "BAND_LIMITED",
    "StepSettings",
    "Episode",
    "PeriodInfo",
    "check_period",
    "advance",
    "hold_test",
    "control",
    "lyapunov",
    "certificate_target",
    "continuous_reference",
    "reward_terms",
    "total",
    "violation",
    "observation_features",
]

REWARD_TERMS = ("update", "state", "failure", "error")
"""Names of the reward terms reported in ``info["reward_terms"]``, in the order :func:`reward_terms` returns them."""

NO_DISTURBANCE, PIECEWISE_CONSTANT, BAND_LIMITED = 0, 1, 2
"""The kinds of input disturbance (:attr:`StepSettings.disturbance_kind`)."""


# -- settings, the state of an episode, what a check period reports -------------------------------------
class StepSettings(NamedTuple):
    """Everything a check period needs besides the episode: the environment's configuration and
    scenario as plain numbers (built by :class:`~etc_gym.envs.core.EventTriggeredCore`)."""

    dt: float
    """Check period [s]."""
    substeps: int
    """RK4 steps per check period."""
    h: float
    """``dt / substeps``."""
    delay_substeps: int
    """Substeps before an update takes effect (0: at once)."""
    h_first: float
    """The RK4 step before the delayed update takes effect (``(h j) / j``, as a held period of ``j h``)."""
    h_then: float
    """The RK4 step after it (``h`` without a delay)."""
    max_steps: int
    """Check periods of an episode."""
    update_cost: float
    state_cost: float
    failure_penalty: float
    error_cost: float
    sigma: float
    """The paper's threshold parameter reported in the info."""
    violation_tolerance: float
    scenario: bool
    """Not the nominal model: the input is ``u + d``, the update uses the measured state."""
    mismatched: bool
    """The integrated model is the mismatched plant (``_true_f``)."""
    noisy: bool
    noise_scale: tuple
    """Standard deviation of the measurement noise per state (zeros when not noisy)."""
    disturbance_kind: int
    disturbance_amplitude: float
    switch_probability: float
    """Piecewise-constant disturbance: probability of a new value per check period."""
    band_decay: float
    """Band-limited disturbance: ``d <- band_decay d + band_gain xi``."""
    band_gain: float
    loss_probability: float
    zero_state: tuple
    """``n`` zeros (a state tuple of the plant's size)."""
    zero_input: tuple
    """``m`` zeros (an input tuple of the plant's size)."""
    zero_draws: tuple
    """``m + 1`` zeros (the disturbance draws of one check period)."""
    rho: float
    """The certificate's ``rho`` (:func:`certificate_target`)."""
    margin: float
    """Relative safety margin of the hold test (:func:`hold_test`)."""


class Episode(NamedTuple):
    """One episode at a check instant."""

    state: tuple
    held_state: tuple
    """The state the held input was computed from (the measured state at the last update)."""
    held_input: tuple
    measured: tuple
    """The state as the sensor sees it now (the state itself without noise)."""
    disturbance: tuple
    """The input disturbance of the last check period (zeros at the start)."""
    time: float
    last_event_time: float
    steps: int
    lyapunov: float
    """``V(state)``."""


class PeriodInfo(NamedTuple):
    """What one check period reports besides the reward's terms, all as floats (flags 0.0 / 1.0):
    the environments' info and the evaluator's record, in this order (:data:`INFO_FIELDS`)."""

    updated: float
    """The action: 1.0 where an update was asked for (it may be lost)."""
    time: float
    inter_event_time: float
    """The interval the update ends, NaN where no update took effect."""
    error_norm: float
    error_v_norm: float
    threshold: float
    lyapunov_before: float
    lyapunov_after: float
    stability_violation: float
    failed: float
    non_finite: float
    state_cost: float
    lost: float
    reward: float
    """The sum of the reward's terms (:func:`reward_terms`), in their order."""


INFO_FIELDS = PeriodInfo._fields
"""The fields of :class:`PeriodInfo`: the first rows of a step's record (:func:`etc_gym.envs.loops.step_rows`),
followed by one row per reward term (:data:`REWARD_TERMS`)."""


# -- the plant's functions (stand-ins; the compiled module uses the plant's generated kernels) ----------
def _f(*state_and_input: float) -> tuple:
    """``f(x, u)``, the vector field of the plant's nominal model, as a tuple of ``n`` floats."""
    raise NotImplementedError("compiled with a plant's kernels (etc_gym.envs.compiled)")


def _true_f(*state_and_input: float) -> tuple:
    """The vector field of the integrated model (the mismatched plant; ``_f`` otherwise)."""
    raise NotImplementedError("compiled with a plant's kernels (etc_gym.envs.compiled)")


def _control(*state: float) -> tuple:
    """``u = K(x)``, a tuple of ``m`` floats."""
    raise NotImplementedError("compiled with a plant's kernels (etc_gym.envs.compiled)")


def _lyapunov(*state: float) -> tuple:
    """``(V(x),)``: the certificate ``V = |y| + sqrt(w' P w)``."""
    raise NotImplementedError("compiled with a plant's kernels (etc_gym.envs.compiled)")


def _diagnostics(*state_and_held_state: float) -> tuple:
    """``(V(x), |z - x|, |e_v|, |w| + |y|^(p+1), |(y; w)|)`` for the state ``x`` and a held state ``z``."""
    raise NotImplementedError("compiled with a plant's kernels (etc_gym.envs.compiled)")


def _inside(*state: float) -> tuple:
    """``(x in the domain,)`` (False for NaN)."""
    raise NotImplementedError("compiled with a plant's kernels (etc_gym.envs.compiled)")


def tuple_setitem(values: tuple, index: int, value: Any) -> tuple:
    """``values`` with entry ``index`` replaced (numba's ``tuple_setitem`` intrinsic when compiled)."""
    return values[:index] + (value,) + values[index + 1 :]


def flag(value: bool) -> float:
    """1.0 or 0.0 (a flag of :class:`PeriodInfo`)."""
    return 1.0 if value else 0.0


# -- tuples as vectors -------------------------------------------------------------------------------
def axpy(x: tuple, a: float, k: tuple) -> tuple:
    """``x + a k`` per entry."""
    out = x
    for i in range(len(x)):
        out = tuple_setitem(out, i, x[i] + a * k[i])
    return out


def add(a: tuple, b: tuple) -> tuple:
    """``a + b`` per entry."""
    out = a
    for i in range(len(a)):
        out = tuple_setitem(out, i, a[i] + b[i])
    return out


def read(values: Any, b: int, at: int, like: tuple) -> tuple:
    """``len(like)`` values of row ``b`` of ``values`` from column ``at`` on, as a tuple (read in
    place: a row view would cost a reference count per call)."""
    out = like
    for i in range(len(like)):
        out = tuple_setitem(out, i, float(values[b, at + i]))
    return out


def square_norm(x: tuple) -> float:
    """``|x|^2``, summed left to right."""
    total = x[0] * x[0]
    for i in range(1, len(x)):
        total = total + x[i] * x[i]
    return total


def all_finite(x: tuple) -> bool:
    """Every entry finite."""
    for i in range(len(x)):
        if not math.isfinite(x[i]):
            return False
    return True


def as_observed(x: tuple, z: tuple) -> tuple[tuple, tuple]:
    """The state and held state as a trigger decodes them from the float32 observation:
    ``x = float64(float32(x))`` and ``z = x + float64(float32(z - x))``."""
    seen, held = x, z
    for i in range(len(x)):
        xi = float(np.float32(x[i]))
        seen = tuple_setitem(seen, i, xi)
        held = tuple_setitem(held, i, xi + float(np.float32(z[i] - x[i])))
    return seen, held


def decode_observation(obs: Any, b: int, like: tuple) -> tuple[tuple, tuple]:
    """The state and held state of observation ``obs[b]``, in float64: ``x = obs[b, :n]``,
    ``z = x + obs[b, n:2n]`` (the layout of :mod:`etc_gym.envs.observation`)."""
    n = len(like)
    x, z = like, like
    for i in range(n):
        xi = float(obs[b, i])
        x = tuple_setitem(x, i, xi)
        z = tuple_setitem(z, i, xi + float(obs[b, n + i]))
    return x, z


# -- integration -------------------------------------------------------------------------------------
def vector_field(x: tuple, u: tuple, true_model: bool) -> tuple:
    """``f(x, u)`` of the nominal model, or of the integrated one with ``true_model``."""
    if true_model:
        return _true_f(*(x + u))
    return _f(*(x + u))


def rk4(x: tuple, u: tuple | None, h: float, true_model: bool, d: tuple, disturbed: bool) -> tuple:
    """One classical Runge-Kutta step of length ``h``: with the input ``u`` held, or (``u`` None)
    of the continuous controller's closed loop ``x' = f(x, K(x))``, ``K`` recomputed at every stage
    (plus the disturbance ``d`` where ``disturbed``).  numba compiles the two cases apart (its
    branches on ``u is None`` are pruned by type)."""
    hh = 0.5 * h
    k1 = vector_field(x, stage_input(x, u, d, disturbed), true_model)
    p2 = axpy(x, hh, k1)
    k2 = vector_field(p2, stage_input(p2, u, d, disturbed), true_model)
    p3 = axpy(x, hh, k2)
    k3 = vector_field(p3, stage_input(p3, u, d, disturbed), true_model)
    p4 = axpy(x, h, k3)
    k4 = vector_field(p4, stage_input(p4, u, d, disturbed), true_model)
    return rk4_combine(x, h / 6.0, k1, k2, k3, k4)


def stage_input(x: tuple, u: tuple | None, d: tuple, disturbed: bool) -> tuple:
    """The input at an RK4 stage point ``x``: ``u`` held, or (``u`` None) the continuous
    controller's ``K(x)``, plus the disturbance ``d`` where ``disturbed``."""
    if u is None:
        k = control(x)
        return add(k, d) if disturbed else k
    return u


def rk4_combine(x: tuple, h6: float, k1: tuple, k2: tuple, k3: tuple, k4: tuple) -> tuple:
    """``x + h/6 (k1 + 2 (k2 + k3) + k4)`` per entry."""
    out = x
    for i in range(len(x)):
        out = tuple_setitem(out, i, x[i] + h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]))
    return out


def advance(
    x: tuple,
    u_first: tuple,
    u_then: tuple,
    switch: int,
    h_first: float,
    h_then: float,
    substeps: int,
    true_model: bool,
) -> tuple[tuple, float, bool, bool]:
    """One check period: ``substeps`` RK4 steps with ``u_first`` held for the first ``switch`` of
    them (of length ``h_first``) and ``u_then`` after (``h_then``).

    The failure rule: the period stops at the first substep that leaves the domain (the state is
    reported there) or turns non-finite (the last finite state is reported, and its cost is that
    of staying there).  The state cost ``int |x|^2 dt`` is the trapezoidal rule on the substeps,
    summed separately before and after the switch.

    :returns: ``(x, state cost, failed, non-finite)``.
    """
    cost_first = 0.0
    cost_then = 0.0
    failed = False
    non_finite = False
    for s in range(substeps):
        before = s < switch
        u = u_first if before else u_then
        h = h_first if before else h_then
        x_new = rk4(x, u, h, true_model, u, False)
        increment = (0.5 * h) * (square_norm(x) + square_norm(x_new))
        if not _inside(*x_new)[0]:
            failed = True
            if not all_finite(x_new):
                non_finite = True
                x_new = x
                sq = square_norm(x)
                increment = (0.5 * h) * (sq + sq)
        if before:
            cost_first = cost_first + increment
        else:
            cost_then = cost_then + increment
        x = x_new
        if failed:
            break
    return x, cost_first + cost_then, failed, non_finite


def lyapunov(x: tuple) -> float:
    """``V(x)``."""
    return _lyapunov(*x)[0]


def control(x: tuple) -> tuple:
    """``u = K(x)``."""
    return _control(*x)


# -- the certificate -----------------------------------------------------------------------------------
def certificate_target(x: tuple, v_now: float, s: StepSettings) -> float:
    """``V - rho (V - V_cont(t + dt))``: ``V_cont`` after one check period of the continuous
    controller from ``x`` on the nominal model (``V`` itself for ``rho = 0``)."""
    if s.rho == 0.0:
        return v_now
    xc = x
    for _ in range(s.substeps):
        xc = rk4(xc, None, s.h, False, s.zero_input, False)
    return v_now - s.rho * (v_now - lyapunov(xc))


def hold_test(x: tuple, u: tuple, v_now: float, target: float, s: StepSettings) -> tuple[tuple, float, bool, bool]:
    """The certificate's test: ``V`` after one check period from ``x`` with ``u`` held, on the
    nominal model, against ``target - margin |V(x)|``.

    :returns: ``(x after the period, its V, the test passed, the period left the domain)``; a
        period that leaves the domain (or a non-finite ``V``) never passes.
    """
    x_next, _, failed, _ = advance(x, u, u, 0, s.h, s.h, s.substeps, False)
    v_next = lyapunov(x_next)
    ok = (not failed) and v_next <= target - s.margin * abs(v_now)
    return x_next, v_next, ok, failed


def continuous_reference(xc: tuple, d: tuple, s: StepSettings) -> tuple:
    """The continuous controller's trajectory one check period on, under the scenario's
    disturbance ``d`` on the integrated model (the reference of the deviation ``D``)."""
    for _ in range(s.substeps):
        xc = rk4(xc, None, s.h, s.mismatched, d, s.scenario)
    return xc


# -- reward, violation, observation --------------------------------------------------------------
def reward_terms(updated: bool, state_cost: float, failed: bool, error_norm: float, s: StepSettings) -> tuple:
    """The terms of the reward of one check period, in the order of :data:`REWARD_TERMS`:
    ``-update_cost [updated]``, ``-state_cost int |x|^2 dt``, ``-failure_penalty [failed]`` and
    ``-error_cost |e|^2 dt`` (0 on a failed period, or at zero cost).  The reward is their sum
    (:func:`total`)."""
    return (
        -s.update_cost * updated,
        -s.state_cost * state_cost,
        -s.failure_penalty * failed,
        0.0 if (failed or s.error_cost == 0.0) else -s.error_cost * (error_norm * error_norm) * s.dt,
    )


def total(terms: tuple) -> float:
    """The sum of ``terms``, left to right."""
    out = terms[0]
    for j in range(1, len(terms)):
        out = out + terms[j]
    return out


def violation(v_after: float, v_before: float, s: StepSettings) -> bool:
    """``V`` grew by more than the relative tolerance (plus 1e-12)."""
    return v_after > v_before * (1.0 + s.violation_tolerance) + 1e-12


def observation_features(seen: tuple, held: tuple) -> tuple[float, float, float]:
    """``(|e_v|, |w| + |y|^(p+1), |(y; w)|)`` of the observed state and the held state."""
    diag = _diagnostics(*(seen + held))
    return diag[2], diag[3], diag[4]


# -- the scenario's effects --------------------------------------------------------------------------
def next_disturbance(d: tuple, first: bool, draws: tuple, s: StepSettings) -> tuple[tuple, int]:
    """The input disturbance over the coming check period from the episode's next draws ``draws``
    (``m + 1`` uniform or normal values); returns it and how many draws it used.

    Piecewise constant: a uniform value in ``[-A, A]`` per input at the first period, then a new
    one where a uniform draw falls below the switch probability.  Band limited: first-order
    low-pass filtered white noise (``A xi`` at the first period)."""
    if s.disturbance_kind == PIECEWISE_CONSTANT:
        low = -s.disturbance_amplitude
        width = s.disturbance_amplitude - low
        at = 0
        if not first:
            at = 1
            if not draws[0] < s.switch_probability:
                return d, at
        fresh = d
        for j in range(len(d)):
            fresh = tuple_setitem(fresh, j, low + width * draws[at + j])
        return fresh, at + len(d)
    if s.disturbance_kind == BAND_LIMITED:
        filtered = d
        for j in range(len(d)):
            xi = draws[j]
            value = s.disturbance_amplitude * xi if first else s.band_decay * d[j] + s.band_gain * xi
            filtered = tuple_setitem(filtered, j, value)
        return filtered, len(d)
    return d, 0


def measure(x: tuple, noise: tuple, s: StepSettings) -> tuple[tuple, int]:
    """The state as the sensor sees it: ``x + noise`` (the episode's next standard normal draw per
    state, ``noise``, scaled by the noise's deviation); returns it and how many draws it used."""
    if not s.noisy:
        return x, 0
    seen = x
    for i in range(len(x)):
        seen = tuple_setitem(seen, i, x[i] + noise[i] * s.noise_scale[i])
    return seen, len(x)


# -- one check period ----------------------------------------------------------------------------------
def check_period(
    ep: Episode, update: bool, draws: tuple | None, s: StepSettings
) -> tuple[Episode, PeriodInfo, tuple, tuple, tuple[int, int, int]]:
    """One check period of one episode: the environment's step.

    With ``update`` the input is recomputed, ``u = K(x)`` (of the measured state under noise;
    an update may be lost), else the held one is kept; the plant is integrated over the period
    (:func:`advance`, under the disturbance, with the delay, on the integrated model), measured,
    and the period's info (:class:`PeriodInfo`: the reward, ``V`` before and after, the violation
    test, the norms the paper's rule compares) and the reward's terms (:func:`reward_terms`)
    reported.

    :param draws: None for the nominal model (numba compiles that case without the scenario's
        code), else the scenario's next unused draws of the episode ``(noise, disturbance,
        loss)`` (``n`` normal values, ``m + 1`` disturbance values, a uniform value), of which
        the period uses what the scenario needs.
    :returns: ``(the episode after the period, its info, the reward's terms, the observation's
        features, the draws it used (noise, disturbance, loss))``.
    """
    x, z, u_held, d, t = ep.state, ep.held_state, ep.held_input, ep.disturbance, ep.time
    noise_used = dist_used = loss_used = 0
    lost = False
    if draws is not None:
        d, dist_used = next_disturbance(d, ep.steps == 0, draws[1], s)
        if update and s.loss_probability > 0.0:
            lost = draws[2] < s.loss_probability
            loss_used = 1
    effective = update and not lost
    if effective:
        inter_event = t - ep.last_event_time
        z = ep.measured
        u = control(z)
        t_last = t
    else:
        inter_event = math.nan
        u = u_held
        t_last = ep.last_event_time
    seen = x
    if draws is not None:
        x, cost, failed, non_finite = advance(
            x, add(u_held, d), add(u, d), s.delay_substeps, s.h_first, s.h_then, s.substeps, s.mismatched
        )
        seen, noise_used = measure(x, draws[0], s)
    else:
        x, cost, failed, non_finite = advance(x, u, u, 0, s.h, s.h, s.substeps, False)
        seen = x
    t = t + s.dt
    diag = _diagnostics(*(x + z))
    v_after, error_norm = diag[0], diag[1]
    features = (diag[2], diag[3], diag[4])
    if draws is not None and s.noisy:
        features = observation_features(seen, z)
    terms = reward_terms(update, cost, failed, error_norm, s)
    info = PeriodInfo(
        flag(update),
        t,
        inter_event,
        error_norm,
        diag[2],
        s.sigma * diag[3],
        ep.lyapunov,
        v_after,
        flag(violation(v_after, ep.lyapunov, s)),
        flag(failed),
        flag(non_finite),
        cost,
        flag(lost),
        total(terms),
    )
    after = Episode(x, z, u, seen, d, t, t_last, ep.steps + 1, v_after)
    return after, info, terms, features, (noise_used, dist_used, loss_used)


__getattr__ = module_getattr(__name__)
