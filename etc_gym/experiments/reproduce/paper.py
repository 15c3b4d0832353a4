"""The paper's experiments as jobs, and the comparison table: the paper's value beside ours.

Example 1 (figure ``Cumulative_Example1``), Example 2 (``Example_2_sim``) and the MIP
(``Chap5_sim4``, ``Chap5_sim6``); ``docs/paper_notes.md`` explains each difference.

The MIP runs span :data:`MIP_HORIZON` = 50 s, from the paper's start (2, 2, pi/2) and from the
ten starts inside the 3 m circle (``initial_set("paper_circle")``).  The paper's LaTeX source
gives no time axis for ``Chap5_sim4`` / ``Chap5_sim6`` (the figure files are not in it); 50 s is
the span of its MIP figures as the reference reading of the paper states (about 50 s) and the
MIP's task horizon (``get_plant("mip").task.horizon``, 25 000 check periods of 2 ms).  A 50 s run
at sigma = 1e-4 has about 190 000 events; the fast continuous-monitoring solver
(:mod:`etc_gym.evaluation.fast_events`) makes that about 15 s of CPU per start.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from etc_gym.baselines import make_rule
from etc_gym.errors import InvalidInputError
from etc_gym.evaluation.metrics import EpisodeRecord, aggregate_metrics, inter_event_stats
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.experiments.reproduce.jobs import Job
from etc_gym.plants.registry import get_plant

__all__ = [
    "MIP_HORIZON",
    "EX2_ORDERS",
    "Row",
    "Settings",
    "settings",
    "stage1_jobs",
    "stage2_jobs",
    "merge_parts",
    "rows",
    "format_table",
]

MIP_HORIZON = 50.0
"""Horizon of the MIP runs in the full reproduction: the span of the paper's MIP figures (about 50 s)."""

CIRCLE_PARTS = 2
"""The circle starts run as this many jobs (one per worker), merged by :func:`merge_parts`."""

EX2_ORDERS = {"h^a_1": 2, "h^a_2": 4, "h^a_3": 6}
"""The paper's approximations and the series order that gives each (docs/paper_notes.md)."""


def _intervals_between(result: EvaluationResult, start: float, stop: float) -> np.ndarray:
    """Pooled inter-event times of intervals that end in ``(start, stop]``."""
    out = []
    for rec in result.records:
        t = np.asarray(rec.event_times)
        iv = np.diff(t)
        ends = t[1:]
        out.append(iv[(ends > start) & (ends <= stop)])
    return np.concatenate(out) if out else np.zeros(0)


def _trajectory(record: EpisodeRecord) -> dict[str, np.ndarray]:
    """The recorded trajectory of ``record`` (its job must record trajectories)."""
    if record.trajectory is None:
        raise InvalidInputError("comparing states needs recorded trajectories; this episode has none")
    return record.trajectory


def _largest_difference(a: EvaluationResult, b: EvaluationResult) -> float:
    """``max_t |x_a(t) - x_b(t)|`` over the common sampling grid, over all episodes."""
    worst = 0.0
    for ra, rb in zip(a.records, b.records):
        ta, tb = _trajectory(ra), _trajectory(rb)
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
    if x is None or not math.isfinite(x):
        return "-"
    return f"{1e3 * x:.1f} ms" if x >= 1e-3 else f"{1e3 * x:.3f} ms"  # the MIP's sub-ms intervals


def _s(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.4f} s"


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
    mip_circle: Any = "paper_circle"


def _job(key: str, plant: str, rule: str, params: dict[str, Any], initial: Any, horizon: float, **kw: Any) -> Job:
    """A :class:`Job` of the paper's rule ``rule`` (with ``params``) on the paper's plant ``plant``."""
    return Job(key, make_rule(rule, get_plant(plant), **params), initial, horizon, **kw)


def settings(quick: bool) -> Settings:
    if not quick:
        return Settings(25.0, 15.0, 20.0, MIP_HORIZON, "paper", "paper_p1", "paper_p2", False)
    e1 = get_plant("example1").initial_set("paper")[:4].tolist()
    e2 = get_plant("example2")
    p1, p2 = e2.initial_set("paper_p1")[:2].tolist(), e2.initial_set("paper_p2")[:2].tolist()
    circle = get_plant("mip").initial_set("paper_circle")[:2].tolist()
    return Settings(1.5, 1.0, 1.0, 0.1, e1, p1, p2, True, circle)


def stage1_jobs(s: Settings) -> list[Job]:
    mip = get_plant("mip")
    jobs = [
        _job("ex1_event", "example1", "sigma_sf", {}, s.ex1_set, s.ex1_horizon, record_trajectory=True, weight=20),
        _job(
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
                _job(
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
        _job(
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
        _job(
            "mip_event_paper", "mip", "sigma_sf", {}, "paper", s.mip_horizon, record_trajectory=True, weight=mip_weight
        )
    )
    circle = get_plant("mip").initial_set(s.mip_circle) if isinstance(s.mip_circle, str) else np.array(s.mip_circle)
    for i, part in enumerate(np.array_split(circle, CIRCLE_PARTS)):
        jobs.append(
            _job(
                f"mip_event_circle_part{i}",
                "mip",
                "sigma_sf",
                {},
                part.tolist(),
                s.mip_horizon,
                record_trajectory=True,
                reference=False,
                weight=len(part) * mip_weight,
            )
        )
    jobs.append(
        _job(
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
        _job(
            "mip_check", "mip", "sigma_sf", {}, "paper", s.mip_horizon, mode="check_instants", reference=False, weight=5
        )
    )
    return jobs


def merge_parts(r: dict[str, EvaluationResult]) -> None:
    """Replace the runs ``<key>_part<i>`` of ``r`` by one run ``<key>`` (episodes in part order)."""
    groups: dict[str, list[str]] = {}
    for key in r:
        base, sep, index = key.rpartition("_part")
        if sep and index.isdigit():
            groups.setdefault(base, []).append(key)
    for base, keys in groups.items():
        parts = [r.pop(k) for k in sorted(keys, key=lambda k: int(k.rpartition("_part")[2]))]
        records = [rec for p in parts for rec in p.records]
        episodes = [dataclasses.replace(e, index=i) for i, e in enumerate(e for p in parts for e in p.episodes)]
        aggregate = aggregate_metrics(records, episodes)
        aggregate["truncated_by_max_events"] = int(sum(rec.truncated_by_max_events for rec in records))
        settings = dict(parts[0].settings)
        settings["wall_time_s"] = float(sum(p.settings.get("wall_time_s", 0.0) for p in parts))
        r[base] = dataclasses.replace(
            parts[0], episodes=episodes, aggregate=aggregate, records=records, settings=settings
        )


def stage2_jobs(s: Settings, r: dict[str, EvaluationResult]) -> list[Job]:
    """Time-triggered runs at period MIETs (found in stage 1)."""
    ex1_miet = r["ex1_event"].aggregate["inter_event_min"]
    ex2_miet = min(
        r["ex2_event_h^a_1_P1"].aggregate["inter_event_min"], r["ex2_event_h^a_1_P2"].aggregate["inter_event_min"]
    )
    mip_miet = r["mip_event_paper"].aggregate["inter_event_min"]
    p1_sample = get_plant("example2").initial_set("paper")[:1].tolist()
    return [
        _job(
            "ex1_time",
            "example1",
            "time_triggered",
            {"period": ex1_miet},
            s.ex1_set,
            s.ex1_horizon,
            record_trajectory=True,
            weight=10,
        ),
        _job(
            "ex2_time",
            "example2",
            "time_triggered",
            {"period": ex2_miet},
            p1_sample,
            s.ex2_horizon,
            record_trajectory=True,
            weight=5,
        ),
        _job(
            "ex2_event_sample",
            "example2",
            "sigma_sf",
            {"manifold": "approximate", "order": 2},
            p1_sample,
            s.ex2_horizon,
            record_trajectory=True,
            weight=3,
        ),
        _job(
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


def rows(s: Settings, r: dict[str, EvaluationResult]) -> list[Row]:
    """The comparison table from the results of both stages."""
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
        Row(
            f3,
            "V-growth samples / events cut by max_events, sigma = 1e-4",
            "-",
            f"{mp.aggregate['violations']} / {mp.aggregate.get('truncated_by_max_events', 0)}",
        ),
    ]
    mc = r["mip_event_circle"]
    ac = mc.aggregate
    n_circle = len(mc.records)
    updates = [len(rec.event_times) for rec in mc.records]
    both_miet = min(ac["inter_event_min"], mp.aggregate["inter_event_min"])
    rows += [
        Row(
            f3,
            f"updates, {n_circle} starts in the 3 m circle ({s.mip_horizon:g} s): total / per start",
            "-",
            f"{ac['updates']} / {min(updates)}-{max(updates)}",
        ),
        Row(
            f3,
            f"MIETs, {n_circle} circle starts / with the paper's start",
            "2.4 ms (ten starts)",
            f"{_ms(ac['inter_event_min'])} / {_ms(both_miet)}",
        ),
        Row(
            f3,
            f"|x(T)| max over the circle starts at T = {s.mip_horizon:g} s / failures",
            "robot reaches origin",
            f"{ac['final_norm_max']:.3g} / {ac['failures']}",
        ),
        Row(
            f3,
            "V-growth samples / events cut by max_events, circle starts",
            "-",
            f"{ac['violations']} / {ac.get('truncated_by_max_events', 0)}",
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
