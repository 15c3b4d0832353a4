"""Compiled loops of the certified schedule search (numba): rows simulated one after another.

:func:`etc_gym.baselines.schedules.search_schedules` simulates many short, unequal runs (hold
while the certificate allows it; the greedy rule to a window's end).  On numpy arrays every check
period costs a few hundred array operations whatever the number of rows, which small batches (the
planner plans one episode at a time) cannot amortise.  Here each row runs to its end inside one
compiled loop built from the plant's generated float kernels (the same source text as the numpy
path): ``_substep`` (the environment's RK4 step with its domain check), ``_lyapunov`` and
``_control``.  The arithmetic is the numpy step's, in its order; where the plant's kernels take a
function from numpy (:data:`etc_gym.plants.codegen.FUNCTION_CHOICES`), numba calls libm's instead,
1e-16 relative off, so there the states may differ from the environment's in the last bits (the
search's results are replayed and verified in the environment, :func:`etc_gym.evaluation.search_certified_schedule`).

``run(X, U, V, start, end, greedy, h, substeps, stop, failed, counts, steps, cap, state_out)``:

* rows ``b`` at check ``start[b]`` (state ``X[b]``, held input ``U[b]``, ``V[b] = V(X[b])``) run to
  check ``end[b]``, holding while holding keeps ``V(t + dt) <= V(t)`` (``rho = 0``; the target with
  ``rho > 0`` needs the closed-loop prediction: numpy's path) and the state stays in the domain;
* ``greedy``: where it does not, the row updates (``u = K(x)``) and goes on; the update's step is
  written to ``steps[cursor[b] + counts[b]]`` (room for ``end - start`` per row) and ``counts[b]``
  incremented; otherwise the row stops: ``stop[b]`` is that check (``end[b]`` if none);
* ``failed[b]``: the state left the domain or turned non-finite on an update's step;
* ``state_out[b]``: the state where the row stopped (or ended).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from etc_gym.envs.jit import _module

if TYPE_CHECKING:
    from etc_gym.plants.numeric import Plant

__all__ = ["event_loop", "schedule_loops"]

_COMPILED: dict[Any, Any] = {}


def schedule_loops(plant: Plant) -> tuple[Any, Any]:
    """``(run, states_at)`` compiled for ``plant`` (once per plant and process; see the module
    docstring).  ``states_at(X, U, start, picks, counts, h, substeps, out)`` holds ``U`` from
    check ``start[b]`` and writes the states at checks ``picks[b, :counts[b]]`` (increasing) to ``out[b]``.

    :raises ImportError: without numba.
    """
    key = (plant.fingerprint, tuple(plant.kernels.function_choice.items()))
    if key not in _COMPILED:
        _COMPILED[key] = _compile(plant)
    return _COMPILED[key]


def _compile(plant: Plant) -> tuple[Any, Any]:
    n, m = plant.n, plant.m
    xs = [f"x{i}" for i in range(n)]
    ns_ = [f"n{i}" for i in range(n)]
    us = [f"u{j}" for j in range(m)]

    def hold_step(indent: str, source: str) -> list[str]:
        """``n..`` after one check period from ``source..`` with ``u..`` held; ``ok`` False where a
        substep left the domain (as integrate_held_unchecked stops there)."""
        return [
            *[f"{indent}n{i} = {source}{i}" for i in range(n)],
            f"{indent}ok = True",
            f"{indent}for s in range(substeps):",
            f"{indent}    {', '.join(ns_)}, ok, inc = _substep({', '.join(ns_ + us)}, h)",
            f"{indent}    if not ok:",
            f"{indent}        break",
        ]

    body = [
        "def _run(X, U, V, start, end, greedy, h, substeps, stop, failed, counts, steps, cap, state_out):",
        "    for b in range(X.shape[0]):",
        *[f"        x{i} = X[b, {i}]" for i in range(n)],
        *[f"        u{j} = U[b, {j}]" for j in range(m)],
        "        v = V[b]",
        "        i = start[b]",
        "        stop[b] = end[b]",
        "        failed[b] = False",
        "        counts[b] = 0",
        "        while i < end[b]:",
        *hold_step("            ", "x"),
        f"            vn = _lyapunov({', '.join(ns_)})[0]",
        "            if not (ok and np.isfinite(vn) and vn <= v):",
        "                if not greedy:",
        "                    stop[b] = i",
        "                    break",
        f"                {', '.join(us)}, = _control({', '.join(xs)})",
        *hold_step("                ", "x"),
        f"                vn = _lyapunov({', '.join(ns_)})[0]",
        "                if counts[b] < cap:",
        "                    steps[b, counts[b]] = i",
        "                counts[b] += 1",
        "                if not ok:",
        "                    failed[b] = True",
        "                    stop[b] = i",
        "                    break",
        *[f"            x{i} = n{i}" for i in range(n)],
        "            v = vn",
        "            i += 1",
        *[f"        state_out[b, {i}] = x{i}" for i in range(n)],
        "",
        "def _states_at(X, U, start, picks, counts, h, substeps, out):",
        "    for b in range(X.shape[0]):",
        *[f"        x{i} = X[b, {i}]" for i in range(n)],
        *[f"        u{j} = U[b, {j}]" for j in range(m)],
        "        i = start[b]",
        "        for c in range(counts[b]):",
        "            while i < picks[b, c]:",
        *hold_step("                ", "x"),
        *[f"                x{i} = n{i}" for i in range(n)],
        "                i += 1",
        *[f"            out[b, c, {i}] = x{i}" for i in range(n)],
    ]
    namespace = _jit_functions(plant, body, "schedule")
    return namespace["_run"], namespace["_states_at"]


def event_loop(plant: Plant) -> Any:
    """The compiled holds of the event-level environment (:mod:`etc_gym.baselines.events`), once
    per plant and process:

    ``run(X, Z, U, T, TL, S, hold, max_steps, shield, h, substeps, dt, weights, Xo, Zo, Uo, To, TLo, So, taken, forced, ended, sums)``

    Row ``b`` updates at its check instant (``u = K(x)``) and holds for ``hold[b]`` check periods,
    each the environment's step (its RK4 substeps, domain check, state cost, reward terms with
    ``weights = (update_cost, state_cost, failure_penalty, error_cost)`` in the step's order of
    operations), ending earlier where the episode ends (``ended[b]``: 1 terminated, 2 truncated at
    ``max_steps``) or, with ``shield``, where the shield forces an update: holding would let ``V``
    grow over the next check period, judged as :class:`~etc_gym.baselines.certified.Shield` judges
    it, on the float32 observation (the state and held state rounded as the observation rounds
    them; ``rho = 0``).  Writes the new state, held state, input, time, last event time and steps,
    the check periods taken, whether the shield ended the hold, and ``sums``: the reward and its
    four terms summed over the hold.

    :raises ImportError: without numba.
    """
    key = ("events", plant.fingerprint, tuple(plant.kernels.function_choice.items()))
    if key not in _COMPILED:
        _COMPILED[key] = _compile_events(plant)
    return _COMPILED[key]


def _compile_events(plant: Plant) -> Any:
    n, m = plant.n, plant.m
    xs = [f"x{i}" for i in range(n)]
    zs = [f"z{i}" for i in range(n)]
    ns_ = [f"n{i}" for i in range(n)]
    us = [f"u{j}" for j in range(m)]
    qs = [f"q{i}" for i in range(n)]
    ws = [f"w{j}" for j in range(m)]
    body = [
        "def _events(X, Z, U, T, TL, S, hold, max_steps, shield, h, substeps, dt, weights, Xo, Zo, Uo, To, TLo, So, taken, forced, ended, sums):",
        "    update_cost, state_cost, failure_cost, error_cost = -weights[0], -weights[1], -weights[2], -weights[3]",
        "    for b in range(X.shape[0]):",
        *[f"        x{i} = X[b, {i}]" for i in range(n)],
        *[f"        z{i} = x{i}" for i in range(n)],
        f"        {', '.join(us)}, = _control({', '.join(xs)})",
        "        t = T[b]",
        "        tl = t",
        "        s = S[b]",
        "        k = 0",
        "        end = 0",
        "        frc = False",
        "        total = 0.0",
        "        su = 0.0",
        "        st = 0.0",
        "        sf = 0.0",
        "        se = 0.0",
        "        while True:",
        "            c = 0.0",
        "            fail = False",
        *[f"            n{i} = x{i}" for i in range(n)],
        "            for ss in range(substeps):",
        f"                {', '.join(ns_)}, ok, inc = _substep({', '.join(xs + us)}, h)",
        "                if not ok:",
        "                    fail = True",
        f"                    if not ({' and '.join(f'np.isfinite({v})' for v in ns_)}):",
        *[f"                        n{i} = x{i}" for i in range(n)],
        f"                        sq = {' + '.join(f'{x}*{x}' for x in xs)}",
        "                        inc = (0.5 * h) * (sq + sq)",
        "                c = inc if ss == 0 else c + inc",
        *[f"                x{i} = n{i}" for i in range(n)],
        "                if fail:",
        "                    break",
        f"            v, en, ev, ts, yw = _diagnostics({', '.join(xs + zs)})",
        "            t_update = update_cost * (1.0 if k == 0 else 0.0)",
        "            t_state = state_cost * c",
        "            t_failure = failure_cost * (1.0 if fail else 0.0)",
        "            t_error = 0.0 if (fail or error_cost == 0.0) else error_cost * (en * en) * dt",
        "            r = ((t_update + t_state) + t_failure) + t_error",
        "            if k == 0:",
        "                total, su, st, sf, se = r, t_update, t_state, t_failure, t_error",
        "            else:",
        "                total, su, st, sf, se = total + r, su + t_update, st + t_state, sf + t_failure, se + t_error",
        "            t = t + dt",
        "            s += 1",
        "            k += 1",
        "            if fail:",
        "                end = 1",
        "                break",
        "            if s >= max_steps:",
        "                end = 2",
        "                break",
        "            if k >= hold[b]:",
        "                break",
        "            if shield:  # the shield's test on the observation's float32 state and error",
        *[f"                q{i} = np.float64(np.float32(x{i}))" for i in range(n)],
        *[f"                p{i} = q{i} + np.float64(np.float32(z{i} - x{i}))" for i in range(n)],
        f"                v_now = _lyapunov({', '.join(qs)})[0]",
        f"                {', '.join(ws)}, = _control({', '.join(f'p{i}' for i in range(n))})",
        "                for ss in range(substeps):",
        f"                    {', '.join(qs)}, = _rk4({', '.join(qs + ws)}, h)",
        f"                v_held = _lyapunov({', '.join(qs)})[0]",
        "                if not (np.isfinite(v_held) and v_held <= v_now):",
        "                    frc = True",
        "                    break",
        *[f"        Xo[b, {i}] = x{i}" for i in range(n)],
        *[f"        Zo[b, {i}] = z{i}" for i in range(n)],
        *[f"        Uo[b, {j}] = u{j}" for j in range(m)],
        "        To[b] = t",
        "        TLo[b] = tl",
        "        So[b] = s",
        "        taken[b] = k",
        "        forced[b] = frc",
        "        ended[b] = end",
        "        sums[b, 0] = total",
        "        sums[b, 1] = su",
        "        sums[b, 2] = st",
        "        sums[b, 3] = sf",
        "        sums[b, 4] = se",
    ]
    return _jit_functions(plant, body, "events")["_events"]


def _jit_functions(plant: Plant, body: list[str], tag: str) -> dict[str, Any]:
    """The plant's generated float kernels and ``body`` compiled by numba (calls between them
    resolve to the compiled functions), through the JIT's disk cache (:func:`etc_gym.envs.jit._module`)."""
    import numba

    src = plant.kernels.scalar_source()
    aliases = [f"_{fqn.replace('.', '_')} = numpy_function({fqn!r})" for fqn in sorted(src.names | {"numpy.sqrt"})]
    text = "\n".join(
        [
            f'"""The compiled {tag} loops of plant {plant.name!r}, generated by etc_gym.envs.jit_schedule."""',
            "",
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
    jit = numba.njit(cache=on_disk, nogil=True, error_model="numpy")
    names = [line[4 : line.index("(")] for line in text.splitlines() if line.startswith("def ")]
    for name in names:
        namespace[name] = jit(namespace[name])
    return namespace
