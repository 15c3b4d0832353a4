"""Re-run every experiment of the paper and print, figure by figure, the paper's value beside ours.

    python -m etc_gym.reproduce                 # full run (a few minutes on 2 cores)
    python -m etc_gym.reproduce --quick         # seconds: short horizons, fewer starts (for tests)
    python -m etc_gym.reproduce --out results/paper --workers 2

Experiments (continuous monitoring, :mod:`etc_gym.exact_events`, as the paper simulates):

* **Example 1** (figure ``Cumulative_Example1``): ``sigma_sf`` with the exact manifold,
  ``sigma = 1/16``, the ten starts ``0.1 (cos, sin)(2 pi k / 10)``, 25 s; inter-event statistics
  before and after 15 s; time-triggered control at period MIETs (updates, largest state
  difference); the same rule at check instants of the plant's ``dt`` for comparison.
* **Example 2** (figure ``Example_2_sim``): ``sigma = 0.03`` with ``h^a_1``, ``h^a_2``, ``h^a_3``
  (series orders 2, 4, 6) on the sets P1 and P2 (ten starts each around the paper's samples
  ``(0.04, 0.01, 0.01)`` and ``(0.4, 0.1, 0.1)``), 20 s; time-triggered at MIETs.
* **MIP** (figures ``Chap5_sim4``, ``Chap5_sim6``): from ``(x, y, theta) = (2, 2, pi/2)``
  upright, with the paper's ``sigma = 1e-4`` and with the computed bound; time-triggered at
  MIETs.  The horizon is shorter than the paper's (``MIP_HORIZON``): the rule fires every few
  tenths of a millisecond, and continuous monitoring costs about 2 ms of CPU per event.

Writes to ``--out`` (default ``reproduction/``): ``reproduction.json`` (every number, with the
settings), ``reproduction.csv`` (the comparison table), ``runs/*.json`` (per-run metrics) and the
figures as PNG.  ``docs/paper_notes.md`` explains each difference from the paper.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from etc_gym.atomic import atomic_savefig, atomic_write_text
from etc_gym.evaluation import EvaluationResult, evaluate, inter_event_stats

__all__ = ["Job", "run_job", "reproduce", "main", "MIP_HORIZON"]

MIP_HORIZON = 10.0
"""Horizon of the MIP runs in the full reproduction (the paper's figures span about 50 s)."""

EX2_ORDERS = {"h^a_1": 2, "h^a_2": 4, "h^a_3": 6}
"""The paper's approximations and the series order that gives each (docs/paper_notes.md)."""


@dataclass(frozen=True)
class Job:
    """One evaluation, described by names only (so it can be sent to a worker process).

    :param key: unique name of the run.
    :param plant: plant name.
    :param rule: rule name (:data:`baselines.RULES`).
    :param params: rule parameters.
    :param initial: initial-set name or an explicit list of states.
    :param horizon: episode length.
    :param mode: ``"continuous"`` (exact events) or ``"check_instants"`` (environment).
    :param dt: check period (``check_instants``) or sampling grid (``continuous``); plant's if None.
    :param record_trajectory: keep states for plots.
    :param reference: compute the cost ratio against always-update / continuous control.
    :param weight: rough cost, for the progress bar.
    """

    key: str
    plant: str
    rule: str
    params: dict[str, Any] = field(default_factory=dict)
    initial: Any = "paper"
    horizon: float = 1.0
    mode: str = "continuous"
    dt: float | None = None
    record_trajectory: bool = False
    reference: bool = True
    weight: float = 1.0


def run_job(job: Job) -> EvaluationResult:
    """Run one :class:`Job` (in this process)."""
    from baselines import make_rule
    from etc_gym.exact_events import evaluate_exact
    from etc_gym.plants import get_plant

    start = time.perf_counter()
    with warnings.catch_warnings():
        # overflow in rejected solver trial steps, the MIP's Taylor-series notice
        warnings.filterwarnings("ignore", category=RuntimeWarning)
        warnings.filterwarnings("ignore", message=".*not polynomial.*")
        result = _run_job(job, get_plant(job.plant), make_rule, evaluate_exact)
    result.settings["wall_time_s"] = time.perf_counter() - start
    return result


def _run_job(job: Job, plant: Any, make_rule: Any, evaluate_exact: Any) -> EvaluationResult:
    rule = make_rule(job.rule, plant, **job.params)
    initial = job.initial if isinstance(job.initial, str) else np.array(job.initial, dtype=float)
    if job.mode == "continuous":
        return evaluate_exact(
            rule,
            plant,
            initial,
            horizon=job.horizon,
            sample_period=job.dt,
            reference=job.reference,
            record_trajectory=job.record_trajectory,
            max_events=2_000_000,
        )
    if job.mode == "check_instants":
        return evaluate(
            rule,
            plant,
            initial,
            horizon=job.horizon,
            dt=job.dt,
            reference=job.reference,
            record_trajectory=job.record_trajectory,
        )
    raise ValueError(f"unknown mode {job.mode!r}")


def _run_all(jobs: list[Job], workers: int, desc: str) -> dict[str, EvaluationResult]:
    results: dict[str, EvaluationResult] = {}
    total = sum(j.weight for j in jobs)
    with tqdm(total=total, desc=desc, unit="run-s", bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} [{elapsed}]") as bar:
        if workers <= 1:
            for job in jobs:
                results[job.key] = run_job(job)
                bar.update(job.weight)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(run_job, job): job for job in sorted(jobs, key=lambda j: -j.weight)}
                for fut in as_completed(futures):
                    job = futures[fut]
                    results[job.key] = fut.result()
                    bar.update(job.weight)
    return results


# ---------------------------------------------------------------------------------------------
# Helpers on results
# ---------------------------------------------------------------------------------------------
def _intervals_between(result: EvaluationResult, start: float, stop: float) -> np.ndarray:
    """Pooled inter-event times of intervals that end in ``(start, stop]``."""
    out = []
    for rec in result.records:
        t = np.asarray(rec.event_times)
        iv = np.diff(t)
        ends = t[1:]
        out.append(iv[(ends > start) & (ends <= stop)])
    return np.concatenate(out) if out else np.zeros(0)


def _largest_difference(a: EvaluationResult, b: EvaluationResult) -> float:
    """``max_t |x_a(t) - x_b(t)|`` over the common sampling grid, over all episodes."""
    worst = 0.0
    for ra, rb in zip(a.records, b.records):
        ta, tb = ra.trajectory, rb.trajectory
        m = min(len(ta["time"]), len(tb["time"]))
        worst = max(worst, float(np.max(np.linalg.norm(ta["state"][:m] - tb["state"][:m], axis=-1))))
    return worst


@dataclass
class Row:
    """One line of the comparison table."""

    figure: str
    quantity: str
    paper: str
    ours: str
    note: str = ""


def _ms(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{1e3 * x:.1f} ms"


def _s(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.4f} s"


# ---------------------------------------------------------------------------------------------
# The experiments
# ---------------------------------------------------------------------------------------------
@dataclass
class Settings:
    """Horizons and sets of one reproduction (full or quick)."""

    ex1_horizon: float
    ex1_split: float
    ex2_horizon: float
    mip_horizon: float
    ex1_set: Any
    ex2_p1: Any
    ex2_p2: Any
    quick: bool


def _settings(quick: bool) -> Settings:
    from etc_gym.plants import get_plant

    if not quick:
        return Settings(25.0, 15.0, 20.0, MIP_HORIZON, "paper", "paper_p1", "paper_p2", False)
    e1 = get_plant("example1").spec.initial_sets["paper"][:4].tolist()
    e2 = get_plant("example2").spec.initial_sets
    return Settings(1.5, 1.0, 1.0, 0.1, e1, e2["paper_p1"][:2].tolist(), e2["paper_p2"][:2].tolist(), True)


def _stage1_jobs(s: Settings) -> list[Job]:
    from etc_gym.plants import get_plant

    mip = get_plant("mip")
    jobs = [
        Job("ex1_event", "example1", "sigma_sf", {}, s.ex1_set, s.ex1_horizon, record_trajectory=True, weight=20),
        Job(
            "ex1_check",
            "example1",
            "sigma_sf",
            {},
            s.ex1_set,
            s.ex1_horizon,
            mode="check_instants",
            reference=False,
            weight=8,
        ),
    ]
    for label, order in EX2_ORDERS.items():
        for set_name, initial in (("P1", s.ex2_p1), ("P2", s.ex2_p2)):
            jobs.append(
                Job(
                    f"ex2_event_{label}_{set_name}",
                    "example2",
                    "sigma_sf",
                    {"manifold": "approximate", "order": order},
                    initial,
                    s.ex2_horizon,
                    record_trajectory=(order == 2),
                    weight=25,
                )
            )
    jobs.append(
        Job(
            "ex2_check",
            "example2",
            "sigma_sf",
            {"manifold": "approximate", "order": 2},
            s.ex2_p1,
            s.ex2_horizon,
            mode="check_instants",
            reference=False,
            weight=10,
        )
    )
    mip_weight = 4.0 * s.mip_horizon
    jobs.append(
        Job("mip_event_paper", "mip", "sigma_sf", {}, "paper", s.mip_horizon, record_trajectory=True, weight=mip_weight)
    )
    jobs.append(
        Job(
            "mip_event_bound",
            "mip",
            "sigma_sf",
            {"sigma": float(mip.sigma_bound_sigma_sf)},
            "paper",
            s.mip_horizon,
            record_trajectory=True,
            weight=mip_weight,
        )
    )
    jobs.append(
        Job(
            "mip_check", "mip", "sigma_sf", {}, "paper", s.mip_horizon, mode="check_instants", reference=False, weight=5
        )
    )
    return jobs


def _stage2_jobs(s: Settings, r: dict[str, EvaluationResult]) -> list[Job]:
    """Time-triggered runs at period MIETs (found in stage 1)."""
    from etc_gym.plants import get_plant

    ex1_miet = r["ex1_event"].aggregate["inter_event_min"]
    ex2_miet = min(
        r["ex2_event_h^a_1_P1"].aggregate["inter_event_min"], r["ex2_event_h^a_1_P2"].aggregate["inter_event_min"]
    )
    mip_miet = r["mip_event_paper"].aggregate["inter_event_min"]
    p1_sample = get_plant("example2").spec.initial_sets["paper"][:1].tolist()
    return [
        Job(
            "ex1_time",
            "example1",
            "time_triggered",
            {"period": ex1_miet},
            s.ex1_set,
            s.ex1_horizon,
            record_trajectory=True,
            weight=10,
        ),
        Job(
            "ex2_time",
            "example2",
            "time_triggered",
            {"period": ex2_miet},
            p1_sample,
            s.ex2_horizon,
            record_trajectory=True,
            weight=5,
        ),
        Job(
            "ex2_event_sample",
            "example2",
            "sigma_sf",
            {"manifold": "approximate", "order": 2},
            p1_sample,
            s.ex2_horizon,
            record_trajectory=True,
            weight=3,
        ),
        Job(
            "mip_time",
            "mip",
            "time_triggered",
            {"period": mip_miet},
            "paper",
            s.mip_horizon,
            record_trajectory=True,
            weight=2.5 * s.mip_horizon,
        ),
    ]


def _rows(s: Settings, r: dict[str, EvaluationResult]) -> list[Row]:
    from etc_gym.plants import get_plant

    rows: list[Row] = []
    f1 = "Fig. Cumulative_Example1 (Example 1)"
    e1 = r["ex1_event"]
    before = inter_event_stats(_intervals_between(e1, 0.0, s.ex1_split))
    after = inter_event_stats(_intervals_between(e1, s.ex1_split, s.ex1_horizon))
    a1 = e1.aggregate
    rows += [
        Row(f1, "MIETs (min inter-event time, 10 starts)", "30.3 ms", _ms(a1["inter_event_min"])),
        Row(f1, f"mean inter-event time before {s.ex1_split:g} s", "40.8 ms", _ms(before["mean"])),
        Row(f1, f"mean inter-event time {s.ex1_split:g}-{s.ex1_horizon:g} s", "33 ms", _ms(after["mean"])),
        Row(
            f1,
            "mean inter-event time (all)",
            "36.3 ms",
            _ms(a1["inter_event_mean"]),
            "paper's three means are not mutually consistent",
        ),
        Row(
            f1,
            "failures / V-growth samples",
            "none (Prop. second_new_proposition)",
            f"{a1['failures']} / {a1['violations']}",
        ),
        Row(
            f1,
            f"at check instants dt = {r['ex1_check'].dt * 1e3:g} ms: MIETs / mean",
            "-",
            f"{_ms(r['ex1_check'].aggregate['inter_event_min'])} / {_ms(r['ex1_check'].aggregate['inter_event_mean'])}",
            "minimum is a whole number of check periods",
        ),
    ]
    t1 = r["ex1_time"]
    rows += [
        Row(
            f1,
            "updates: event- vs time-triggered (period MIETs)",
            "ET much fewer",
            f"{a1['updates']} vs {t1.aggregate['updates']}",
        ),
        Row(f1, "largest state difference ET vs TT", "close match", f"{_largest_difference(e1, t1):.3g}"),
        Row(f1, "cost ratio J_ET / J_continuous (mean)", "-", f"{a1['cost_ratio_mean']:.4f}"),
    ]
    f2 = "Fig. Example_2_sim (Example 2)"
    p1 = r["ex2_event_h^a_1_P1"].aggregate
    rows += [
        Row(
            f2,
            "MIETs, h^a_1, ten starts (P1)",
            "11.9 ms",
            _ms(p1["inter_event_min"]),
            "does not follow from the stated model",
        ),
        Row(
            f2,
            "mean inter-event time, h^a_1 (P1)",
            "541.3 ms",
            _ms(p1["inter_event_mean"]),
            "does not follow from the stated model",
        ),
    ]
    paper_p2 = {"h^a_1": "0.2021 s", "h^a_2": "0.2018 s", "h^a_3": "0.2014 s"}
    for label in EX2_ORDERS:
        rows.append(
            Row(
                f2,
                f"mean inter-event time, {label}, P2",
                paper_p2[label],
                _s(r[f"ex2_event_{label}_P2"].aggregate["inter_event_mean"]),
            )
        )
    for label in EX2_ORDERS:
        rows.append(
            Row(
                f2,
                f"mean inter-event time, {label}, P1",
                "no change with order",
                _s(r[f"ex2_event_{label}_P1"].aggregate["inter_event_mean"]),
            )
        )
    c2 = r["ex2_check"]
    rows.append(
        Row(
            f2,
            f"at check instants dt = {c2.dt * 1e3:g} ms (P1): MIETs / mean",
            "-",
            f"{_ms(c2.aggregate['inter_event_min'])} / {_ms(c2.aggregate['inter_event_mean'])}",
        )
    )
    es, t2 = r["ex2_event_sample"], r["ex2_time"]
    rows += [
        Row(
            f2,
            "updates from (0.04, 0.01, 0.01): ET vs TT at MIETs",
            "every 541.3 ms vs every 11.9 ms",
            f"{es.aggregate['updates']} vs {t2.aggregate['updates']} (TT period {_ms(t2.policy['period'])})",
        ),
        Row(f2, "largest state difference ET vs TT", "close match", f"{_largest_difference(es, t2):.3g}"),
    ]
    f3 = "Figs. Chap5_sim4/sim6 (MIP)"
    mp, mb, mt = r["mip_event_paper"], r["mip_event_bound"], r["mip_time"]
    bound = get_plant("mip").sigma_bound_sigma_sf
    rows += [
        Row(
            f3,
            "sigma bound (Q = I5, s_f = 0.5)",
            "sigma <= 1e-4",
            f"{bound:.4e}",
            "s_f not stated; s_f = 0.6 gives 1.0e-4",
        ),
        Row(f3, f"MIETs, sigma = 1e-4 ({s.mip_horizon:g} s)", "2.4 ms", _ms(mp.aggregate["inter_event_min"])),
        Row(
            f3,
            "median / mean inter-event time, sigma = 1e-4",
            "-",
            f"{_ms(mp.aggregate['inter_event_median'])} / {_ms(mp.aggregate['inter_event_mean'])}",
        ),
        Row(f3, f"MIETs, sigma = bound {bound:.3g}", "-", _ms(mb.aggregate["inter_event_min"])),
        Row(
            f3,
            f"at check instants dt = {r['mip_check'].dt * 1e3:g} ms: MIETs / median",
            "-",
            f"{_ms(r['mip_check'].aggregate['inter_event_min'])} / {_ms(r['mip_check'].aggregate['inter_event_median'])}",
            "rule due at (almost) every check",
        ),
        Row(f3, "updates: ET vs TT at MIETs", "ET fewer", f"{mp.aggregate['updates']} vs {mt.aggregate['updates']}"),
        Row(f3, "largest state difference ET vs TT", "close match", f"{_largest_difference(mp, mt):.3g}"),
        Row(
            f3,
            f"|x(T)| at T = {s.mip_horizon:g} s / failures",
            "robot reaches origin",
            f"{mp.aggregate['final_norm_max']:.3g} / {mp.aggregate['failures']}",
        ),
    ]
    return rows


def format_table(rows: list[Row]) -> str:
    """The comparison table as aligned text, grouped by figure."""
    widths = [max(len(getattr(row, f)) for row in rows) for f in ("quantity", "paper", "ours")]
    lines = []
    current = None
    for row in rows:
        if row.figure != current:
            current = row.figure
            lines.append("")
            lines.append(current)
            lines.append(
                f"  {'quantity'.ljust(widths[0])}  {'paper'.ljust(widths[1])}  {'ours'.ljust(widths[2])}  note"
            )
        lines.append(
            f"  {row.quantity.ljust(widths[0])}  {row.paper.ljust(widths[1])}  {row.ours.ljust(widths[2])}  {row.note}"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
def _plots(out: Path, r: dict[str, EvaluationResult]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from baselines import make_rule
    from etc_gym.plants import get_plant

    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = out / name
        fig.tight_layout()
        atomic_savefig(fig, path, dpi=110)
        plt.close(fig)
        paths.append(path)

    def error_and_threshold(
        rule: Any, trajectory: dict, lw: float, error_label: str, threshold_label: str, title: str, name: str
    ) -> None:
        """The rule's error measure and threshold along a recorded trajectory (as the paper's figures)."""
        error = rule.error_measure(trajectory["state"], trajectory["held_state"])
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.semilogy(trajectory["time"], error + 1e-16, lw=lw, label=error_label)
        ax.semilogy(trajectory["time"], rule.threshold(trajectory["state"]), lw=1, label=threshold_label)
        ax.set(xlabel="t [s]", title=title)
        ax.legend()
        save(fig, name)

    # Example 1 -----------------------------------------------------------------------------
    p1 = get_plant("example1")
    rule1 = make_rule("sigma_sf", p1)
    e1, t1 = r["ex1_event"], r["ex1_time"]
    fig, ax = plt.subplots(figsize=(5, 4))
    for rec in e1.records[:3]:
        ax.plot(rec.trajectory["state"][:, 0], rec.trajectory["state"][:, 1], lw=1)
    ys = np.linspace(-0.11, 0.11, 200)
    ax.plot(ys, ys**2, "k--", lw=1, label="center manifold v = y^2")
    ax.set(xlabel="y", ylabel="v", title="Example 1: phase portrait (event-triggered)")
    ax.legend()
    save(fig, "example1_phase_portrait.png")

    rec = e1.records[0]
    tr = rec.trajectory
    error_and_threshold(
        rule1, tr, 0.7, "|e_v|", "sigma (|w| + |y|^4)", "Example 1: error and threshold (start k = 0)",
        "example1_error_threshold.png",
    )

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, rec in enumerate(e1.records[:3]):
        t = np.asarray(rec.event_times)
        ax.plot(t[1:], 1e3 * np.diff(t), ".", ms=2, label=f"start {i}")
    ax.axhline(1e3 * e1.aggregate["inter_event_min"], color="k", lw=0.8, ls=":", label="MIETs")
    ax.set(xlabel="t [s]", ylabel="inter-event time [ms]", title="Example 1: inter-event times")
    ax.legend()
    save(fig, "example1_inter_event_times.png")

    fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    for j, lab in enumerate(("y", "v")):
        axes[j].plot(e1.records[0].trajectory["time"], e1.records[0].trajectory["state"][:, j], label="event-triggered")
        axes[j].plot(
            t1.records[0].trajectory["time"],
            t1.records[0].trajectory["state"][:, j],
            "--",
            label="time-triggered (MIETs)",
        )
        axes[j].set(ylabel=lab)
    axes[0].legend()
    axes[1].set(xlabel="t [s]")
    axes[0].set(title="Example 1: event- vs time-triggered")
    save(fig, "example1_event_vs_time.png")

    # Example 2 -----------------------------------------------------------------------------
    p2 = get_plant("example2")
    es, t2 = r["ex2_event_sample"], r["ex2_time"]
    fig, ax = plt.subplots(figsize=(6, 4))
    for j, lab in enumerate(p2.state_labels):
        ax.plot(es.records[0].trajectory["time"], es.records[0].trajectory["state"][:, j], label=f"{lab} (ET)")
        ax.plot(
            t2.records[0].trajectory["time"], t2.records[0].trajectory["state"][:, j], "--", lw=0.8, label=f"{lab} (TT)"
        )
    ax.set(xlabel="t [s]", title="Example 2: states, event- vs time-triggered")
    ax.legend(ncol=2, fontsize=7)
    save(fig, "example2_states_event_vs_time.png")
    p1set = r["ex2_event_h^a_1_P1"]
    ys = np.linspace(-0.05, 0.05, 200)[:, None]
    h = p2.manifold(ys, 2)
    for j, lab in ((1, "z1"), (2, "z2")):
        fig, ax = plt.subplots(figsize=(5, 4))
        for rec in p1set.records[:3]:
            ax.plot(rec.trajectory["state"][:, 0], rec.trajectory["state"][:, j], lw=0.8)
        ax.plot(ys[:, 0], h[:, j - 1], "k--", lw=1, label=f"h^a_1: {lab} = {'y^2' if j == 1 else '-y^2'}")
        ax.set(xlabel="y", ylabel=lab, title=f"Example 2: y-{lab} plane")
        ax.legend()
        save(fig, f"example2_phase_y_{lab}.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    t = np.asarray(es.records[0].event_times)
    ax.plot(t[1:], 1e3 * np.diff(t), ".", ms=2)
    ax.axhline(1e3 * t2.policy["period"], color="k", lw=0.8, ls=":", label="MIETs")
    ax.set(xlabel="t [s]", ylabel="inter-event time [ms]", title="Example 2: inter-event times, (0.04, 0.01, 0.01)")
    ax.legend()
    save(fig, "example2_inter_event_times.png")

    # MIP -----------------------------------------------------------------------------------
    pm = get_plant("mip")
    rulem = make_rule("sigma_sf", pm)
    mp, mt = r["mip_event_paper"], r["mip_time"]
    tr = mp.records[0].trajectory
    tt = mt.records[0].trajectory
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(tr["state"][:, 0], tr["state"][:, 1], label="event-triggered")
    ax.plot(tt["state"][:, 0], tt["state"][:, 1], "--", label="time-triggered (MIETs)")
    ax.set(xlabel="x1 = tanh(lateral)", ylabel="x2 = tanh(longitudinal)", title="MIP: position (robot frame)")
    ax.legend()
    save(fig, "mip_position.png")
    error_and_threshold(
        rulem, tr, 0.5, "|e_p2| (sampled)", "1e-4 (|p2 - h^a(p1)| + |p1|^4)", "MIP: error and threshold",
        "mip_error_threshold.png",
    )
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(tr["time"], tr["state"][:, 2], label="pitch alpha")
    ax.plot(tr["time"], tr["state"][:, 3], label="pitch rate")
    ax.set(xlabel="t [s]", title="MIP: pitch and pitch rate")
    ax.legend()
    save(fig, "mip_pitch.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    t = np.asarray(mp.records[0].event_times)
    ax.semilogy(t[1:], 1e3 * np.diff(t), ".", ms=1)
    ax.set(xlabel="t [s]", ylabel="inter-event time [ms]", title="MIP: inter-event times (sigma = 1e-4)")
    save(fig, "mip_inter_event_times.png")
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    c2 = float(-pm.analysis.E[-1, 0])
    for ax, (label, col) in zip(
        axes,
        (
            ("x2", tr["state"][:, 1]),
            ("x5", tr["state"][:, 4]),
            ("p2(5) = x6 + c x1", tr["state"][:, 5] + c2 * tr["state"][:, 0]),
        ),
    ):
        ax.plot(tr["state"][:, 0], col, lw=0.8)
        ax.set(xlabel="x1", ylabel=label)
    ys = np.linspace(tr["state"][:, 0].min(), tr["state"][:, 0].max(), 200)[:, None]
    h = pm.manifold(ys, 3)
    axes[0].plot(ys[:, 0], h[:, 0], "k--", lw=0.8, label="h^a")
    axes[1].plot(ys[:, 0], h[:, 3], "k--", lw=0.8)
    axes[2].plot(ys[:, 0], h[:, 4], "k--", lw=0.8)
    axes[0].legend()
    fig.suptitle("MIP: trajectories and the manifold approximation")
    save(fig, "mip_center_manifold_planes.png")
    return paths


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------
def reproduce(
    out: str | os.PathLike = "reproduction", quick: bool = False, workers: int = 2, plots: bool = True
) -> dict[str, Any]:
    """Run every experiment; write the table, numbers and figures to ``out``; return the summary.

    :param out: output directory.
    :param quick: short horizons and fewer starts (seconds instead of minutes).
    :param workers: worker processes (1 runs in this process).
    :param plots: write the PNG figures.
    """
    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = _settings(quick)
    results = _run_all(_stage1_jobs(s), workers, "event-triggered runs")
    results.update(_run_all(_stage2_jobs(s, results), workers, "time-triggered runs"))
    rows = _rows(s, results)
    figures = [str(p.name) for p in _plots(out, results)] if plots else []
    elapsed = time.perf_counter() - start
    summary = {
        "command": "python -m etc_gym.reproduce" + (" --quick" if quick else ""),
        "quick": quick,
        "wall_time_s": elapsed,
        "settings": {k: v for k, v in vars(s).items()},
        "rows": [vars(row) for row in rows],
        "runs": {key: res.to_dict(include_events=False) for key, res in results.items()},
        "figures": figures,
    }
    atomic_write_text(out / "reproduction.json", json.dumps(summary, indent=1, default=str))
    import csv
    import io

    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["figure", "quantity", "paper", "ours", "note"])
    for row in rows:
        writer.writerow([row.figure, row.quantity, row.paper, row.ours, row.note])
    atomic_write_text(out / "reproduction.csv", buf.getvalue())
    for key, res in results.items():
        res.to_json(out / "runs" / f"{key.replace('^', '')}.json")
    summary["table"] = format_table(rows)
    return summary


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m etc_gym.reproduce [--out DIR] [--quick] [--workers N] [--no-plots]``."""
    parser = argparse.ArgumentParser(prog="python -m etc_gym.reproduce", description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="reproduction", help="output directory (default: reproduction/)")
    parser.add_argument("--quick", action="store_true", help="short horizons, fewer starts (seconds)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error("--workers must be at least 1")
    summary = reproduce(args.out, quick=args.quick, workers=args.workers, plots=not args.no_plots)
    print(summary["table"])
    print(
        f"\nwrote {args.out}/reproduction.json, reproduction.csv, runs/, {len(summary['figures'])} figures "
        f"in {summary['wall_time_s']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
