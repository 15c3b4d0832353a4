"""Certificates for the MIP's transient: unavoidable checks and greedy's updates under each form.

Issue 30 asks for a certificate under which the unavoidable checks of the benchmark's MIP starts
(checks where ``V`` grows whichever action is taken) fall to at most a tenth of today's.  This
script measures, for each certificate form and on the benchmark's MIP starts (the ``in`` and
``out`` sets exactly as ``benchmarks/certified_ppo.py`` builds them with its defaults, and the
paper's start), along the greedy certified rule's own trajectory under that form (hold wherever
holding keeps ``V`` from growing over the next check period, update elsewhere; rho = 0):

* the **unavoidable checks** per episode (holding and updating both let ``V`` grow, strict test);
* **greedy's updates** per episode (the update at reset counted as the library counts it);
* the **forced share**: the unavoidable checks over greedy's updates (pooled over the set);
* ``D``, greedy's deviation from the continuous controller (the library's definition:
  ``int |x - x_cont|^2 dt / int |x_cont|^2 dt``, trapezoidal, one RK4 step per check) and the
  episodes that leave the domain;

with the mean and a 95 % bootstrap interval over the starts (:func:`etc_gym.evaluation.statistics.mean_ci`,
seed 0).  Forms (everything from the plant's model; no number is copied):

a. **paper**: today's ``V = |y| + sqrt(w' P w)`` (``plant.kernels.lyapunov``), measured twice: by the
   library (:func:`etc_gym.evaluation.evaluate_certified` with the ``greedy_certified`` rule; the
   shield decides on float32 observations) and by this script's simulator (float64 decisions), a
   check of the simulator against the library's step;
b. **fitted polynomial** ``a y^2 + w'Pw + sum c_i z^e_i`` of :mod:`mip_certificate_fit` (weighted-
   homogeneous monomials, LP fit on sampled transients from seeded starts that are not the
   benchmark's; a Lyapunov function near the origin by construction, on the sampled states only
   on the transient); ``--fit`` runs the fit (about 40 minutes on one core) and saves its
   coefficients, the default loads the saved file;
c. **quadratic / linearisation forms**: (c1) the analysis' coordinates, ``a y^2 + w'Pw`` with
   ``a = a_crit / 2`` (the local analysis' bound, a proven local Lyapunov function); the closed
   loop's Jacobian ``A_cl`` at the origin split into its center direction (eigenvalue 0, left
   eigenvector ``l``, ``y_l = l' x``) and its stable part (coordinates ``s`` of the stable
   eigenspace, ``A_s' P_s + P_s A_s = -I``; ``A_cl' P + P A_cl = -Q`` itself has no solution, as
   ``A_cl`` is singular on the center direction): (c2) ``|y_l| + sqrt(s' P_s s)``, (c3)
   ``a y_l^2 + s' P_s s`` (a quadratic form of ``x``) and (c4) ``a y_l^4 + s' P_s s`` (the weights
   of the reduced dynamics, ``y^4 ~ |s|^2``), each for a few weights ``a`` (all reported: a
   weight chosen on these starts would be tuned on the test set);
d. **relative certificates**: holding is allowed where ``V_hold(t+dt) <= max(V(t), V_update(t+dt))``
   (holding never does worse than updating would, in ``V``), with the paper's ``V`` and with the
   fitted one.  No check is unavoidable under them (updating always satisfies the test: 0 by
   construction); the table reports instead the *forced* updates (holding worse than updating
   and ``V`` growing: every update of greedy but the reset's) and, as ``both grow``, the checks
   where ``V`` grows under both actions (the checks that the plain certificate would count
   unavoidable, here holds allowed).

    OMP_NUM_THREADS=1 python benchmarks/mip_certificate.py            # load the saved fit
    OMP_NUM_THREADS=1 python benchmarks/mip_certificate.py --fit      # refit (about 40 min) first

Writes ``benchmarks/results/mip_certificate.md`` and ``.json`` (atomically), the fit's coefficients
to ``benchmarks/results/mip_certificate_fit.json`` (with ``--fit``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import mip_certificate_fit as fit  # noqa: E402 - after the path set-up

RESULTS = HERE / "results"
FIT_FILE = RESULTS / "mip_certificate_fit.json"
SETS = ("in", "out", "paper")
Vfun = Callable[[np.ndarray], np.ndarray]


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# -- the benchmark's starts -----------------------------------------------------------------------
def benchmark_starts(plant: Any) -> dict[str, np.ndarray]:
    """The MIP's starts of ``benchmarks/certified_ppo.py`` with its defaults (``--random-starts``
    filling the reference set up to 20, ``--ood-starts 20 --ood-scale 2 --seed 0``) and the paper's."""
    from certified_ppo import ood_initial_states

    from etc_gym.agents.training import comparison_initial_states

    random_starts = max(0, 20 - len(plant.initial_set("reference")))
    return {
        "in": comparison_initial_states(plant, random_starts),
        "out": ood_initial_states(plant, 20, 2.0, 0),
        "paper": plant.initial_set("paper").reshape(-1, plant.n),
    }


# -- the simulator: the plant's model, batched over starts -------------------------------------------
class Loop:
    """The plant's vector field and controller (sympy, lambdified: :class:`mip_certificate_fit._Model`),
    one RK4 step per check period (the environment's default, ``substeps = 1``)."""

    def __init__(self, plant: Any, dt: float) -> None:
        self.model = fit._Model(plant)
        self.dt = dt

    def held(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return self.model.rk4_held(X, U, self.dt)

    def closed(self, X: np.ndarray) -> np.ndarray:
        """The continuous controller over one check period (``u = K(x)`` at every RK4 stage)."""
        return self.model.rk4_cl(X, self.dt)


def greedy(
    loop: Loop, forms: list[tuple[Vfun, bool]], X0: np.ndarray, steps: int, label: str = ""
) -> list[dict[str, np.ndarray]]:
    """The greedy certified rule under each certificate ``(V, relative)`` of ``forms`` from the
    starts ``X0``, every form's episodes in one batch (float64 decisions).

    Plain: hold iff ``V_hold <= V``; relative: hold iff ``V_hold <= max(V, V_update)``.  Counts per
    form and start: updates (a first check that updates counts, as in the library), checks where
    ``V`` grows under both actions (``both``: the plain certificate's unavoidable checks), the
    certificate's forced updates (holding not allowed), ``D`` against the continuous controller
    and the step of failure (leaving the domain; -1: none).  A failed episode stops counting."""
    model = loop.model
    F, S = len(forms), X0.shape[0]
    B = F * S
    X0b = np.tile(np.asarray(X0, float), (F, 1))
    X, Z = X0b.copy(), X0b.copy()
    Xc = np.asarray(X0, float).copy()  # the continuous controller's trajectory (the same for every form)
    alive = np.ones(B, bool)
    failed = np.full(B, -1)
    updates = np.zeros(B, np.int64)
    both = np.zeros(B, np.int64)
    forced = np.zeros(B, np.int64)
    num, den = np.zeros(B), np.zeros(S)
    low = np.full(B, np.inf)  # min V(x) / |x|^2 over the visited states (positivity, on the trajectory)
    relative = np.repeat([r for _, r in forms], S)
    blocks = [slice(f * S, (f + 1) * S) for f in range(F)]

    def values(X: np.ndarray) -> np.ndarray:
        return np.concatenate([V(X[b]) for (V, _), b in zip(forms, blocks)])

    v = values(X)
    started = time.time()
    for k in range(steps):
        Xh = loop.held(X, model.K(Z))
        Xu = loop.held(X, model.K(X))
        vh, vu = values(Xh), values(Xu)
        with np.errstate(invalid="ignore"):
            ok_h = np.isfinite(vh) & model.inside(Xh)
            hold_ok = ok_h & (vh <= v)
            update_ok = np.isfinite(vu) & (vu <= v) & model.inside(Xu)
            allowed = np.where(relative, ok_h & (vh <= np.maximum(v, vu)), hold_ok)
        both += alive & ~hold_ok & ~update_ok
        forced += alive & ~allowed
        updates += alive & ~allowed
        Xn = np.where(allowed[:, None], Xh, Xu)
        v = np.where(allowed, vh, vu)
        Z = np.where(allowed[:, None], Z, X)
        Xcn = loop.closed(Xc)
        e0 = np.sum((X - np.tile(Xc, (F, 1))) ** 2, axis=1)
        e1 = np.sum((Xn - np.tile(Xcn, (F, 1))) ** 2, axis=1)
        num += alive * 0.5 * loop.dt * (e0 + e1)
        den += 0.5 * loop.dt * (np.sum(Xc**2, axis=1) + np.sum(Xcn**2, axis=1))
        X, Xc = Xn, Xcn
        with np.errstate(invalid="ignore", divide="ignore"):
            low = np.where(alive, np.fmin(low, v / np.sum(X**2, axis=1)), low)
        out = alive & ~model.inside(X)
        if out.any():  # frozen at the start (their counts are final)
            failed[out] = k
            alive &= ~out
            X[out], Z[out] = X0b[out], X0b[out]
            v = values(X)
        if (k + 1) % 2500 == 0:
            log(f"    {label} step {k + 1}/{steps} ({time.time() - started:.0f} s)")
    out = []
    for (_, rel), b in zip(forms, blocks):
        out.append(
            {
                "updates": updates[b],
                "both": both[b],
                "forced": forced[b],
                "unavoidable": np.zeros(S, np.int64) if rel else both[b],
                "D": num[b] / np.where(den > 0, den, np.nan),
                "failed": failed[b],
                "min_V_ratio": low[b],
            }
        )
    return out


# -- certificate forms ----------------------------------------------------------------------------------
def paper_V(plant: Any) -> Vfun:
    kernel = plant.kernels.lyapunov

    def V(X: np.ndarray) -> np.ndarray:
        return np.asarray(kernel(*np.asarray(X, float).T)[0], float)

    return V


def fitted_V(cert: fit.Certificate) -> Vfun:
    def V(X: np.ndarray) -> np.ndarray:
        return fit.V_batch(X, cert)

    return V


def analysis_quadratic_V(plant: Any, a: float) -> Vfun:
    """``a y^2 + w' P w`` in the analysis' coordinates (the paper's ``P`` and manifold)."""
    co = fit._Coords(np.asarray(plant.analysis.M_inv, float), fit._manifold_coefficients(plant))
    P = np.asarray(plant.analysis.P, float)

    def V(X: np.ndarray) -> np.ndarray:
        Z = co.z(np.asarray(X, float))
        W = Z[:, 1:]
        return a * Z[:, 0] ** 2 + np.einsum("si,ij,sj->s", W, P, W)

    return V


def linearisation(plant: Any) -> dict[str, Any]:
    """The closed loop's Jacobian at the origin (sympy, the plant's equations), its center direction
    and the stable part's Lyapunov matrix: ``x = r y_l + R s`` with ``l' A = 0``, ``l' r = 1``,
    ``R`` a real basis of the stable eigenspace, ``A_s = (T^-1 A T)[1:, 1:]``, ``A_s' P_s + P_s A_s = -I``."""
    import scipy.linalg as sla
    import sympy as sp

    spec = plant.spec
    xs = list(spec.states)
    sub = dict(zip(spec.inputs, list(spec.controller)))
    f = sp.Matrix([e.subs(sub) for e in spec.vector_field])
    A = np.asarray(f.jacobian(xs).subs(dict.fromkeys(xs, 0)).evalf(), float)
    lam, right = np.linalg.eig(A)
    c = int(np.argmin(np.abs(lam)))
    if abs(lam[c]) > 1e-8 or np.sum(np.abs(lam) < 1e-8) != 1:
        raise ValueError(f"expected one zero eigenvalue of the closed loop's Jacobian, got {lam}")
    if np.max(np.real(np.delete(lam, c))) >= 0:
        raise ValueError("the closed loop's Jacobian has an unstable or second center eigenvalue")
    r = np.real(right[:, c])
    lam_l, left = np.linalg.eig(A.T)
    l_vec = np.real(left[:, int(np.argmin(np.abs(lam_l)))])
    l_vec = l_vec / (l_vec @ r)
    # the stable eigenspace: the null space of l' (A-invariant: l' A = 0 makes range(A) = null(l'))
    R = sla.null_space(l_vec[None, :])
    T = np.column_stack([r, R])
    Tinv = np.linalg.inv(T)
    As = (Tinv @ A @ T)[1:, 1:]
    Ps = sla.solve_continuous_lyapunov(As.T, -np.eye(As.shape[0]))
    return {"A": A, "eigenvalues": lam, "l": l_vec, "r": r, "Tinv": Tinv, "As": As, "Ps": Ps}


def linear_V(lin: dict[str, Any], kind: str, a: float = 1.0) -> Vfun:
    """(c2) ``|y_l| + sqrt(s'P_s s)``, (c3) ``a y_l^2 + s'P_s s``, (c4) ``a y_l^4 + s'P_s s``."""
    Tinv, Ps = lin["Tinv"], lin["Ps"]

    def V(X: np.ndarray) -> np.ndarray:
        Y = np.asarray(X, float) @ Tinv.T
        y, S = Y[:, 0], Y[:, 1:]
        q = np.einsum("si,ij,sj->s", S, Ps, S)
        if kind == "sqrt":
            return np.abs(y) + np.sqrt(np.maximum(q, 0.0))
        if kind == "y2":
            return a * y**2 + q
        if kind == "y4":
            return a * y**4 + q
        raise ValueError(kind)

    return V


# -- the library's own count (form a) ---------------------------------------------------------------------
def library_paper(plant: Any, starts: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """Form a by the library: the ``greedy_certified`` rule, :func:`evaluate_certified` (rho = 0,
    strict test ``rtol = 0``), with ``D``."""
    from etc_gym.baselines import make_rule
    from etc_gym.evaluation.certificate import evaluate_certified

    out = {}
    for name, X in starts.items():
        res = evaluate_certified(make_rule("greedy_certified", plant), X, rho=0.0, reference=False, deviation=True)
        eps = res.episodes
        out[name] = {
            "updates": np.array([e.updates for e in eps], np.int64),
            "unavoidable": np.array([e.breaches_unavoidable for e in eps], np.int64),
            "both": np.array([e.breaches_unavoidable for e in eps], np.int64),
            "forced": np.full(len(eps), -1, np.int64),
            "avoidable": np.array([e.breaches_avoidable for e in eps], np.int64),
            "D": np.array([e.deviation for e in eps], float),
            "failed": np.array([0 if e.failed else -1 for e in eps]),
        }
    return out


# -- summaries ------------------------------------------------------------------------------------------------
def summarise(counts: dict[str, np.ndarray]) -> dict[str, Any]:
    from etc_gym.evaluation.statistics import mean_ci

    def ci(values: np.ndarray) -> list[float]:
        iv = mean_ci(np.asarray(values, float), seed=0)
        return [iv.mean, iv.low, iv.high]

    upd = counts["updates"].astype(float)
    return {
        "unavoidable": ci(counts["unavoidable"]),
        "both_grow": ci(counts["both"]),
        "updates": ci(upd),
        "forced_share": float(counts["unavoidable"].sum() / max(upd.sum(), 1.0)),
        "D": ci(counts["D"]),
        "failures": int(np.sum(counts["failed"] >= 0)),
        "min_V_over_x2": float(np.min(counts["min_V_ratio"])) if "min_V_ratio" in counts else None,
        "per_start_unavoidable": [int(v) for v in counts["unavoidable"]],
        "per_start_updates": [int(v) for v in counts["updates"]],
    }


def fmt_ci(v: list[float], digits: int = 1) -> str:
    if not all(math.isfinite(x) for x in v):
        return "nan"
    if v[1] == v[2]:
        return f"{v[0]:.{digits}f}"
    return f"{v[0]:.{digits}f} [{v[1]:.{digits}f}, {v[2]:.{digits}f}]"


def table(rows: list[dict[str, Any]], target: dict[str, float]) -> str:
    head = (
        "| form | unavoidable / episode: in | out | paper | greedy updates: in | out | paper "
        "| forced share in / out / paper | D in / out | fails | starts at most a tenth of a's (in, out) "
        "| mean at most a tenth? |"
    )
    lines = [head, "|" + "---|" * 13]
    base = rows[0]["sets"]
    for r in rows:
        s = r["sets"]
        meets = all(s[k]["unavoidable"][0] <= target[k] for k in ("in", "out"))
        per_start = [
            sum(u <= 0.1 * u0 for u, u0 in zip(s[k]["per_start_unavoidable"], base[k]["per_start_unavoidable"]))
            for k in ("in", "out")
        ]
        lines.append(
            f"| {r['label']} | {fmt_ci(s['in']['unavoidable'])} | {fmt_ci(s['out']['unavoidable'])} "
            f"| {s['paper']['unavoidable'][0]:.0f} | {fmt_ci(s['in']['updates'])} | {fmt_ci(s['out']['updates'])} "
            f"| {s['paper']['updates'][0]:.0f} | "
            + " / ".join(f"{100 * s[k]['forced_share']:.1f} %" for k in SETS)
            + f" | {s['in']['D'][0]:.3g} / {s['out']['D'][0]:.3g} | {sum(s[k]['failures'] for k in SETS)} "
            f"| {per_start[0]} / {len(s['in']['per_start_unavoidable'])}, {per_start[1]} / {len(s['out']['per_start_unavoidable'])} "
            f"| {'yes' if meets else 'no'} |"
        )
    return "\n".join(lines)


def relative_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| relative form | forced updates / episode: in | out | paper | V grows under both (holds allowed): in | out | paper | D in / out |",
        "|" + "---|" * 8,
    ]
    for r in rows:
        s = r["sets"]
        lines.append(
            f"| {r['label']} | {fmt_ci(s['in']['updates'])} | {fmt_ci(s['out']['updates'])} | {s['paper']['updates'][0]:.0f} "
            f"| {fmt_ci(s['in']['both_grow'])} | {fmt_ci(s['out']['both_grow'])} | {s['paper']['both_grow'][0]:.0f} "
            f"| {s['in']['D'][0]:.3g} / {s['out']['D'][0]:.3g} |"
        )
    return "\n".join(lines)


# -- main -------------------------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--fit", action="store_true", help="fit form b first (about 40 min) and save it to --load's file")
    g.add_argument("--no-fit-form", action="store_true", help="skip form b")
    p.add_argument("--load", default=str(FIT_FILE), help="form b's coefficient file (written by --fit)")
    p.add_argument(
        "--fit-settings",
        default="{}",
        help='with --fit: JSON of mip_certificate_fit.Settings fields, e.g. \'{"starts": "grid", "grid": 9, "edge": 0.995}\'',
    )
    p.add_argument("--steps", type=int, default=None, help="check periods per episode (default: the plant's 25000)")
    p.add_argument("--sets", nargs="+", choices=SETS, default=list(SETS))
    p.add_argument("--out", default=str(RESULTS / "mip_certificate.md"))
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from etc_gym.plants import get_plant

    t_all = time.time()
    timings: dict[str, float] = {}
    plant = get_plant("mip")
    dt, full = float(plant.task.dt), int(round(plant.task.horizon / plant.task.dt))
    steps = args.steps or full
    starts = {k: v for k, v in benchmark_starts(plant).items() if k in args.sets}
    log(f"starts: {', '.join(f'{k} {len(v)}' for k, v in starts.items())}; {steps} checks of {dt} s")
    loop = Loop(plant, dt)
    cert = None
    if args.fit:
        t = time.time()
        log("form b: fitting (mip_certificate_fit.construct) ...")
        cert = fit.construct(plant, fit.Settings(**json.loads(args.fit_settings)), log=lambda m: log("    " + m))
        timings["fit"] = time.time() - t
        atomic_write(Path(args.load), cert.to_json())
        log(f"wrote {args.load} ({timings['fit']:.0f} s)")
    elif not args.no_fit_form:
        if not Path(args.load).exists():
            raise SystemExit(f"{args.load} is missing: run with --fit (about 40 min) or --no-fit-form")
        cert = fit.Certificate.from_json(Path(args.load).read_text())
    a_crit = fit.a_critical(plant)
    lin = linearisation(plant)
    log(f"a_crit = {a_crit:.4g}; closed-loop eigenvalues {np.round(np.sort_complex(lin['eigenvalues']), 4)}")

    forms: list[tuple[str, str, Vfun, bool]] = [
        ("a", "a. paper abs(y) + sqrt(w'Pw) (this simulator)", paper_V(plant), False)
    ]
    if cert is not None:
        forms.append(
            ("b", f"b. fitted polynomial (a = {cert.a:.3g}, {len(cert.exponents)} monomials)", fitted_V(cert), False)
        )
    forms.append(
        (
            "c1",
            f"c1. a y^2 + w'Pw, analysis coordinates, a = a_crit/2 = {a_crit / 2:.3g}",
            analysis_quadratic_V(plant, a_crit / 2),
            False,
        )
    )
    forms.append(("c2", "c2. abs(y_l) + sqrt(s'P_s s), linear coordinates", linear_V(lin, "sqrt"), False))
    for a in (0.1, 1.0, 10.0):
        forms.append((f"c3 a={a:g}", f"c3. {a:g} y_l^2 + s'P_s s", linear_V(lin, "y2", a), False))
    for a in (1.0, 10.0, 100.0):
        forms.append((f"c4 a={a:g}", f"c4. {a:g} y_l^4 + s'P_s s", linear_V(lin, "y4", a), False))
    forms.append(("d paper", "d. relative, paper V", paper_V(plant), True))
    if cert is not None:
        forms.append(("d fitted", "d. relative, fitted V (b)", fitted_V(cert), True))

    rows: list[dict[str, Any]] = []
    t = time.time()
    log("form a by the library (evaluate_certified, greedy_certified, rho = 0, rtol = 0) ...")
    lib = library_paper(plant, starts) if steps == full else None
    timings["a (library)"] = time.time() - t
    if lib is not None:
        rows.append(
            {
                "key": "a lib",
                "label": "a. paper abs(y) + sqrt(w'Pw) (library)",
                "relative": False,
                "sets": {k: summarise(c) for k, c in lib.items()},
            }
        )
        log(
            f"    {timings['a (library)']:.0f} s: "
            + ", ".join(f"{k} unavoidable {rows[-1]['sets'][k]['unavoidable'][0]:.1f}" for k in starts)
        )
    t = time.time()
    all_starts = np.vstack(list(starts.values()))
    bounds = np.cumsum([0] + [len(v) for v in starts.values()])
    log(f"{len(forms)} forms x {len(all_starts)} starts in one batch ...")
    counts = greedy(loop, [(V, rel) for _, _, V, rel in forms], all_starts, steps, label="greedy")
    timings["forms a-d (this simulator)"] = time.time() - t
    for (key, label, _, relative), c in zip(forms, counts):
        sets = {
            name: summarise({q: arr[bounds[i] : bounds[i + 1]] for q, arr in c.items()})
            for i, name in enumerate(starts)
        }
        rows.append({"key": key, "label": label, "relative": relative, "sets": sets})
        log(
            f"  {label}: "
            + "; ".join(
                f"{n} unavoidable {sets[n]['unavoidable'][0]:.1f} updates {sets[n]['updates'][0]:.1f} "
                f"both {sets[n]['both_grow'][0]:.1f} D {sets[n]['D'][0]:.3g} fail {sets[n]['failures']} "
                f"min V/|x|^2 {sets[n]['min_V_over_x2']:.3g}"
                for n in starts
            )
        )
    timings["total"] = time.time() - t_all
    reference = rows[0]["sets"]
    target = {k: 0.1 * reference[k]["unavoidable"][0] for k in starts}
    plain = [r for r in rows if not r["relative"]]
    rel = [r for r in rows if r["relative"]]
    text = [
        "# MIP certificates: unavoidable checks under the greedy certified rule",
        "",
        f"Written by `benchmarks/mip_certificate.py` ({time.strftime('%Y-%m-%d %H:%M')}, {timings['total']:.0f} s). "
        f"Starts: {', '.join(f'{k} {len(v)}' for k, v in starts.items())}; {steps} checks of {dt * 1000:g} ms per episode; "
        "means with 95 % bootstrap intervals over the starts. Target (issue 30): at most a tenth of form a's "
        f"unavoidable checks on both sets ({', '.join(f'{k} {v:.1f}' for k, v in target.items() if k != 'paper')}).",
        "",
        table(plain, target),
        "",
        "Relative certificates (hold allowed where `V_hold <= max(V, V_update)`): unavoidable checks 0 by construction; "
        "greedy's updates are all forced by the certificate.",
        "",
        relative_table(rel),
        "",
        "Times [s]: " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()),
        "",
    ]
    if cert is not None:
        text.append(f"Form b: `{Path(args.load).name}`, fitted in {cert.info.get('seconds', float('nan')):.0f} s.")
        text.append("")
    md = "\n".join(text)
    print(md)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, md)
    results = {"steps": steps, "dt": dt, "timings": timings, "target": target, "rows": rows}
    atomic_write(out.with_suffix(".json"), json.dumps(results, indent=1))
    log(f"wrote {out} and {out.with_suffix('.json').name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
