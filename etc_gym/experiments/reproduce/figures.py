"""The reproduction's figures (matplotlib, Agg canvas), as the paper draws them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from etc_gym.atomic import atomic_savefig
from etc_gym.baselines import ThresholdRule, make_rule
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.evaluation.metrics import EpisodeRecord
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import get_plant

__all__ = ["plot_all"]


def _subplots(nrows: int = 1, ncols: int = 1, **kwargs: Any) -> tuple[Figure, Any]:
    figsize = kwargs.pop("figsize", (6.4, 4.8))
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def _trajectory(record: EpisodeRecord) -> dict[str, np.ndarray]:
    """The recorded trajectory of ``record`` (its job must record trajectories)."""
    if record.trajectory is None:
        raise InvalidInputError("the figures need recorded trajectories; this episode has none")
    return record.trajectory


def _threshold_rule(name: str, plant: Plant) -> ThresholdRule:
    """The paper's rule ``name`` for ``plant``; it has an error measure and a threshold."""
    rule = make_rule(name, plant)
    if not isinstance(rule, ThresholdRule):
        raise InvalidTypeError(f"rule {name!r} has no error measure and threshold: {type(rule).__name__}")
    return rule


def plot_all(out: Path, r: dict[str, EvaluationResult]) -> list[Path]:
    """Every figure of the reproduction, written to ``out``; returns the paths."""
    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = out / name
        fig.tight_layout()
        atomic_savefig(fig, path, dpi=110)
        paths.append(path)

    def error_and_threshold(
        rule: ThresholdRule,
        trajectory: dict[str, np.ndarray],
        lw: float,
        error_label: str,
        threshold_label: str,
        title: str,
        name: str,
    ) -> None:
        """The rule's error measure and threshold along a recorded trajectory (as the paper's figures)."""
        error = rule.error_measure(trajectory["state"], trajectory["held_state"])
        fig, ax = _subplots(figsize=(6, 4))
        ax.semilogy(trajectory["time"], error + 1e-16, lw=lw, label=error_label)
        ax.semilogy(trajectory["time"], rule.threshold(trajectory["state"]), lw=1, label=threshold_label)
        ax.set(xlabel="t [s]", title=title)
        ax.legend()
        save(fig, name)

    # Example 1 -----------------------------------------------------------------------------
    p1 = get_plant("example1")
    rule1 = _threshold_rule("sigma_sf", p1)
    e1, t1 = r["ex1_event"], r["ex1_time"]
    fig, ax = _subplots(figsize=(5, 4))
    for rec in e1.records[:3]:
        ax.plot(_trajectory(rec)["state"][:, 0], _trajectory(rec)["state"][:, 1], lw=1)
    ys = np.linspace(-0.11, 0.11, 200)
    ax.plot(ys, ys**2, "k--", lw=1, label="center manifold v = y^2")
    ax.set(xlabel="y", ylabel="v", title="Example 1: phase portrait (event-triggered)")
    ax.legend()
    save(fig, "example1_phase_portrait.png")

    rec = e1.records[0]
    tr = _trajectory(rec)
    error_and_threshold(
        rule1,
        tr,
        0.7,
        "|e_v|",
        "sigma (|w| + |y|^4)",
        "Example 1: error and threshold (start k = 0)",
        "example1_error_threshold.png",
    )

    fig, ax = _subplots(figsize=(6, 4))
    for i, rec in enumerate(e1.records[:3]):
        t = np.asarray(rec.event_times)
        ax.plot(t[1:], 1e3 * np.diff(t), ".", ms=2, label=f"start {i}")
    ax.axhline(1e3 * e1.aggregate["inter_event_min"], color="k", lw=0.8, ls=":", label="MIETs")
    ax.set(xlabel="t [s]", ylabel="inter-event time [ms]", title="Example 1: inter-event times")
    ax.legend()
    save(fig, "example1_inter_event_times.png")

    fig, axes = _subplots(2, 1, figsize=(6, 5), sharex=True)
    for j, lab in enumerate(("y", "v")):
        e1_tr, t1_tr = _trajectory(e1.records[0]), _trajectory(t1.records[0])
        axes[j].plot(e1_tr["time"], e1_tr["state"][:, j], label="event-triggered")
        axes[j].plot(
            t1_tr["time"],
            t1_tr["state"][:, j],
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
    fig, ax = _subplots(figsize=(6, 4))
    for j, lab in enumerate(p2.state_labels):
        es_tr, t2_tr = _trajectory(es.records[0]), _trajectory(t2.records[0])
        ax.plot(es_tr["time"], es_tr["state"][:, j], label=f"{lab} (ET)")
        ax.plot(t2_tr["time"], t2_tr["state"][:, j], "--", lw=0.8, label=f"{lab} (TT)")
    ax.set(xlabel="t [s]", title="Example 2: states, event- vs time-triggered")
    ax.legend(ncol=2, fontsize=7)
    save(fig, "example2_states_event_vs_time.png")
    p1set = r["ex2_event_h^a_1_P1"]
    ys = np.linspace(-0.05, 0.05, 200)[:, None]
    h = p2.manifold(ys, 2)
    for j, lab in ((1, "z1"), (2, "z2")):
        fig, ax = _subplots(figsize=(5, 4))
        for rec in p1set.records[:3]:
            ax.plot(_trajectory(rec)["state"][:, 0], _trajectory(rec)["state"][:, j], lw=0.8)
        ax.plot(ys[:, 0], h[:, j - 1], "k--", lw=1, label=f"h^a_1: {lab} = {'y^2' if j == 1 else '-y^2'}")
        ax.set(xlabel="y", ylabel=lab, title=f"Example 2: y-{lab} plane")
        ax.legend()
        save(fig, f"example2_phase_y_{lab}.png")
    fig, ax = _subplots(figsize=(6, 4))
    t = np.asarray(es.records[0].event_times)
    ax.plot(t[1:], 1e3 * np.diff(t), ".", ms=2)
    ax.axhline(1e3 * t2.policy["period"], color="k", lw=0.8, ls=":", label="MIETs")
    ax.set(xlabel="t [s]", ylabel="inter-event time [ms]", title="Example 2: inter-event times, (0.04, 0.01, 0.01)")
    ax.legend()
    save(fig, "example2_inter_event_times.png")

    # MIP -----------------------------------------------------------------------------------
    pm = get_plant("mip")
    rulem = _threshold_rule("sigma_sf", pm)
    mp, mt = r["mip_event_paper"], r["mip_time"]
    tr = _trajectory(mp.records[0])
    tt = _trajectory(mt.records[0])
    fig, ax = _subplots(figsize=(5, 4))
    ax.plot(tr["state"][:, 0], tr["state"][:, 1], label="event-triggered")
    ax.plot(tt["state"][:, 0], tt["state"][:, 1], "--", label="time-triggered (MIETs)")
    ax.set(xlabel="x1 = tanh(lateral)", ylabel="x2 = tanh(longitudinal)", title="MIP: position (robot frame)")
    ax.legend()
    save(fig, "mip_position.png")
    error_and_threshold(
        rulem,
        tr,
        0.5,
        "|e_p2| (sampled)",
        "1e-4 (|p2 - h^a(p1)| + |p1|^4)",
        "MIP: error and threshold",
        "mip_error_threshold.png",
    )
    fig, ax = _subplots(figsize=(6, 4))
    ax.plot(tr["time"], tr["state"][:, 2], label="pitch alpha")
    ax.plot(tr["time"], tr["state"][:, 3], label="pitch rate")
    ax.set(xlabel="t [s]", title="MIP: pitch and pitch rate")
    ax.legend()
    save(fig, "mip_pitch.png")
    fig, ax = _subplots(figsize=(6, 4))
    t = np.asarray(mp.records[0].event_times)
    ax.semilogy(t[1:], 1e3 * np.diff(t), ".", ms=1)
    ax.set(xlabel="t [s]", ylabel="inter-event time [ms]", title="MIP: inter-event times (sigma = 1e-4)")
    save(fig, "mip_inter_event_times.png")
    fig, axes = _subplots(1, 3, figsize=(12, 3.6))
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

    # MIP from the paper's start and the starts in the 3 m circle: reaching the manifold ------
    fig, axes = _subplots(1, 3, figsize=(14, 4))
    starts = [mp.records[0], *r["mip_event_circle"].records]  # the paper's start first
    for i, rec in enumerate(starts):
        tr_i = _trajectory(rec)
        _, w = pm.to_yw(tr_i["state"], rulem.order)
        style: dict[str, Any] = {"lw": 1.6, "color": "k", "label": "paper start"} if i == 0 else {"lw": 0.7}
        axes[0].plot(tr_i["state"][:, 0], tr_i["state"][:, 1], **style)
        axes[1].plot(tr_i["time"], tr_i["state"][:, 0], **style)
        axes[2].semilogy(tr_i["time"], np.maximum(np.linalg.norm(w, axis=-1), 1e-16), **style)
    axes[0].set(xlabel="x1 = tanh(lateral)", ylabel="x2 = tanh(longitudinal)", title="position (robot frame)")
    axes[1].set(xlabel="t [s]", ylabel="x1", title="x1")
    axes[2].set(xlabel="t [s]", ylabel="|w^a| = |p2 - h^a(p1)|", title="distance to the manifold")
    axes[0].legend()
    fig.suptitle(f"MIP, sigma = 1e-4: the paper's start and {len(starts) - 1} starts in the 3 m circle")
    save(fig, "mip_circle_manifold.png")
    return paths
