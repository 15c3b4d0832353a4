"""The merged table (mean and std over seeds), its CSV/JSON files and the Pareto plots."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from etc_gym.atomic import atomic_savefig, atomic_write_text
from etc_gym.experiments.plots import log_ticks
from etc_gym.experiments.sweep.grid import KINDS, Trial
from etc_gym.experiments.sweep.trials import METRICS, json_safe

__all__ = ["KEY_COLUMNS", "TABLE_METRICS", "merge_records", "format_table", "write_table", "plot_pareto"]


KEY_COLUMNS = (
    "kind",
    "plant",
    "policy",
    "sigma",
    "rho",
    "update_cost",
    "shield_rho",
    "timesteps",
    "eval_states",
    "horizon",
)


def merge_records(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per trial without its seed: counts, and mean and std over seeds of each metric.

    Rows are sorted by plant, kind, policy, sigma and update cost. A row has the
    :data:`KEY_COLUMNS`, ``trials``, ``ok``, ``failed``, ``seeds`` (of the ``ok`` trials) and,
    for every metric ``m`` of :data:`METRICS`, ``m_mean`` and ``m_std`` over the ``ok`` trials
    (sample standard deviation, ``ddof=1``; NaN with fewer than two, the mean NaN with none or
    where no trial has the metric).
    """
    import numpy as np

    groups: dict[str, list[dict[str, Any]]] = {}
    for record in records:
        groups.setdefault(Trial.from_dict(record["trial"]).group, []).append(record)
    rows = []
    for members in groups.values():
        ok = [r for r in members if r["status"] == "ok"]
        first = Trial.from_dict(members[0]["trial"])
        row: dict[str, Any] = {
            name: (first.policy if name == "policy" else getattr(first, name)) for name in KEY_COLUMNS
        }
        row.update(
            trials=len(members),
            ok=len(ok),
            failed=len(members) - len(ok),
            seeds=" ".join(str(r["trial"]["seed"]) for r in ok if r["trial"]["seed"] is not None),
        )
        for name in METRICS:
            values = np.array([r["metrics"][name] for r in ok], dtype=float)  # null -> NaN
            defined = values.size and not np.isnan(values).all()  # a metric no trial has (robustness of a sigma rule)
            row[f"{name}_mean"] = float(values.mean()) if defined else math.nan
            row[f"{name}_std"] = float(values.std(ddof=1)) if values.size > 1 else math.nan
        rows.append(row)

    def order(row: dict[str, Any]) -> tuple:
        return (
            row["plant"],
            KINDS.index(row["kind"]),
            row["policy"],
            row["sigma"] if row["sigma"] is not None else -1.0,
            row["rho"] if row["rho"] is not None else -1.0,
            row["update_cost"] if row["update_cost"] is not None else -1.0,
            row["shield_rho"] if row["shield_rho"] is not None else -1.0,
        )

    return sorted(rows, key=order)


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


TABLE_METRICS = (
    "updates_mean",
    "inter_event_mean",
    "inter_event_min",
    "violation_rate",
    "failures",
    "cost_ratio_mean",
    "deviation_mean",
    "breaches_avoidable",
    "breaches_at_updates",
    "perturbed_updates_mean",
    "perturbed_breaches_avoidable",
    "finer_breaches_avoidable",
)


def format_table(rows: Sequence[dict[str, Any]], metrics: Sequence[str] = TABLE_METRICS) -> str:
    """The merged table as aligned text; each metric as ``mean ± std`` (std over seeds)."""
    header = ["plant", "policy", "sigma", "rho", "cost/update", "seeds ok", "failed", *metrics]
    lines = []
    for row in rows:
        cells = [
            row["plant"],
            row["policy"],
            _cell(row["sigma"]),
            _cell(row["rho"] if row["rho"] is not None else row["shield_rho"]),
            _cell(row["update_cost"]),
            f"{row['ok']}/{row['trials']}",
            str(row["failed"]),
        ]
        for name in metrics:
            mean, std = row[f"{name}_mean"], row[f"{name}_std"]
            cells.append(_cell(mean) if row["ok"] < 2 else f"{_cell(mean)} ± {_cell(std)}")
        lines.append(cells)
    widths = [max(len(h), *(len(c[i]) for c in lines)) if lines else len(h) for i, h in enumerate(header)]
    text = ["  ".join(h.ljust(w) for h, w in zip(header, widths))]
    text.append("  ".join("-" * w for w in widths))
    text += ["  ".join(c.ljust(w) for c, w in zip(cells, widths)) for cells in lines]
    return "\n".join(text)


def write_table(rows: Sequence[dict[str, Any]], out_dir: Path | str, stem: str = "merged") -> tuple[Path, Path]:
    """Write the merged table as ``<stem>.csv`` and ``<stem>.json`` (atomically); returns both paths."""
    out_dir = Path(out_dir)
    columns = list(rows[0]) if rows else list(KEY_COLUMNS)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    csv_path, json_path = out_dir / f"{stem}.csv", out_dir / f"{stem}.json"
    atomic_write_text(csv_path, buffer.getvalue())
    atomic_write_text(json_path, json.dumps(json_safe(list(rows)), indent=2, allow_nan=False) + "\n")
    return csv_path, json_path


def _zero_if_nan(value: float) -> float:
    return 0.0 if math.isnan(value) else value


_AXIS_LABELS = {
    "updates_mean": "control updates per episode",
    "updates_per_second": "control updates per second",
    "cost_ratio_mean": "cost ratio J / J(always update)",
    "cost_mean": "cost J = integral of |x|^2 dt",
    "deviation_mean": "D = int |x - x_cont|^2 / int |x_cont|^2",
}


def _parameter(row: dict[str, Any]) -> tuple[str, float]:
    """What a series runs over and the row's value of it: update cost, sigma or rho."""
    if row["kind"] == "ppo":
        return "update cost", row["update_cost"]
    if row["rho"] is not None:
        return "rho", row["rho"]
    return "sigma", row["sigma"]


def plot_pareto(
    rows: Sequence[dict[str, Any]],
    out_dir: Path | str,
    x_metric: str = "updates_mean",
    y_metric: str = "cost_ratio_mean",
    stem: str = "pareto",
) -> list[Path]:
    """One plot per plant of ``x_metric`` against ``y_metric``: analytic rules over sigma (certified
    rules over rho) and PPO (bare and shielded) over update costs, with error bars of one std over
    seeds; points with avoidable breaches of the certificate are drawn as crosses.  Writes
    ``<stem>_<plant>.png``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for plant in sorted({r["plant"] for r in rows}):
        fig, ax = plt.subplots(figsize=(6, 4.5))
        plant_rows = [r for r in rows if r["plant"] == plant and r["ok"] > 0]
        for i, policy in enumerate(sorted({r["policy"] for r in plant_rows})):
            series = sorted((r for r in plant_rows if r["policy"] == policy), key=lambda r: _parameter(r)[1])
            what = _parameter(series[0])[0]
            learned = series[0]["kind"] == "ppo"
            xs = [r[f"{x_metric}_mean"] for r in series]
            ys = [r[f"{y_metric}_mean"] for r in series]
            color = f"C{i % 10}"
            ax.errorbar(
                xs,
                ys,
                xerr=[_zero_if_nan(r[f"{x_metric}_std"]) for r in series],
                yerr=[_zero_if_nan(r[f"{y_metric}_std"]) for r in series],
                marker="none",
                linestyle="-" if learned else "--",
                color=color,
                capsize=3,
                label=f"{'PPO' if policy == 'ppo' else policy} (over {what})",
            )
            for r, x, y in zip(series, xs, ys):
                breached = bool(_zero_if_nan(r.get("breaches_avoidable_mean", math.nan)))
                ax.plot([x], [y], marker="x" if breached else ("o" if learned else "s"), color=color, ms=6)
                value = _parameter(r)[1]
                note = {"update cost": "c", "sigma": "σ", "rho": "ρ"}[_parameter(r)[0]] + f"={value:.3g}"
                if r["failures_mean"]:  # a low cost can come from episodes cut short by failure
                    note += f", {r['failures_mean']:.3g} failed"
                ax.annotate(note, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xlabel(_AXIS_LABELS.get(x_metric, x_metric))
        ax.set_ylabel(_AXIS_LABELS.get(y_metric, y_metric))
        if y_metric == "deviation_mean":
            ax.set_yscale("log")
            log_ticks(ax.yaxis)
        ax.set_title(f"{plant}: updates against {y_metric.removesuffix('_mean')} (bars: std over seeds; x: breaches)")
        ax.grid(True, alpha=0.3)
        if plant_rows:
            ax.legend(fontsize=8)
        fig.tight_layout()
        path = Path(out_dir) / f"{stem}_{plant}.png"
        atomic_savefig(fig, path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths
