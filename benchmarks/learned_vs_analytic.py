"""Learned triggers against the paper's rule and time-triggered control, on every plant.

For each plant: PPO is trained at several update costs and seeds (``agents.train_trigger``);
every trained trigger, the paper's rule (``sigma_sf`` at the paper's sigma) and time-triggered
control at the learned trigger's own average rate are evaluated on the same held-out initial
states (``agents.training.comparison_initial_states``: the plant's paper set plus random draws
never used in training) at the plant's default check period and horizon.  The paper's rule is
also swept over sigma, so both Pareto fronts (PPO over update costs, the rule over sigma) are
drawn.

Target on every plant: at most half the updates of the paper's rule, zero failures, and a cost
``J`` within 10 % of always-update (mean ratio over the episodes; the maximum is reported too).

    python benchmarks/learned_vs_analytic.py                          # the full budget (hours)
    python benchmarks/learned_vs_analytic.py --plants example1 --costs 0.01 --seeds 0 --timesteps 200000

Writes ``<out>/results.json``, ``<out>/results.csv``, ``<out>/table.txt`` and
``<out>/pareto_<plant>.png``; trained runs stay in ``<out>/runs/`` and are reused when the
script is run again (a finished run is not retrained).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

DEFAULT_PLANTS = ("example1", "example2", "mip")
DEFAULT_COSTS = (0.003, 0.01, 0.03)
DEFAULT_SEEDS = (0, 1, 2)
SIGMA_FACTORS = (0.25, 1.0, 4.0, 16.0, 64.0)
"""The paper's rule is swept over these multiples of the paper's sigma."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plants", nargs="+", default=list(DEFAULT_PLANTS))
    parser.add_argument("--costs", nargs="+", type=float, default=list(DEFAULT_COSTS), help="PPO update costs")
    parser.add_argument("--seeds", nargs="+", type=int, default=list(DEFAULT_SEEDS))
    parser.add_argument("--timesteps", type=int, default=None, help="PPO budget per run (plant file if omitted)")
    parser.add_argument("--sigma-factors", nargs="+", type=float, default=list(SIGMA_FACTORS))
    parser.add_argument("--out", default="runs/benchmark_learned_vs_analytic")
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    parser.add_argument("--replot", action="store_true", help="redraw the plots from <out>/results.json only")
    return parser.parse_args(argv)


def train_or_reuse(plant: Any, cost: float, seed: int, timesteps: int | None, out: Path, progress: bool) -> Any:
    """A trained trigger for (plant, cost, seed) and its training seconds; an existing finished run is reused."""
    from etc_gym.agents import get_hyperparams, load_trigger, train_trigger
    from etc_gym.agents.checkpoint import read_run_state
    from etc_gym.agents.train_settings import TrainReporting, TrainSettings

    run_dir = out / "runs" / f"{plant.name}_cost{cost:g}_seed{seed}"
    target = timesteps or get_hyperparams(plant.name).total_timesteps
    checkpoint = run_dir / "checkpoint.zip"
    if (run_dir / "best_trigger.zip").exists() and checkpoint.exists():
        state = read_run_state(checkpoint)
        steps = state.curve[-1]["timesteps"] if state.curve else 0
        if steps >= target:
            return load_trigger(run_dir / "best_trigger.zip", plant=plant), state.train_seconds, steps
    result = train_trigger(
        plant,
        out_dir=run_dir,
        seed=seed,
        settings=TrainSettings(total_timesteps=target, update_cost=cost),
        resume=checkpoint.exists(),
        report=TrainReporting(progress_bar=progress),
    )
    return result.trigger(best=True, plant=plant), result.train_seconds, result.timesteps


def row_of(name: str, result: Any, reference_costs: np.ndarray, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    agg = result.aggregate
    ratios = np.array([e.cost for e in result.episodes]) / reference_costs
    return {
        "trigger": name,
        "updates": float(agg["updates_mean"]),
        "inter_event_mean_ms": float(agg["inter_event_mean"]) * 1e3,
        "inter_event_min_ms": float(agg["inter_event_min"]) * 1e3,
        "violation_rate": float(agg["violation_rate"]),
        "failures": int(agg["failures"]),
        "episodes": int(agg["episodes"]),
        "cost_ratio_mean": float(ratios.mean()),
        "cost_ratio_max": float(ratios.max()),
        **(extra or {}),
    }


def benchmark_plant(name: str, args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """Train, evaluate and compare on one plant; returns its rows and Pareto lines."""
    from etc_gym import baselines
    from etc_gym.agents.hyperparams import get_hyperparams
    from etc_gym.agents.training import comparison_initial_states
    from etc_gym.evaluation import evaluate
    from etc_gym.experiments.compare import PAPER_RULE
    from etc_gym.plants import get_plant

    plant = get_plant(name)
    states = comparison_initial_states(plant, get_hyperparams(name).n_test_states)
    ev: dict[str, Any] = dict(reference=False, progress=False)
    always = evaluate(baselines.make_rule("always", plant), states, **ev)
    ref = np.array([e.cost for e in always.episodes])
    paper = evaluate(baselines.make_rule(PAPER_RULE, plant), states, **ev)
    paper_row = row_of(f"{PAPER_RULE} (paper sigma)", paper, ref, {"kind": "paper"})
    rows = [row_of("always", always, ref, {"kind": "always"}), paper_row]

    sigma = plant.reference_sigma
    for factor in args.sigma_factors:
        if factor == 1.0:
            continue
        result = evaluate(baselines.make_rule(PAPER_RULE, plant, sigma=factor * sigma), states, **ev)
        extra = {"kind": "sigma_sweep", "sigma": factor * sigma, "sigma_factor": factor}
        rows.append(row_of(f"{PAPER_RULE} sigma x{factor:g}", result, ref, extra))

    for cost in args.costs:
        for seed in args.seeds:
            trigger, seconds, steps = train_or_reuse(plant, cost, seed, args.timesteps, out, args.progress)
            learned = evaluate(trigger, states, **ev)
            r = row_of(
                f"ppo cost={cost:g} seed={seed}",
                learned,
                ref,
                {"kind": "ppo", "update_cost": cost, "seed": seed, "train_seconds": seconds, "timesteps": steps},
            )
            rate = learned.aggregate["updates_per_second"]
            periodic = evaluate(baselines.make_rule("time_triggered", plant, period=1.0 / rate), states, **ev)
            tt = row_of(
                f"time-triggered @ppo rate (cost={cost:g} seed={seed})",
                periodic,
                ref,
                {"kind": "time_triggered", "update_cost": cost, "seed": seed, "period": 1.0 / rate},
            )
            r["target_half_updates"] = r["updates"] <= 0.5 * paper_row["updates"]
            r["target_no_failures"] = r["failures"] == 0
            r["target_cost_10pct"] = r["cost_ratio_mean"] <= 1.1
            r["target_met"] = r["target_half_updates"] and r["target_no_failures"] and r["target_cost_10pct"]
            rows += [r, tt]
            print(format_rows(plant, [r, tt]), flush=True)
    pareto = draw_pareto(out, name, rows)
    return {"plant": name, "rows": rows, "pareto": pareto, "states": states.tolist()}


def draw_pareto(out: Path, plant: str, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``pareto_<plant>.png``: the paper's rule over sigma, PPO and time-triggered over update costs."""
    from etc_gym.experiments.plots import plot_pareto

    def line(label: str, groups: dict[Any, list[dict[str, Any]]], fmt: str) -> dict[str, Any]:
        keys = sorted(groups)
        return {
            "label": label,
            "params": [fmt.format(k) for k in keys],
            "updates": [float(np.mean([r["updates"] for r in groups[k]])) for k in keys],
            "cost_ratio": [float(np.mean([r["cost_ratio_mean"] for r in groups[k]])) for k in keys],
            "failures": [int(sum(r["failures"] for r in groups[k])) for k in keys],
        }

    def grouped(kind: str, key: str) -> dict[Any, list[dict[str, Any]]]:
        groups: dict[Any, list[dict[str, Any]]] = {}
        for r in rows:
            if r["kind"] == kind:
                groups.setdefault(r[key], []).append(r)
        return groups

    from etc_gym.plants import get_plant

    paper_sigma = get_plant(plant).reference_sigma
    for r in rows:
        if r["kind"] == "sigma_sweep" and "sigma_factor" not in r:  # results written before the field existed
            r["sigma_factor"] = round(r["sigma"] / paper_sigma, 6)
    sigma_rows = grouped("sigma_sweep", "sigma_factor")
    paper = [r for r in rows if r["kind"] == "paper"]
    sigma_rows[1.0] = paper
    series = [
        line("sigma_sf over sigma (x paper sigma)", sigma_rows, "x{:g}"),
        line("PPO over update cost (mean over seeds)", grouped("ppo", "update_cost"), "c={:g}"),
        line("time-triggered at PPO's rate", grouped("time_triggered", "update_cost"), "c={:g}"),
    ]
    points = {f"{paper[0]['trigger']}": (paper[0]["updates"], paper[0]["cost_ratio_mean"])}
    plot_pareto(out / f"pareto_{plant}.png", plant, points, series)
    return series


COLUMNS = (
    ("trigger", "{:<44}"),
    ("updates", "{:>9.1f}"),
    ("inter_event_mean_ms", "{:>9.1f}"),
    ("inter_event_min_ms", "{:>9.1f}"),
    ("failures", "{:>5d}"),
    ("cost_ratio_mean", "{:>8.4f}"),
    ("cost_ratio_max", "{:>8.4f}"),
    ("train_seconds", "{:>7.0f}"),
    ("target_met", "{:>6}"),
)
HEADER = (
    f"{'trigger':<44} {'updates':>9} {'IETmean':>9} {'IETmin':>9} {'fail':>5} {'J/Jal':>8} {'max':>8} "
    f"{'train s':>7} {'target':>6}"
)


def format_rows(plant: str, rows: list[dict[str, Any]]) -> str:
    lines = []
    for r in rows:
        cells = []
        for key, fmt in COLUMNS:
            value = r.get(key)
            if value is None or (isinstance(value, float) and not math.isfinite(value)):
                cells.append("-".rjust(len(fmt.format(0.0)) if "f" in fmt else 6 if key == "target_met" else 5))
            elif isinstance(value, bool):
                cells.append(fmt.format("yes" if value else "no"))
            else:
                cells.append(fmt.format(value))
        lines.append(f"{plant:<9} " + " ".join(cells))
    return "\n".join(lines)


def write_outputs(out: Path, plants: list[dict[str, Any]], args: argparse.Namespace, seconds: float) -> str:
    from etc_gym.atomic import atomic_write_bytes

    table = [f"{'plant':<9} {HEADER}"]
    for p in plants:
        table.append(format_rows(p["plant"], p["rows"]))
    summary = []
    for p in plants:
        ppo = [r for r in p["rows"] if r["kind"] == "ppo"]
        met = [r for r in ppo if r["target_met"]]
        summary.append(f"{p['plant']}: target met by {len(met)}/{len(ppo)} PPO runs")
    text = "\n".join(table + [""] + summary + [f"total wall time {seconds:.0f} s"])
    atomic_write_bytes(out / "table.txt", (text + "\n").encode())
    settings = {k: v for k, v in vars(args).items()}
    payload = {"settings": settings, "wall_seconds": seconds, "plants": plants}
    atomic_write_bytes(out / "results.json", json.dumps(payload, indent=1, default=float).encode())
    buffer = io.StringIO()
    keys = sorted({k for p in plants for r in p["rows"] for k in r})
    writer = csv.DictWriter(buffer, fieldnames=["plant", *keys])
    writer.writeheader()
    for p in plants:
        for r in p["rows"]:
            writer.writerow({"plant": p["plant"], **r})
    atomic_write_bytes(out / "results.csv", buffer.getvalue().encode())
    return text


def main(argv: list[str] | None = None) -> int:
    import torch

    torch.set_num_threads(1)
    args = parse_args(argv)
    out = Path(args.out)
    if args.replot:
        for p in json.loads((out / "results.json").read_text())["plants"]:
            draw_pareto(out, p["plant"], p["rows"])
        return 0
    start = time.perf_counter()
    plants = []
    for plant in args.plants:
        plants.append(benchmark_plant(plant, args, out))
        write_outputs(out, plants, args, time.perf_counter() - start)
    print(write_outputs(out, plants, args, time.perf_counter() - start))
    return 0


if __name__ == "__main__":
    sys.exit(main())
