"""The analytic certified frontier per plant: updates against the deviation D, with breaches.

For each plant, on the same starts (the plant's reference set, the paper's starts for its
plants, plus ``--random-starts`` held-out draws of ``agents.training.comparison_initial_states``,
never used in training) at the plant's default check period and horizon:

* the greedy certified rule (``greedy_certified``) over ``--rhos``;
* dynamic event triggering (``dynamic_sigma_sf``) at each ``--dynamic lam,theta``;
* the paper's rule (``sigma_sf``) at its sigma;
* time-triggered control at the longest period with no avoidable breach from these starts
  (``evaluation.certificate.longest_certified_period``, rho = 0).

Per trigger: updates per episode, D = int |x - x_cont|^2 / int |x_cont|^2, J / J_always (means
with seeded 95 % bootstrap intervals over the starts), avoidable and unavoidable breaches
(summed over the starts; the certificate with the greedy rule's own rho, rho = 0 for the others)
and failures.  No PPO here (analytic triggers only).

    python benchmarks/certified.py --plants example1 example2 --random-starts 10

Writes ``<out>/certified_<plant>.json``, ``<out>/table_<plant>.txt`` and
``<out>/pareto_certified_<plant>.png``.
"""

from __future__ import annotations

import argparse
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


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plants", nargs="+", default=["example1", "example2"])
    parser.add_argument("--random-starts", type=int, default=10, help="held-out draws besides the reference set")
    parser.add_argument("--rhos", nargs="+", type=float, default=[0.0, 0.5, 0.9])
    parser.add_argument("--dynamic", nargs="+", default=["0.01,1.0", "0.1,0.1"], help="lam,theta pairs")
    parser.add_argument("--no-period-search", dest="period_search", action="store_false")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    parser.add_argument("--out", default="runs/benchmark_certified")
    return parser.parse_args(argv)


def _row(name: str, result: Any, rho: float, seconds: float, seed: int) -> dict[str, Any]:
    from etc_gym.evaluation.statistics import mean_ci

    eps = result.episodes
    return {
        "trigger": name,
        "policy": result.policy,
        "certificate_rho": rho,
        "updates": mean_ci([e.updates for e in eps], seed=seed).to_dict(),
        "deviation": mean_ci([e.deviation for e in eps], seed=seed).to_dict(),
        "cost_ratio": mean_ci([e.cost_ratio for e in eps], seed=seed).to_dict(),
        "breaches_avoidable": result.aggregate["breaches_avoidable"],
        "breaches_unavoidable": result.aggregate["breaches_unavoidable"],
        "failures": result.aggregate["failures"],
        "episodes": len(eps),
        "samples": {
            "updates": [e.updates for e in eps],
            "deviation": [e.deviation for e in eps],
            "cost_ratio": [e.cost_ratio for e in eps],
        },
        "seconds": round(seconds, 1),
    }


def _fmt(ci: dict[str, float], digits: str = ".4g") -> str:
    if ci["mean"] is None or not math.isfinite(ci["mean"]):
        return "-"
    return f"{ci['mean']:{digits}} [{ci['low']:{digits}}, {ci['high']:{digits}}]"


def table(plant: str, rows: list[dict[str, Any]], n_starts: int) -> str:
    from etc_gym.evaluation.statistics import Interval, beats, beats_paired

    lines = [
        f"{plant}: {n_starts} starts (reference set + held-out draws); means [95 % bootstrap CI over starts]",
        f"{'trigger':<28} {'updates/ep':>26} {'D':>34} {'J/J_always':>28} {'avoid.':>6} {'unavoid.':>8} "
        f"{'fail':>4} {'s':>6}",
    ]
    for r in rows:
        lines.append(
            f"{r['trigger']:<28} {_fmt(r['updates'], '.1f'):>26} {_fmt(r['deviation'], '.3g'):>34} "
            f"{_fmt(r['cost_ratio'], '.4f'):>28} {r['breaches_avoidable']:>6} {r['breaches_unavoidable']:>8} "
            f"{r['failures']:>4} {r['seconds']:>6}"
        )

    def iv(d: dict[str, float]) -> Interval:
        return Interval(d["mean"], d["low"], d["high"], int(d["n"]))

    notes = []
    for a in rows:
        for b in rows:
            if a is b:
                continue
            if beats(iv(a["updates"]), iv(b["updates"])) and beats(iv(a["deviation"]), iv(b["deviation"])):
                notes.append(f"{a['trigger']} beats {b['trigger']} on updates and on D (intervals separate)")
    lines.append("dominance (both axes, separated intervals): " + ("; ".join(notes) if notes else "none"))
    paired = []
    for a in rows:
        for b in rows:
            sa, sb = a["samples"], b["samples"]
            if (
                a is not b
                and beats_paired(sa["updates"], sb["updates"])
                and beats_paired(sa["deviation"], sb["deviation"])
            ):
                paired.append(f"{a['trigger']} < {b['trigger']}")
    lines.append(
        "dominance (both axes, paired over the same starts, CI of the mean difference excludes 0): "
        + ("; ".join(paired) if paired else "none")
    )
    return "\n".join(lines)


def plot(path: Path, plant: str, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from etc_gym.experiments.plots import log_ticks

    fig, ax = plt.subplots(figsize=(7, 4.8))
    for r in rows:
        u, d = r["updates"], r["deviation"]
        if not (u["mean"] and d["mean"]) or not (math.isfinite(u["mean"]) and math.isfinite(d["mean"])):
            continue
        bad = (r["breaches_avoidable"] or 0) > 0
        ax.errorbar(
            [u["mean"]],
            [d["mean"]],
            xerr=[[u["mean"] - u["low"]], [u["high"] - u["mean"]]],
            yerr=[[d["mean"] - d["low"]], [d["high"] - d["mean"]]],
            fmt="x" if bad else "o",
            ms=6,
            capsize=2,
            label=f"{r['trigger']}" + (f" ({r['breaches_avoidable']} avoidable)" if bad else ""),
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    log_ticks(ax.xaxis, ax.yaxis)
    ax.set_xlabel("updates per episode (log)")
    ax.set_ylabel("D = int |x - x_cont|^2 / int |x_cont|^2 (log)")
    ax.set_title(f"{plant}: certified frontier (x: avoidable breaches; bars: 95 % CI)")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_plant(name: str, args: argparse.Namespace, out: Path) -> list[dict[str, Any]]:
    from etc_gym.agents.training import comparison_initial_states
    from etc_gym.baselines import make_rule
    from etc_gym.evaluation.certificate import evaluate_certified, longest_certified_period
    from etc_gym.plants import get_plant

    plant = get_plant(name)
    starts = comparison_initial_states(plant, args.random_starts)
    rows: list[dict[str, Any]] = []
    plan: list[tuple[str, Any, float]] = [
        (f"greedy_certified rho={rho:g}", make_rule("greedy_certified", plant, rho=rho), rho) for rho in args.rhos
    ]
    for pair in args.dynamic:
        lam, theta = (float(v) for v in pair.split(","))
        plan.append(
            (
                f"dynamic_sigma_sf lam={lam:g} th={theta:g}",
                make_rule("dynamic_sigma_sf", plant, lam=lam, theta=theta),
                0,
            )
        )
    plan.append((f"sigma_sf (paper, sigma={plant.reference_sigma:.4g})", make_rule("sigma_sf", plant), 0.0))
    for label, policy, rho in plan:
        t0 = time.perf_counter()
        res = evaluate_certified(policy, starts, rho=rho)
        rows.append(_row(label, res, rho, time.perf_counter() - t0, args.seed))
        print(f"{name}: {label}: {rows[-1]['updates']['mean']:.1f} updates, {rows[-1]['seconds']} s", flush=True)
    if args.period_search:
        t0 = time.perf_counter()
        found = longest_certified_period(plant, starts, rho=0.0, verbose=True)
        search_s = time.perf_counter() - t0
        if found.k:
            period = found.period
            t1 = time.perf_counter()
            res = evaluate_certified(make_rule("time_triggered", plant, period=period), starts, rho=0.0)
            row = _row(f"time_triggered {period * 1e3:.0f} ms (k={found.k})", res, 0.0, time.perf_counter() - t1, 0)
            row["search_seconds"] = round(search_s, 1)
            row["next_fails"] = found.next_fails
            rows.append(row)
    (out / f"certified_{name}.json").write_text(json.dumps({"plant": name, "rows": rows}, indent=1))
    text = table(name, rows, len(starts))
    (out / f"table_{name}.txt").write_text(text + "\n")
    plot(out / f"pareto_certified_{name}.png", name, rows)
    print(text, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    import torch

    torch.set_num_threads(1)
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.plants:
        t0 = time.perf_counter()
        run_plant(name, args, out)
        print(f"{name}: wall time {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
