"""Shielded and unshielded PPO over training seeds, on the same held-out starts, with intervals.

For one plant, PPO is trained for each seed three times: deciding at every check instant behind
the shield (``shield_rho=0``) and without it (``shield_rho=None``), and deciding once per update
(the event-level trigger, ``decisions="event"``, behind the shield; its hyperparameters from
``EVENT_HYPERPARAMS``), each run in its own folder ``<out>/<plant>/{shielded,unshielded,events}_seed<s>``
(a folder whose ``trigger.zip`` exists is reused and one with only a checkpoint is resumed, so the
script can be interrupted and run again).  Every best trigger
is then evaluated by :func:`etc_gym.experiments.certified.certified_comparison` (rho = 0) on two
sets of held-out starts, never used in training:

* ``in``: ``comparison_initial_states(plant, --random-starts)`` (the reference set plus draws of
  the training distribution);
* ``out``: ``--ood-starts`` draws of the training distribution scaled by ``--ood-scale`` (the
  scale shrunk toward 1 until the start lies inside the plant's domain; a draw that stays
  outside at scale 1.2 is redrawn), i.e. outside the training distribution, inside the domain.

Triggers per seed: shielded-trained PPO (loaded behind its shield), unshielded PPO bare and with
the shield added, the event-level PPO behind its shield, the analytic certified frontier of
:func:`etc_gym.experiments.certified.analytic_frontier` (seed-independent: the limit, the robust
planner; the open-loop schedule on the exact model, a diagnostic (``--schedule-width`` /
``--schedule-candidates`` / ``--schedule-lookahead`` set its search's budget); the certified
planner, the greedy certified rule at rho = 0, dynamic triggering, the paper's rule at its sigma,
the longest time-triggered period with no avoidable breach from these starts) and time-triggered
control at the unshielded PPO's own rate on that set.  Every row carries the robustness column
(the same trigger from 8 perturbed copies of every start at ``eps = 1e-6`` and with twice the
substeps), strict breach counts, the smallest certificate margin and the trigger's wall time per
update.  ``updates / limit`` is, for every family, the mean over the starts (and seeds) of its
updates over the limit's from the same start, with the paired interval described below.  Per-seed rows have intervals over the
starts; the aggregate per trigger family is the mean over seeds of the per-seed means of updates
and D, with a 95 % bootstrap interval over seeds (deterministic baselines: over the starts).  A
trigger beats another only where the intervals separate.  The paired verdicts compare two
families on the same starts (each evaluation keeps its per-start updates and D): the ratio of
mean updates, the mean per-start ratio and the difference of D, with 95 % intervals from a
bootstrap that resamples the training seeds and the shared starts
(:func:`etc_gym.evaluation.statistics.paired_seeds_starts_ci`); a claim holds where that
interval excludes 1 (ratios) or 0 (D).  Unpaired intervals over heterogeneous starts (one start
with ten times the updates of the others) rarely separate; the paired ones measure the same
starts' differences.

    python benchmarks/certified_ppo.py                                  # example1, seeds 0..4
    python benchmarks/certified_ppo.py --plant example2

Writes ``<out>/<plant>/certified_ppo.json``, ``<out>/<plant>/table.txt`` and the Pareto plots
``<out>/<plant>/pareto_{in,out}.png`` (updates against D, breaches marked).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from etc_gym.atomic import atomic_write_text  # noqa: E402 - after the path set-up

VARIANTS = {"shielded": 0.0, "unshielded": None, "events": 0.0}
FAMILIES = (
    "ppo (shield-trained)",
    "ppo (no shield)",
    "ppo + shield (rho=0)",
    "event-level ppo + shield",
    "greedy_certified (rho=0)",
    "tt @ ppo rate",
    "certified_planner",
)
SHIELDED, BARE, ADDED, EVENTS, GREEDY, TT, PLANNER = FAMILIES
LEARNED = (SHIELDED, BARE, ADDED, EVENTS, TT)
"""Rows that change with the training seed (time-triggered runs at the seed's PPO rate); the
analytic frontier's rows do not: their intervals are over the starts."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plant", default="example1")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--timesteps", type=int, default=None, help="training steps (hyperparameter file if omitted)")
    parser.add_argument("--jobs", type=int, default=2, help="trainings (and evaluations) at a time")
    parser.add_argument(
        "--random-starts",
        type=int,
        default=None,
        help="held-out draws besides the reference set (default: as many as make 20 starts in all)",
    )
    parser.add_argument("--ood-starts", type=int, default=20, help="starts outside the training distribution")
    parser.add_argument("--ood-scale", type=float, default=2.0, help="scale of the out-of-distribution draws")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap and the out-of-distribution draws")
    parser.add_argument("--out", default="runs/benchmark_certified_ppo")
    parser.add_argument("--sets", nargs="+", choices=["in", "out"], default=["in", "out"], help="sets of starts")
    parser.add_argument("--train-only", action="store_true", help="train the missing runs, evaluate nothing")
    parser.add_argument(
        "--analytic-only",
        action="store_true",
        help="train nothing, evaluate the analytic certified frontier only (its tables and paired verdicts)",
    )
    parser.add_argument(
        "--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS), help="learned triggers to train"
    )
    parser.add_argument("--event-timesteps", type=int, default=None, help="event-level decisions (file if omitted)")
    parser.add_argument("--schedule-width", type=int, default=None, help="schedule search: width (default 16)")
    parser.add_argument("--schedule-candidates", type=int, default=None, help="schedule search: candidates (128)")
    parser.add_argument(
        "--schedule-lookahead", type=float, default=None, help="schedule search: completion window [s] (the horizon)"
    )
    return parser.parse_args(argv)


def ood_initial_states(plant: Any, count: int, scale: float, seed: int) -> np.ndarray:
    """``count`` training-distribution draws scaled up by ``scale`` (shrunk until inside the domain)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(7,)))
    states: list[np.ndarray] = []
    for _ in range(1000 * max(count, 1)):
        if len(states) == count:
            break
        x = np.asarray(plant.initial_state(rng), dtype=float)
        s = scale
        while s >= 1.2 and not bool(plant.in_domain(s * x)):
            s = 1.0 + 0.8 * (s - 1.0)
        if s >= 1.2:
            states.append(s * x)
    if len(states) < count:
        raise RuntimeError(f"only {len(states)} of {count} scaled starts lie inside the domain of {plant.name}")
    return np.array(states).reshape(count, plant.n)


def _train_one(
    plant_name: str, run_dir: str, seed: int, rho: float | None, timesteps: int | None, decisions: str = "check"
) -> dict[str, Any]:
    import torch

    from etc_gym.agents import hyperparams_for, train_trigger
    from etc_gym.agents.train_settings import QUIET, TrainSettings
    from etc_gym.agents.training import CHECKPOINT_FILE
    from etc_gym.plants import get_plant

    torch.set_num_threads(1)
    start = time.perf_counter()
    plant = get_plant(plant_name)
    if (Path(run_dir) / CHECKPOINT_FILE).exists():  # an interrupted run of this script: continue it
        result = train_trigger(
            plant, out_dir=run_dir, settings=TrainSettings(total_timesteps=timesteps), resume=True, report=QUIET
        )
    else:
        result = train_trigger(
            plant,
            out_dir=run_dir,
            seed=seed,
            settings=TrainSettings(
                hyperparams=hyperparams_for(plant, decisions), total_timesteps=timesteps, shield_rho=rho
            ),
            report=QUIET,
        )
    info = {
        "seed": seed,
        "shield_rho": rho,
        "timesteps": result.timesteps,
        "train_seconds": round(result.train_seconds, 1),
        "wall_seconds": round(time.perf_counter() - start, 1),
    }
    atomic_write_text(Path(run_dir) / "benchmark_training.json", json.dumps(info, indent=1))
    return info


def train_all(args: argparse.Namespace, plant_dir: Path) -> dict[str, dict[str, Any]]:
    """Train the missing runs (``--jobs`` at a time); wall times per run, reused runs included."""
    from etc_gym.agents.training import FINAL_FILE

    todo, infos = [], {}
    for seed in args.seeds:
        for variant in args.variants:
            rho = VARIANTS[variant]
            run_dir = plant_dir / f"{variant}_seed{seed}"
            key = f"{variant}_seed{seed}"
            if (run_dir / FINAL_FILE).exists():
                saved = run_dir / "benchmark_training.json"
                infos[key] = {**(json.loads(saved.read_text()) if saved.exists() else {}), "reused": True}
            else:
                todo.append((key, str(run_dir), seed, rho, variant))
    if todo:
        with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            futures = {
                key: pool.submit(
                    _train_one,
                    args.plant,
                    run_dir,
                    seed,
                    rho,
                    args.event_timesteps if variant == "events" else args.timesteps,
                    "event" if variant == "events" else "check",
                )
                for key, run_dir, seed, rho, variant in todo
            }
            for key, future in futures.items():
                infos[key] = future.result()
                print(f"trained {key}: {infos[key]['wall_seconds']:.0f} s wall", flush=True)
    return infos


def _ci(values: list[float], seed: int) -> dict[str, float]:
    from etc_gym.evaluation.statistics import mean_ci

    return mean_ci(values, seed=seed).to_dict()


def _fmt(ci: dict[str, float], spec: str) -> str:
    if ci["mean"] is None or not math.isfinite(ci["mean"]):
        return "-"
    return f"{ci['mean']:{spec}} [{ci['low']:{spec}}, {ci['high']:{spec}}]"


def _verdict(a: dict[str, float], b: dict[str, float]) -> str:
    """``a`` against ``b`` (lower is better): +, - or = (intervals overlap)."""
    if a["high"] < b["low"]:
        return "+"
    if b["high"] < a["low"]:
        return "-"
    return "="


def _rows_to_json(rows: list[Any]) -> list[dict[str, Any]]:
    from etc_gym.experiments.certified import CertifiedComparison

    return CertifiedComparison("", 0.0, 0.0, 0.0, rows, {}).to_dict()["rows"]


def _rows_from_json(data: list[dict[str, Any]]) -> list[Any]:
    from etc_gym.evaluation.statistics import Interval
    from etc_gym.experiments.certified import CertifiedRow

    rows = []
    for row in data:
        fields = dict(row)
        fields.pop("flagged", None)  # a property of the row, written for readers of the JSON
        for key in ("updates", "deviation", "cost_ratio", "vs_limit"):
            if fields.get(key) is not None:
                fields[key] = Interval(**fields[key])
        rows.append(CertifiedRow(**fields))
    return rows


def evaluate_job(
    plant_name: str,
    plant_dir: str,
    set_name: str,
    seed: int | None,
    states: Any,
    boot: int,
    budget: dict[str, Any] | None = None,
    variants: tuple[str, ...] = tuple(VARIANTS),
) -> Any:
    """One seed's PPO triggers on one set of starts (``seed`` None: the analytic frontier); cached as JSON."""
    import torch

    from etc_gym.agents import load_trigger
    from etc_gym.agents.shielded import shielded
    from etc_gym.agents.training import BEST_FILE
    from etc_gym.baselines import make_rule
    from etc_gym.experiments.certified import LIMIT, analytic_frontier, certified_comparison
    from etc_gym.plants import get_plant

    torch.set_num_threads(1)
    cache = Path(plant_dir) / f"eval_{set_name}_{'analytic' if seed is None else f'seed{seed}'}.json"
    states = np.asarray(states, dtype=float)
    if cache.exists():
        saved = json.loads(cache.read_text())
        if np.array_equal(np.asarray(saved["starts"]), states) and "per_start" in saved:
            return saved
    plant = get_plant(plant_name)
    start = time.perf_counter()
    rate = None
    planning: dict[str, Any] | None = None
    results: dict[str, Any] = {}
    if seed is None:  # the analytic certified frontier: the limit, open-loop schedule, planner, greedy, dynamic, ...
        frontier = analytic_frontier(plant, states, rho=0.0, schedule_budget=budget)
        comparison = certified_comparison(frontier, plant, states, seed=boot)
        rows = comparison.rows
        planner = frontier.get(LIMIT)
        if planner is not None:
            planning = {**planner.planning_cost, "episodes": len(states)}  # type: ignore[attr-defined]
    else:
        directory = Path(plant_dir)
        triggers: dict[str, Any] = {}
        first_rows = []
        if "unshielded" in variants:
            bare = load_trigger(directory / f"unshielded_seed{seed}" / BEST_FILE, plant, shield=False)
            first = certified_comparison({BARE: bare}, plant, states, seed=boot)
            first_rows = first.rows
            rate = float(first.results[BARE].aggregate["updates_per_second"])
        if "shielded" in variants:
            triggers[SHIELDED] = load_trigger(directory / f"shielded_seed{seed}" / BEST_FILE, plant)
        if "unshielded" in variants:
            triggers[ADDED] = shielded(bare, rho=0.0)
        if "events" in variants:
            triggers[EVENTS] = load_trigger(directory / f"events_seed{seed}" / BEST_FILE, plant)
        if rate:
            triggers[TT] = make_rule("time_triggered", plant, period=1.0 / rate)
        comparison = certified_comparison(triggers, plant, states, seed=boot)
        rows = (
            [*comparison.rows[:1], *first_rows, *comparison.rows[1:]]
            if SHIELDED in triggers
            else [*first_rows, *comparison.rows]
        )
        if "unshielded" in variants:
            results.update(first.results)
    results.update(comparison.results)
    out = {
        "set": set_name,
        "seed": seed,
        "starts": states.tolist(),
        "dt": comparison.dt,
        "horizon": comparison.horizon,
        "ppo_rate": rate,
        "rows": _rows_to_json(rows),
        "seconds": round(time.perf_counter() - start, 1),
        "planning": planning,
        "per_start": {
            name: {
                "updates": [int(e.updates) for e in result.episodes],
                "deviation": [float(e.deviation) for e in result.episodes],
            }
            for name, result in results.items()
        },
    }
    atomic_write_text(cache, json.dumps(out, indent=1))
    return out


def _limit_row(rows: dict[str, Any]) -> dict[str, Any] | None:
    from etc_gym.experiments.certified import LIMIT

    return rows.get(LIMIT)


def aggregate(per_seed: dict[int, dict[str, Any]], boot: int) -> dict[str, Any]:
    """Per family: mean over seeds of the per-seed means, interval over seeds (analytic rows: over
    starts); ``vs_limit`` here: the family's mean updates over the limit's mean (the robust
    planner; replaced by :func:`vs_limit_per_start` where the per-start updates are at hand)."""
    out: dict[str, Any] = {}
    families = list(dict.fromkeys(name for rows in per_seed.values() for name in rows))
    limit = _limit_row(next(iter(per_seed.values())))
    limit_mean = None if limit is None else limit["updates"]["mean"]
    for family in families:
        rows = [rows[family] for rows in per_seed.values() if family in rows]
        if family not in LEARNED:  # deterministic and seed-independent: its interval over the starts
            out[family] = {"updates": rows[0]["updates"], "deviation": rows[0]["deviation"], "over": "starts"}
            out[family]["vs_limit"] = rows[0].get("vs_limit")
        else:
            out[family] = {
                "updates": _ci([r["updates"]["mean"] for r in rows], boot),
                "deviation": _ci([r["deviation"]["mean"] for r in rows], boot),
                "over": "seeds",
            }
            if limit_mean:
                out[family]["vs_limit"] = _ci([r["updates"]["mean"] / limit_mean for r in rows], boot)
        out[family]["breaches_avoidable"] = [int(r["breaches_avoidable"]) for r in rows]
        out[family]["breaches_unavoidable"] = [int(r["breaches_unavoidable"]) for r in rows]
        out[family]["failures"] = [int(r["failures"]) for r in rows]
        out[family]["breaches_at_updates"] = [int(r.get("breaches_at_updates", 0)) for r in rows]
        out[family]["margin_min"] = min(float(r.get("margin_min", math.nan)) for r in rows)
        out[family]["ms_per_update"] = float(
            np.mean([1e3 * float(r.get("seconds_per_update", math.nan)) for r in rows])
        )
        out[family]["flagged"] = any(bool(r.get("flagged")) for r in rows)
        out[family]["robustness"] = [r.get("robustness") for r in rows]
    return out


PAIRS = (
    (EVENTS, GREEDY),
    (PLANNER, GREEDY),
    (EVENTS, PLANNER),
    (SHIELDED, GREEDY),
    (ADDED, GREEDY),
    (BARE, TT),
    (SHIELDED, TT),
)
"""The pairs of trigger families the verdicts compare (the first against the second)."""


def comparisons(agg: dict[str, Any]) -> list[str]:
    """Unpaired verdicts: the families' intervals (learned: over seeds; analytic: over starts)."""
    lines = []
    for a, b in PAIRS:
        if a in agg and b in agg:
            u = _verdict(agg[a]["updates"], agg[b]["updates"])
            d = _verdict(agg[a]["deviation"], agg[b]["deviation"])
            dominated = "-" in (u, d) and "+" not in (u, d)
            lines.append(f"{a} vs {b}: updates {u}, D {d}" + (f"  ({a} dominated)" if dominated else ""))
    return lines


def per_start_arrays(
    done: dict[tuple[str, int | None], Any], set_name: str, seeds: list[int], key: str
) -> dict[str, np.ndarray]:
    """Per family, ``key`` (``updates`` or ``deviation``) start by start: ``(seeds, starts)`` for
    the learned families, one row for the analytic ones (the open-loop schedule under its family
    name :data:`~etc_gym.experiments.certified.OPEN_LOOP`)."""
    from etc_gym.experiments.certified import OPEN_LOOP

    out: dict[str, np.ndarray] = {}
    for name, values in done[(set_name, None)]["per_start"].items():
        out[OPEN_LOOP if name.startswith(OPEN_LOOP) else name] = np.asarray([values[key]], dtype=float)
    learned: dict[str, list[list[float]]] = {}
    for seed in seeds:
        for name, values in done[(set_name, seed)]["per_start"].items():
            learned.setdefault(name, []).append(values[key])
    out.update({name: np.asarray(rows, dtype=float) for name, rows in learned.items()})
    return out


def vs_limit_per_start(
    agg: dict[str, Any], done: dict[tuple[str, int | None], Any], set_name: str, seeds: list[int], boot: int
) -> None:
    """Every family's ``vs_limit`` as one statistic: the mean per-start ratio of its updates to the
    limit's (the robust planner's) from the same start, with the paired interval over seeds and
    starts (:func:`~etc_gym.evaluation.statistics.paired_seeds_starts_ci`, ``mean_ratio``)."""
    from etc_gym.evaluation.statistics import paired_seeds_starts_ci
    from etc_gym.experiments.certified import LIMIT, OPEN_LOOP

    updates = per_start_arrays(done, set_name, seeds, "updates")
    if LIMIT not in updates:
        return
    for family, row in agg.items():
        key = OPEN_LOOP if family.startswith(OPEN_LOOP) else family
        if key in updates:
            row["vs_limit"] = paired_seeds_starts_ci(updates[key], updates[LIMIT], "mean_ratio", seed=boot).to_dict()


def paired_comparisons(
    done: dict[tuple[str, int | None], Any], set_name: str, seeds: list[int], boot: int
) -> tuple[list[str], dict[str, Any]]:
    """Paired verdicts on the same starts (:func:`~etc_gym.evaluation.statistics.paired_seeds_starts_ci`:
    seeds and starts resampled): updates as the ratio of mean updates (``+`` where its interval lies
    below 1) and as the mean per-start ratio, D as the difference of means (``+`` below 0)."""
    from etc_gym.evaluation.statistics import paired_seeds_starts_ci
    from etc_gym.experiments.certified import LIMIT

    updates = per_start_arrays(done, set_name, seeds, "updates")
    deviation = per_start_arrays(done, set_name, seeds, "deviation")
    lines, data = [], {}

    def mark(ci: Any, neutral: float) -> str:
        return "+" if ci.high < neutral else ("-" if ci.low > neutral else "=")

    for a, b in (*PAIRS, *((family, LIMIT) for family in (EVENTS, PLANNER, GREEDY))):
        if a not in updates or b not in updates:
            continue
        ratio = paired_seeds_starts_ci(updates[a], updates[b], "ratio_of_means", seed=boot)
        per_start = paired_seeds_starts_ci(updates[a], updates[b], "mean_ratio", seed=boot)
        diff = paired_seeds_starts_ci(deviation[a], deviation[b], "difference", seed=boot)
        data[f"{a} vs {b}"] = {
            "updates_ratio_of_means": ratio.to_dict(),
            "updates_mean_ratio": per_start.to_dict(),
            "deviation_difference": diff.to_dict(),
        }
        lines.append(
            f"{a} / {b}: updates {ratio.mean:.3f} [{ratio.low:.3f}, {ratio.high:.3f}] {mark(ratio, 1.0)}, "
            f"per start {per_start.mean:.3f} [{per_start.low:.3f}, {per_start.high:.3f}] {mark(per_start, 1.0)}; "
            f"D {diff.mean:+.3g} [{diff.low:+.3g}, {diff.high:+.3g}] {mark(diff, 0.0)}"
        )
    return lines, data


def plot_pareto(
    path: Path, plant: str, set_name: str, n_starts: int, per_seed: dict[int, dict[str, Any]], agg: dict[str, Any]
) -> None:
    """Updates against D (log-log): each family's aggregate with its 95 % interval, the learned
    families' seeds as small dots; a family with avoidable breaches in any seed is drawn as a cross."""
    from matplotlib.figure import Figure

    from etc_gym.atomic import atomic_savefig
    from etc_gym.experiments.plots import log_ticks

    fig = Figure(figsize=(8, 5.2))
    ax = fig.subplots()
    for i, (family, row) in enumerate(agg.items()):
        u, d = row["updates"], row["deviation"]
        if u["mean"] is None or d["mean"] is None or not d["mean"] > 0:
            continue
        color = f"C{i % 10}"
        if family in LEARNED:
            seeds = [r[family] for r in per_seed.values() if family in r]
            ax.plot(
                [r["updates"]["mean"] for r in seeds],
                [r["deviation"]["mean"] for r in seeds],
                ".",
                color=color,
                alpha=0.5,
            )
        marker = "x" if any(row["breaches_avoidable"]) else ("*" if family.startswith("ppo") else "o")
        ax.errorbar(
            [u["mean"]],
            [d["mean"]],
            xerr=[[u["mean"] - u["low"]], [u["high"] - u["mean"]]],
            yerr=[[d["mean"] - d["low"]], [d["high"] - d["mean"]]],
            fmt=marker,
            color=color,
            ms=10 if marker == "*" else 7,
            capsize=2,
            label=family,
        )
    ax.set(xscale="log", yscale="log", xlabel="updates per episode", ylabel="D (deviation from continuous control)")
    log_ticks(ax.xaxis, ax.yaxis)
    ax.set_title(
        f"{plant}, {set_name} starts ({n_starts}): means, 95 % intervals (learned: over seeds, dots = seeds); "
        "x: avoidable breaches",
        fontsize=8,
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from etc_gym.agents.training import comparison_initial_states
    from etc_gym.plants import get_plant

    plant = get_plant(args.plant)
    if args.analytic_only:
        args.seeds, args.variants = [], []
    plant_dir = Path(args.out) / plant.name
    plant_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    trainings = train_all(args, plant_dir)
    train_wall = time.perf_counter() - start
    if args.train_only:
        print(f"training {train_wall:.0f} s wall")
        return 0

    if args.random_starts is None:
        args.random_starts = max(0, 20 - len(plant.initial_set("reference")))
    sets = {
        "in": comparison_initial_states(plant, args.random_starts),
        "out": ood_initial_states(plant, args.ood_starts, args.ood_scale, args.seed),
    }
    report: dict[str, Any] = {
        "plant": plant.name,
        "seeds": args.seeds,
        "timesteps": args.timesteps,
        "trainings": trainings,
        "training_wall_seconds": round(train_wall, 1),
        "sets": {},
    }
    text: list[str] = []
    eval_start = time.perf_counter()
    jobs = [(name, None) for name in args.sets] + [(name, seed) for name in args.sets for seed in args.seeds]
    budget = {
        key: value
        for key, value in (
            ("width", args.schedule_width),
            ("candidates", args.schedule_candidates),
            ("lookahead", args.schedule_lookahead),
        )
        if value is not None
    }
    report["schedule_budget"] = budget
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {
            job: pool.submit(
                evaluate_job,
                plant.name,
                str(plant_dir),
                job[0],
                job[1],
                sets[job[0]].tolist(),
                args.seed,
                budget,
                tuple(args.variants),
            )
            for job in jobs
        }
        done = {}
        for job, future in futures.items():
            done[job] = future.result()
            print(
                f"evaluated {job[0]} starts, {'analytic' if job[1] is None else f'seed {job[1]}'}: "
                f"{done[job]['seconds']:.0f} s",
                flush=True,
            )
    from etc_gym.experiments.certified import CertifiedComparison

    for set_name in args.sets:
        states = sets[set_name]
        analytic_rows = _rows_from_json(done[(set_name, None)]["rows"])
        per_seed: dict[int, dict[str, Any]] = {}
        rates: dict[int, float] = {}
        for seed in args.seeds:
            result = done[(set_name, seed)]
            rows = _rows_from_json(result["rows"])
            learned = [r for r in rows if r.name != TT]
            rows = [*learned, *analytic_rows, *[r for r in rows if r.name == TT]]
            comparison = CertifiedComparison(plant.name, 0.0, result["dt"], result["horizon"], rows, {})
            rate = result["ppo_rate"]
            rates[seed] = rate
            per_seed[seed] = {row["name"]: row for row in comparison.to_dict()["rows"]}
            text.append(
                f"[{set_name} starts, training seed {seed}; tt period {1e3 / rate if rate else math.inf:.4g} ms]"
            )
            text.append(comparison.table(focus=EVENTS if EVENTS in per_seed[seed] else SHIELDED))
            text.append("")
        if not args.seeds:  # --analytic-only: the frontier's own rows
            result = done[(set_name, None)]
            comparison = CertifiedComparison(plant.name, 0.0, result["dt"], result["horizon"], analytic_rows, {})
            per_seed[-1] = {row["name"]: row for row in comparison.to_dict()["rows"]}
            text.append(f"[{set_name} starts, analytic triggers]")
            text.append(comparison.table())
            text.append("")
        agg = aggregate(per_seed, args.seed)
        vs_limit_per_start(agg, done, set_name, args.seeds, args.seed)
        verdicts = comparisons(agg)
        text.append(
            f"{plant.name}, {set_name} starts ({len(states)}): mean over {len(args.seeds)} training seeds, "
            "95 % bootstrap interval over seeds (analytic triggers: over starts)"
        )
        text.append(
            f"{'trigger':<42} {'updates':>26} {'upd / limit':>22} {'D':>32} {'ms/upd':>8} {'margin':>9}  "
            "avoidable breaches per seed / at updates / unavoidable / failures"
        )
        for family, row in agg.items():
            ratio = "-" if not row.get("vs_limit") else _fmt(row["vs_limit"], ".2f")
            text.append(
                f"{family:<42} {_fmt(row['updates'], '.1f'):>26} {ratio:>22} {_fmt(row['deviation'], '.3g'):>32} "
                f"{row['ms_per_update']:>8.3g} {row['margin_min']:>9.2g}  {row['breaches_avoidable']} / "
                f"{row['breaches_at_updates']} / {row['breaches_unavoidable']} / {row['failures']}"
                + ("  ! breaches or failures under perturbation" if row["flagged"] else "")
            )
        text.extend(verdicts)
        text.append("(+: the first is lower with separated intervals; -: higher; =: the intervals overlap)")
        paired_lines, paired = paired_comparisons(done, set_name, args.seeds, args.seed)
        text.append(
            "paired on the same starts (95 % intervals, seeds and starts resampled): updates as the ratio of "
            "mean updates and as the mean per-start ratio, D as the difference of means"
        )
        text.extend(paired_lines)
        text.append("(+: the first lower, the interval below 1 (ratios) or 0 (D); -: above; =: it contains it)")
        text.append("")
        planning = done[(set_name, None)].get("planning")
        if planning:
            text.append(
                f"robust planner (the limit): {planning['decisions']} planned holds in {planning['planning_seconds']:.1f} s of planning "
                f"({1e3 * planning['seconds_per_decision']:.1f} ms per decision, "
                f"{planning['planning_seconds'] / planning['episodes']:.2f} s per episode)"
            )
        report["sets"][set_name] = {
            "planning": planning,
            "starts": states.tolist(),
            "ppo_rates": rates,
            "per_seed": per_seed,
            "aggregate": agg,
            "verdicts": verdicts,
            "paired": paired,
        }
        plot_pareto(plant_dir / f"pareto_{set_name}.png", plant.name, set_name, len(states), per_seed, agg)
    report["evaluation_wall_seconds"] = round(time.perf_counter() - eval_start, 1)
    table = "\n".join(text)
    print(table)
    atomic_write_text(plant_dir / "table.txt", table + "\n")
    atomic_write_text(plant_dir / "certified_ppo.json", json.dumps(report, indent=1, default=float))
    print(
        f"training {train_wall:.0f} s wall, evaluation {report['evaluation_wall_seconds']:.0f} s; "
        f"wrote {plant_dir / 'certified_ppo.json'}, {plant_dir / 'table.txt'}, "
        + ", ".join(str(plant_dir / f"pareto_{name}.png") for name in args.sets)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
