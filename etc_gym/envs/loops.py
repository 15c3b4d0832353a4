"""The loops over the step: every compiled driver of etc-gym.

Each function here runs the step of :mod:`etc_gym.envs.step` (or one of its parts) over the rows
of a batch, and is compiled with it and the plant's kernels by :mod:`etc_gym.envs.compiled`:

* :func:`step_rows`: one check period of every episode of a batch (the single, the batched and
  the SB3 environments, the evaluator);
* :func:`observe_rows`, :func:`lyapunov_rows`, :func:`control_rows`, :func:`measure_rows`: what a
  reset needs (the first observation, ``V``, ``u = K(x)``, the first measurement);
* :func:`certificate_rows`: the certificate on the exact states (the evaluator's breach counts);
* :func:`reference_rows`: the continuous controller's trajectory (the evaluator's deviation ``D``);
* :func:`shield_rows`: the shield's decisions on observations;
* :func:`event_rows`: the event-level environment's holds (check periods until the next decision);
* :func:`hold_rows`, :func:`states_at_rows`, :func:`certified_hold_rows`: the certified schedule
  search's rollouts and the certified hold after an update;
* :func:`advance_rows`: one check period with the input held (:func:`etc_gym.envs.integrator.integrate_held`).

Arrays are float64 (observations float32, counters int64); a state is read from a row into a
tuple and written back.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # in the compiled module these are the same module's functions (etc_gym.envs.compiled)
    from etc_gym.envs.step import (
        Episode,
        StepSettings,
        advance,
        as_observed,
        certificate_target,
        check_period,
        continuous_reference,
        control,
        decode_observation,
        flag,
        hold_test,
        lyapunov,
        measure,
        observation_features,
        read,
        tuple_setitem,
    )
    from etc_gym.envs.step_observation import log_features, write_observation

__all__ = [
    "step_rows",
    "observe_rows",
    "lyapunov_rows",
    "control_rows",
    "measure_rows",
    "certificate_rows",
    "reference_rows",
    "shield_rows",
    "event_rows",
    "hold_rows",
    "states_at_rows",
    "certified_hold_rows",
    "plan_rows",
    "advance_rows",
    "CERTIFICATE_COLUMNS",
    "SHIELD_COUNTERS",
]

CERTIFICATE_COLUMNS = ("V", "target", "V_hold", "hold_ok", "V_update", "update_ok")
"""The columns :func:`certificate_rows` writes."""
SHIELD_COUNTERS = ("checks", "policy_updates", "forced", "unavoidable")
"""The counters :func:`shield_rows` adds to."""


def write(out: Any, b: int, values: tuple) -> None:
    """``out[b, :len(values)] = values``."""
    for i in range(len(values)):
        out[b, i] = values[i]


def load_episode(
    X: Any, Z: Any, U: Any, M: Any, D: Any, T: Any, TL: Any, S: Any, VB: Any, b: int, s: StepSettings
) -> Episode:
    """Row ``b`` of a batch as an :class:`~etc_gym.envs.step.Episode`."""
    return Episode(
        read(X, b, 0, s.zero_state),
        read(Z, b, 0, s.zero_state),
        read(U, b, 0, s.zero_input),
        read(M, b, 0, s.zero_state),
        read(D, b, 0, s.zero_input),
        T[b],
        TL[b],
        S[b],
        VB[b],
    )


def step_rows(
    X: Any, Z: Any, U: Any, M: Any, D: Any, T: Any, TL: Any, S: Any, VB: Any, update: Any,
    noise: Any, noise_at: Any, dist: Any, dist_at: Any, loss: Any, loss_at: Any, s: StepSettings,
    Xo: Any, Zo: Any, Uo: Any, Mo: Any, Do: Any, To: Any, TLo: Any, So: Any, VBo: Any, record: Any, obs: Any,
) -> None:  # fmt: skip
    """One check period of every row: the episodes' state in ``X .. VB`` (state, held state, held
    input, measured state, disturbance, time, last event time, steps, ``V``), the actions
    ``update``, the draws and their positions (advanced in place); the new state into ``Xo .. VBo``
    (each row is read before it is written: the outputs may be the inputs),
    the period's :class:`~etc_gym.envs.step.PeriodInfo` and the reward's terms into the row
    ``record[b]`` and the observation into ``obs[b]`` (row-major: one row's values together, as
    the columns of a column-major record would fall into the same cache sets)."""
    raw = np.empty((X.shape[0], 3))
    for b in range(X.shape[0]):
        ep = load_episode(X, Z, U, M, D, T, TL, S, VB, b, s)
        if s.scenario:  # the episode's next draws (the buffers hold a period's worth)
            noise_draws, dist_draws, loss_draw = s.zero_state, s.zero_draws, 0.0
            if s.noisy:
                noise_draws = read(noise, b, noise_at[b], s.zero_state)
            if s.disturbance_kind != 0:
                dist_draws = read(dist, b, dist_at[b], s.zero_draws)
            if s.loss_probability > 0.0:
                loss_draw = loss[b, loss_at[b]]
            after, info, terms, features, used = check_period(ep, update[b], (noise_draws, dist_draws, loss_draw), s)
        else:
            after, info, terms, features, used = check_period(ep, update[b], None, s)
        write(Xo, b, after.state)
        write(Zo, b, after.held_state)
        write(Uo, b, after.held_input)
        write(Mo, b, after.measured)
        write(Do, b, after.disturbance)
        To[b] = after.time
        TLo[b] = after.last_event_time
        So[b] = after.steps
        VBo[b] = after.lyapunov
        for j in range(len(info)):
            record[b, j] = info[j]
        for j in range(len(terms)):
            record[b, len(info) + j] = terms[j]
        write_observation(obs, b, after.measured, after.held_state, after.time - after.last_event_time, features, raw)
        noise_at[b] += used[0]
        dist_at[b] += used[1]
        loss_at[b] += used[2]
    log_features(raw, obs, 2 * len(s.zero_state) + 1)


def observe_rows(M: Any, Z: Any, T: Any, TL: Any, s: StepSettings, obs: Any) -> None:
    """The observations of measured states ``M`` with held states ``Z`` (a reset's first observation)."""
    raw = np.empty((M.shape[0], 3))
    for b in range(M.shape[0]):
        seen, held = read(M, b, 0, s.zero_state), read(Z, b, 0, s.zero_state)
        write_observation(obs, b, seen, held, T[b] - TL[b], observation_features(seen, held), raw)
    log_features(raw, obs, 2 * len(s.zero_state) + 1)


def lyapunov_rows(X: Any, s: StepSettings, out: Any) -> None:
    """``V`` of every row."""
    for b in range(X.shape[0]):
        out[b] = lyapunov(read(X, b, 0, s.zero_state))


def control_rows(X: Any, s: StepSettings, out: Any) -> None:
    """``u = K(x)`` of every row."""
    for b in range(X.shape[0]):
        write(out, b, control(read(X, b, 0, s.zero_state)))


def measure_rows(X: Any, noise: Any, noise_at: Any, s: StepSettings, out: Any) -> None:
    """Every row as the sensor sees it (the draws' positions advanced in place)."""
    for b in range(X.shape[0]):
        seen, used = measure(read(X, b, 0, s.zero_state), read(noise, b, noise_at[b], s.zero_state), s)
        noise_at[b] += used
        write(out, b, seen)


def certificate_rows(X: Any, Z: Any, s: StepSettings, out: Any) -> None:
    """The certificate at the check instant of every row, on the exact states ``X`` with the input
    ``K(Z)`` held: the columns of :data:`CERTIFICATE_COLUMNS` (``V``, the target, ``V`` after
    holding and whether that keeps the certificate, ``V`` after updating and whether that does;
    the update is predicted only where holding breaks it: elsewhere NaN and 1)."""
    for b in range(X.shape[0]):
        x = read(X, b, 0, s.zero_state)
        v = lyapunov(x)
        target = certificate_target(x, v, s)
        _, v_hold, hold_ok, _ = hold_test(x, control(read(Z, b, 0, s.zero_state)), v, target, s)
        v_update, update_ok = math.nan, True
        if not hold_ok:
            _, v_update, update_ok, _ = hold_test(x, control(x), v, target, s)
        write(out, b, (v, target, v_hold, flag(hold_ok), v_update, flag(update_ok)))


def reference_rows(Xc: Any, D: Any, s: StepSettings, out: Any) -> None:
    """The continuous controller's trajectory one check period on, under the disturbance ``D``."""
    for b in range(Xc.shape[0]):
        write(out, b, continuous_reference(read(Xc, b, 0, s.zero_state), read(D, b, 0, s.zero_input), s))


def shield_rows(
    obs: Any, proposed: Any, s: StepSettings, keep_unavoidable: bool, actions: Any, masks: Any, counters: Any
) -> None:
    """The shield's decision on every observation: the observed state and held state (as a
    trigger decodes them), the certificate's hold test, and where it fails the update's; a
    proposed hold (``proposed[b] == 0``) becomes an update where holding fails, unless updating
    fails too and ``keep_unavoidable``.  ``actions[b]``: the shielded action; ``masks[b]``:
    ``(hold_ok, update_ok, forced, unavoidable)``; ``counters`` += the counts of
    :data:`SHIELD_COUNTERS`."""
    for b in range(obs.shape[0]):
        x, z = decode_observation(obs, b, s.zero_state)
        v = lyapunov(x)
        target = certificate_target(x, v, s)
        _, _, hold_ok, _ = hold_test(x, control(z), v, target, s)
        update_ok = True
        if not hold_ok:
            _, _, update_ok, _ = hold_test(x, control(x), v, target, s)
        unavoidable = not hold_ok and not update_ok
        action = proposed[b]
        forced = action == 0 and not hold_ok and (update_ok or not keep_unavoidable)
        actions[b] = 1 if forced else action
        masks[b, 0], masks[b, 1], masks[b, 2], masks[b, 3] = hold_ok, update_ok, forced, unavoidable
        counters[0] += 1
        counters[1] += action != 0
        counters[2] += forced
        counters[3] += unavoidable


def event_rows(
    X: Any, Z: Any, U: Any, T: Any, TL: Any, S: Any, hold: Any, shield: bool, s: StepSettings,
    taken: Any, forced: Any, ended: Any, sums: Any,
) -> None:  # fmt: skip
    """The event-level environment's holds, row by row, in place: update now (``u = K(x)``), then
    hold for ``hold[b]`` check periods (the step of :func:`~etc_gym.envs.step.check_period`),
    fewer where the episode ends (``ended[b]``: 1 terminated, 2 truncated at ``max_steps``) or,
    with ``shield``, where the certificate's hold test fails at a check instant (on the state as
    the observation shows it, as the shield judges it; ``forced[b]``).  ``taken[b]``: the check
    periods held; ``sums[b]``: the reward and each of its terms summed over them."""
    for b in range(X.shape[0]):
        x = read(X, b, 0, s.zero_state)
        ep = Episode(
            x, read(Z, b, 0, s.zero_state), read(U, b, 0, s.zero_input), x, s.zero_input, T[b], TL[b], S[b], lyapunov(x)
        )
        k, end, cut = 0, 0, False
        while True:
            ep, info, terms, _, _ = check_period(ep, k == 0, None, s)
            if k == 0:
                sums[b, 0] = info.reward
            else:
                sums[b, 0] = sums[b, 0] + info.reward
            for j in range(len(terms)):
                sums[b, 1 + j] = terms[j] if k == 0 else sums[b, 1 + j] + terms[j]
            k += 1
            if info.failed:
                end = 1
                break
            if ep.steps >= s.max_steps:
                end = 2
                break
            if k >= hold[b]:
                break
            if shield:
                seen, held = as_observed(ep.state, ep.held_state)
                v = lyapunov(seen)
                _, _, ok, _ = hold_test(seen, control(held), v, certificate_target(seen, v, s), s)
                if not ok:
                    cut = True
                    break
        write(X, b, ep.state)
        write(Z, b, ep.held_state)
        write(U, b, ep.held_input)
        T[b], TL[b], S[b] = ep.time, ep.last_event_time, ep.steps
        taken[b], forced[b], ended[b] = k, cut, end


def allowed_hold(
    x: tuple, u: tuple, v: float, s: StepSettings, hold_unavoidable: bool, rtol: float
) -> tuple[tuple, float, bool, bool]:
    """Holding ``u`` one check period from ``x`` (``V(x) = v``) in a schedule: ``(x next, V next,
    allowed, failed)``; allowed where holding keeps the certificate, or (``hold_unavoidable``)
    where updating would break it too (by more than ``rtol |V|``)."""
    target = certificate_target(x, v, s)
    x_next, v_next, ok, failed = hold_test(x, u, v, target, s)
    if not ok and not failed and hold_unavoidable:
        _, v_update, _, failed_update = hold_test(x, control(x), v, target, s)
        if not (not failed_update and v_update <= target + rtol * abs(v)):
            ok = True
    return x_next, v_next, ok, failed


# -- rollouts of an ensemble: the certified schedule search, the planners, the certified hold ---------
# A row is one plan's ensemble: ``E`` members (the nominal state, perturbed copies, a finer
# integrator), each with its own state and held input (``XE[r, e]``, ``UE[r, e]``); an update is
# at the same check instant for every member, each computing ``K`` from its own state; a hold is
# allowed where it is allowed for every member.  Member ``e`` runs with ``s_fine`` where
# ``fine[e]`` (more substeps), else with ``s``.  A nominal plan is an ensemble of one.  The
# members live in tuples (``like``: ``E`` zero states, ``like_u``: ``E`` zero inputs, ``fine``:
# ``E`` flags).  A loop over the members indexes the tuples at a run-time index, which numba
# compiles to a copy of the tuple on the stack per access: the member functions of the hold loop
# take a plan of one member (the exact model: the schedule search, the exact planner) without the
# loop, about a fifth faster.


def read_members(XE: Any, r: int, like: tuple) -> tuple:
    """The members' states (or inputs) of row ``r``, ``XE[r]``, as a tuple of tuples."""
    out = like
    for e in range(len(like)):
        member = like[e]
        for i in range(len(member)):
            member = tuple_setitem(member, i, float(XE[r, e, i]))
        out = tuple_setitem(out, e, member)
    return out


def members_lyapunov(W: tuple, like_v: tuple) -> tuple:
    """``V`` of every member's state."""
    out = like_v
    for e in range(len(W)):
        out = tuple_setitem(out, e, lyapunov(W[e]))
    return out


def members_hold(
    W: tuple, UW: tuple, VW: tuple, s: StepSettings, s_fine: StepSettings, fine: tuple, hold_unavoidable: bool,
    rtol: float,
) -> tuple[bool, tuple, tuple]:  # fmt: skip
    """Every member holds its input one check period (:func:`allowed_hold`): ``(allowed for every
    member, the next states, their V)`` (stopping at the first member not allowed)."""
    if len(W) == 1:  # one member (the exact model): constant indices, no loop (the note above)
        x_next, v_next, ok, _ = allowed_hold(W[0], UW[0], VW[0], s_fine if fine[0] else s, hold_unavoidable, rtol)
        if not ok:
            return False, W, VW
        return True, tuple_setitem(W, 0, x_next), tuple_setitem(VW, 0, v_next)
    XN, VN = W, VW
    for e in range(len(W)):
        se = s_fine if fine[e] else s
        x_next, v_next, ok, _ = allowed_hold(W[e], UW[e], VW[e], se, hold_unavoidable, rtol)
        if not ok:
            return False, W, VW
        XN = tuple_setitem(XN, e, x_next)
        VN = tuple_setitem(VN, e, v_next)
    return True, XN, VN


def members_update(
    W: tuple, UW: tuple, VW: tuple, s: StepSettings, s_fine: StepSettings, fine: tuple
) -> tuple[bool, tuple, tuple, tuple]:
    """Every member updates (``u = K(x)`` of its own state) and holds the new input one check
    period: ``(some member left the domain, the new inputs, the next states, their V)``."""
    if len(W) == 1:  # one member: constant indices, no loop (the note above)
        se = s_fine if fine[0] else s
        u = control(W[0])
        x_next, _, failed, _ = advance(W[0], u, u, 0, se.h, se.h, se.substeps, False)
        return failed, tuple_setitem(UW, 0, u), tuple_setitem(W, 0, x_next), tuple_setitem(VW, 0, lyapunov(x_next))
    left = False
    XN, UN, VN = W, UW, VW
    for e in range(len(W)):
        se = s_fine if fine[e] else s
        u = control(W[e])
        x_next, _, failed, _ = advance(W[e], u, u, 0, se.h, se.h, se.substeps, False)
        UN = tuple_setitem(UN, e, u)
        XN = tuple_setitem(XN, e, x_next)
        VN = tuple_setitem(VN, e, lyapunov(x_next))
        left = left or failed
    return left, UN, XN, VN


def hold_rows(
    XE: Any, UE: Any, start: Any, end: Any, greedy: bool, s: StepSettings, s_fine: StepSettings, fine: tuple,
    like: tuple, like_u: tuple, like_v: tuple, hold_unavoidable: bool, rtol: float, stop: Any, failed: Any,
    counts: Any, steps: Any,
) -> None:  # fmt: skip
    """Rollouts of the certified schedule search: row ``r``'s ensemble at check ``start[r]`` holds
    while holding is allowed for every member, up to check ``end[r]``.  Where it is not, the row
    stops there (``stop[r]``; ``end[r]`` if never) or, with ``greedy``, every member updates, the
    check is recorded in ``steps[r, counts[r]]`` (while there is room) and the row goes on.
    ``failed[r]``: a member left the domain on an update's period."""
    cap = steps.shape[1]
    for r in range(XE.shape[0]):
        W, UW = read_members(XE, r, like), read_members(UE, r, like_u)
        VW = members_lyapunov(W, like_v)
        i = start[r]
        stop[r], failed[r], counts[r] = end[r], False, 0
        while i < end[r]:
            ok, XN, VN = members_hold(W, UW, VW, s, s_fine, fine, hold_unavoidable, rtol)
            if not ok:
                if not greedy:
                    stop[r] = i
                    break
                left, UW, XN, VN = members_update(W, UW, VW, s, s_fine, fine)
                if counts[r] < cap:
                    steps[r, counts[r]] = i
                counts[r] += 1
                if left:
                    failed[r] = True
                    stop[r] = i
                    break
            W, VW = XN, VN
            i += 1


def states_at_rows(
    XE: Any, UE: Any, start: Any, picks: Any, counts: Any, s: StepSettings, s_fine: StepSettings, fine: tuple,
    like: tuple, like_u: tuple, out: Any,
) -> None:  # fmt: skip
    """Row ``r``'s ensemble holds ``UE[r]`` from check ``start[r]``; the members' states at the checks
    ``picks[r, :counts[r]]`` (increasing) into ``out[r, c]`` (``(E, n)`` each)."""
    for r in range(XE.shape[0]):
        W, UW = read_members(XE, r, like), read_members(UE, r, like_u)
        for e in range(len(W)):
            se = s_fine if fine[e] else s
            x, u = W[e], UW[e]
            k = start[r]
            for c in range(counts[r]):
                while k < picks[r, c]:
                    x, _, _, _ = advance(x, u, u, 0, se.h, se.h, se.substeps, False)
                    k += 1
                for j in range(len(x)):
                    out[r, c, e, j] = x[j]


def certified_hold_rows(
    XE: Any, window: int, s: StepSettings, s_fine: StepSettings, fine: tuple, like: tuple, like_u: tuple,
    like_v: tuple, out: Any,
) -> None:  # fmt: skip
    """The longest certified hold of each row's ensemble after an update at its states, in check
    periods (at least 1, at most ``window``): the update's period, then holding while holding is
    allowed for every member (the greedy certified rule's next hold)."""
    for r in range(XE.shape[0]):
        W = read_members(XE, r, like)
        left, UW, W, VW = members_update(W, like_u, like_v, s, s_fine, fine)
        held = 1
        if not left:
            while held < window:
                ok, W, VW = members_hold(W, UW, VW, s, s_fine, fine, False, 0.0)
                if not ok:
                    break
                held += 1
        out[r] = held


def plan_rows(
    XE: Any, UE: Any, window: Any, stride: int, update_now: bool, s: StepSettings, s_fine: StepSettings,
    fine: tuple, like: tuple, like_u: tuple, like_v: tuple, holds: Any, scores: Any,
) -> None:  # fmt: skip
    """The receding-horizon planner's next update instant for each row's ensemble.

    With ``update_now`` every member updates at the row's check (``UE`` unused) and the hold ``m``
    after it is the ensemble's certified hold (as :func:`certified_hold_rows`); without, the
    members go on holding ``UE[r]`` and ``m`` is how long that stays allowed (0: not even one
    period).  The members' states on the way are kept.  Every ``stride``-th candidate next update
    ``j`` in ``(0, m]`` (``[0, m]`` without ``update_now``: ``j = 0`` updates now; ``m`` always
    among them, tried first) is scored by its updates up to check ``window[r]``: the update at
    ``j`` and the greedy rule's after it (for every member; a completion stops where it cannot
    beat the best so far); the least count wins, ties going to the later ``j``.  ``holds[r]``: the
    chosen ``j``, or ``window[r]`` where holding is allowed to the window's end (the caller plans
    again there, or the episode ends); ``scores[r]``: its count (0 then)."""
    E, n = XE.shape[1], XE.shape[2]
    longest = 1
    for r in range(XE.shape[0]):
        longest = max(longest, window[r])
    path = np.empty((longest + 1, E, n))
    for r in range(XE.shape[0]):
        end = window[r]
        W = read_members(XE, r, like)
        write_members(path, 0, W)
        held, first = 0, 0
        if update_now:
            left, UW, W, VW = members_update(W, like_u, like_v, s, s_fine, fine)
            write_members(path, 1, W)
            held, first = 1, 1
        else:
            left, UW, VW = False, read_members(UE, r, like_u), members_lyapunov(W, like_v)
        if not left:
            while held < end:
                ok, W, VW = members_hold(W, UW, VW, s, s_fine, fine, False, 0.0)
                if not ok:
                    break
                held += 1
                write_members(path, held, W)
        if held >= end:
            holds[r], scores[r] = end, 0
            continue
        best, best_j = 1 << 60, held
        j = held
        while j >= first:
            W = read_members(path, j, like)
            count = 1  # the update at j
            left, UJ, W, VW = members_update(W, like_u, like_v, s, s_fine, fine)
            i = j + 1
            while not left and i < end and count < best:
                ok, XN, VN = members_hold(W, UJ, VW, s, s_fine, fine, False, 0.0)
                if not ok:
                    left, UJ, XN, VN = members_update(W, UJ, VW, s, s_fine, fine)
                    count += 1
                W, VW = XN, VN
                i += 1
            if not left and count < best:
                best, best_j = count, j
            if j == first:
                break
            j = max(first, j - stride)
        holds[r], scores[r] = best_j, best


def write_members(out: Any, k: int, W: tuple) -> None:
    """``out[k, e] = W[e]`` for every member."""
    for e in range(len(W)):
        member = W[e]
        for i in range(len(member)):
            out[k, e, i] = member[i]


def advance_rows(X: Any, U: Any, s: StepSettings, Xo: Any, cost: Any, failed: Any, non_finite: Any) -> None:
    """One check period of every row with its input ``U[b]`` held (:func:`~etc_gym.envs.step.advance`
    on the integrated model): the state, its cost, whether it failed and whether it turned non-finite."""
    for b in range(X.shape[0]):
        u = read(U, b, 0, s.zero_input)
        x, cost[b], failed[b], non_finite[b] = advance(
            read(X, b, 0, s.zero_state), u, u, 0, s.h, s.h, s.substeps, s.mismatched
        )
        write(Xo, b, x)
