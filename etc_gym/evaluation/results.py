"""The result of one evaluation: per-episode and pooled metrics, as a table, JSON and CSV."""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from etc_gym.atomic import atomic_write_text
from etc_gym.evaluation.metrics import EpisodeMetrics, EpisodeRecord

__all__ = ["EvaluationResult", "jsonable"]


def jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


_TABLE_COLUMNS = (
    ("index", "ep", "{:>3}"),
    ("updates", "updates", "{:>8d}"),
    ("updates_per_second", "upd/s", "{:>8.2f}"),
    ("inter_event_min", "IET min [ms]", "{:>12.3f}"),
    ("inter_event_mean", "IET mean [ms]", "{:>13.3f}"),
    ("inter_event_median", "IET med [ms]", "{:>12.3f}"),
    ("zeno_run", "zeno run", "{:>8d}"),
    ("violations", "V grew", "{:>7d}"),
    ("failed", "failed", "{:>6}"),
    ("cost", "J", "{:>10.4g}"),
    ("cost_ratio", "J/J_always", "{:>10.4f}"),
    ("deviation", "D", "{:>9.3g}"),
    ("final_norm", "|x(T)|", "{:>10.3e}"),
)


@dataclass
class EvaluationResult:
    """Per-episode and pooled metrics of one evaluation.

    :param policy: description of the policy (name and parameters).
    :param plant: plant name.
    :param mode: ``"check_instants"`` (environment, period ``dt``) or ``"continuous"`` (exact events).
    :param dt: check period (in continuous mode: the sampling grid on which ``V`` growth is counted).
    :param horizon: episode length.
    :param episodes: :class:`EpisodeMetrics` per episode.
    :param aggregate: pooled metrics (see :func:`aggregate_metrics`).
    :param records: raw :class:`EpisodeRecord` per episode (event times, trajectories).
    :param settings: further settings (env kwargs, seed, ...).
    """

    policy: dict[str, Any]
    plant: str
    mode: str
    dt: float
    horizon: float
    episodes: list[EpisodeMetrics]
    aggregate: dict[str, Any]
    records: list[EpisodeRecord] = field(default_factory=list, repr=False)
    settings: dict[str, Any] = field(default_factory=dict)

    def table(self) -> str:
        """A printable table: one row per episode and a pooled row (times in ms)."""
        header = " ".join(
            title.rjust(len(fmt.format(0) if "d" in fmt else fmt.format(0.0))) for _, title, fmt in _TABLE_COLUMNS
        )
        lines = [
            f"{self.plant} | {self.policy} | {self.mode}, dt={self.dt:g} s, horizon={self.horizon:g} s",
            header,
        ]

        def row(values: dict[str, Any]) -> str:
            cells = []
            for key, _title, fmt in _TABLE_COLUMNS:
                value = values.get(key)
                if key.startswith("inter_event") and isinstance(value, float):
                    value = value * 1e3
                if value is None or (isinstance(value, float) and not math.isfinite(value)):
                    width = len(fmt.format(0) if "d" in fmt else fmt.format(0.0))
                    cells.append("-".rjust(width))
                elif isinstance(value, bool):
                    cells.append(fmt.format(str(value)))
                else:
                    cells.append(fmt.format(value))
            return " ".join(cells)

        for ep in self.episodes:
            lines.append(row(asdict(ep)))
        agg = dict(self.aggregate)
        agg["index"] = "all"
        agg["zeno_run"] = agg.get("zeno_run_max", 0)
        agg["failed"] = f"{agg['failures']}/{agg['episodes']}"
        agg["cost"] = agg.get("cost_mean")
        agg["cost_ratio"] = agg.get("cost_ratio_mean")
        agg["deviation"] = agg.get("deviation_mean")
        agg["final_norm"] = agg.get("final_norm_max")
        lines.append(row(agg))
        return "\n".join(lines)

    def to_dict(self, include_events: bool = True) -> dict[str, Any]:
        """Everything as plain Python data (event times included unless ``include_events=False``)."""
        out = {
            "policy": self.policy,
            "plant": self.plant,
            "mode": self.mode,
            "dt": self.dt,
            "horizon": self.horizon,
            "settings": self.settings,
            "aggregate": self.aggregate,
            "episodes": [asdict(e) for e in self.episodes],
        }
        if include_events:
            out["event_times"] = [np.asarray(r.event_times).tolist() for r in self.records]
        return jsonable(out)

    def to_json(self, path: str | os.PathLike, include_events: bool = True) -> Path:
        """Write :meth:`to_dict` as JSON, atomically."""
        return atomic_write_text(path, json.dumps(self.to_dict(include_events), indent=1))

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write one row per episode plus a pooled ``all`` row as CSV, atomically."""
        keys = [k for k in asdict(self.episodes[0]) if k != "initial_state"] if self.episodes else []
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(["plant", "policy", "mode", "initial_state", *keys])
        policy = json.dumps(jsonable(self.policy))
        for ep in self.episodes:
            d = asdict(ep)
            writer.writerow(
                [self.plant, policy, self.mode, " ".join(f"{v:.6g}" for v in ep.initial_state)] + [d[k] for k in keys]
            )
        agg = {
            **self.aggregate,
            "index": "all",
            "zeno_run": self.aggregate.get("zeno_run_max"),
            "zeno_like": self.aggregate.get("zeno_episodes"),
            "failed": self.aggregate.get("failures"),
            "cost": self.aggregate.get("cost_mean"),
            "cost_ratio": self.aggregate.get("cost_ratio_mean"),
            "deviation": self.aggregate.get("deviation_mean"),
            "final_norm": self.aggregate.get("final_norm_max"),
            "updates": self.aggregate.get("updates"),
        }
        writer.writerow([self.plant, policy, self.mode, ""] + [agg.get(k, "") for k in keys])
        return atomic_write_text(path, buf.getvalue())
