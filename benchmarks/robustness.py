"""Robustness of every trigger family under the named scenarios, on every plant: nominal- and robust-trained PPO side by side.

Triggers per plant: the paper's rule at its sigma, the greedy certified rule at rho 0, dynamic
triggering on the paper's threshold, time-triggered control at the paper's rule's mean inter-event
time (nominal), and PPO trained on the nominal plant and PPO trained robustly
(``train_scenarios="robust"``: every training episode under a named scenario drawn at random with
a random magnitude, :mod:`etc_gym.agents.scenario_mixture`), for each ``--seeds`` (best trigger on
the nominal validation states, the same selection for both).  Scenarios: the named scenarios of
:mod:`etc_gym.envs.scenario` (nominal, disturbed, noisy, mismatched where the plant has parameters,
delayed, lossy; a mismatched model is integrated with the nominal analysis, ``Plant.integrating``).
Starts (``--starts``, default 10): the plant's reference set (the paper's starts), then held-out
draws from the training distribution (the test stream, never used in training or model
selection), at the plant's check period and horizon; one scenario seed for every trigger (the
same disturbance realisations).

Statistics: per family and scenario, means with 95 % bootstrap intervals over the episodes (the
starts; for PPO the starts of every seed, pooled), and the degradation, ``mean(scenario) /
mean(nominal)`` of the same family, with a paired bootstrap interval over the same (seed, start)
units; avoidable / unavoidable breaches and failures summed.

Resumable: training folders with a ``trigger.zip`` are reused (``--nominal-from DIR`` also reads
nominal runs from ``DIR/<plant>/unshielded_seed<s>``, read only), one with only a checkpoint is
resumed; each (plant, trigger, seed, scenario) result is a JSON file written atomically, reused
when present.  One training at a time (``--train-only`` trains the missing runs, nothing else).

    python benchmarks/robustness.py --plants example1 example2 mip --seeds 0 1 2 3 4 \\
        --nominal-from runs/benchmark_certified_ppo

Writes ``<out>/<plant>/results/*.json``, ``<out>/<plant>/table.md``, ``<out>/robustness.md``,
``<out>/robustness.json`` and ``<out>/robustness.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ANALYTIC = ("sigma_sf (paper)", "greedy_certified (rho=0)", "dynamic_sigma_sf (0.01, 1)", "time_triggered @ paper rate")
PPO_NOMINAL, PPO_ROBUST = "ppo (nominal-trained)", "ppo (robust-trained)"
FAMILIES = (*ANALYTIC, PPO_NOMINAL, PPO_ROBUST)
VARIANTS = {PPO_NOMINAL: "nominal", PPO_ROBUST: "robust"}
METRICS = ("updates", "deviation", "cost", "ultimate_bound")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plants", nargs="+", default=["example1", "example2", "mip"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4], help="PPO training seeds")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scenarios' draws and the bootstrap")
    parser.add_argument("--timesteps", type=int, default=None, help="training steps (hyperparameter files if omitted)")
    parser.add_argument("--out", default="runs/robustness")
    parser.add_argument(
        "--nominal-from",
        default=None,
        help="read nominal PPO runs from DIR/<plant>/unshielded_seed<s> where they exist (never written)",
    )
    parser.add_argument("--train-only", action="store_true", help="train the missing runs, evaluate nothing")
    parser.add_argument("--eval-only", action="store_true", help="evaluate what is trained, train nothing")
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), help="trigger families to evaluate")
    parser.add_argument(
        "--variants", nargs="+", choices=["nominal", "robust"], default=["nominal", "robust"], help="PPO runs to train"
    )
    parser.add_argument(
        "--starts",
        type=int,
        default=10,
        help="starts per plant: the reference set, then held-out draws from the training distribution up to this many",
    )
    return parser.parse_args(argv)


# -- training -----------------------------------------------------------------------------------
def run_folder(args: argparse.Namespace, plant: str, variant: str, seed: int) -> Path:
    """The training folder of a run: our own once it exists, else a finished nominal run of
    ``--nominal-from``, else our own (to be trained).  Own first, so the folder of a run never
    changes when the other folder gets a run later."""
    ours = Path(args.out) / plant / f"{variant}_seed{seed}"
    if variant == "nominal" and args.nominal_from and not ours.exists():
        theirs = Path(args.nominal_from) / plant / f"unshielded_seed{seed}"
        if (theirs / "trigger.zip").exists():
            return theirs
    return ours


def train_missing(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """Train the missing runs, one at a time; wall times per run (reused ones from their record)."""
    import torch

    from etc_gym.agents import train_trigger
    from etc_gym.agents.train_settings import QUIET, TrainSettings
    from etc_gym.atomic import atomic_write_text
    from etc_gym.plants import get_plant

    torch.set_num_threads(1)
    infos: dict[str, dict[str, Any]] = {}
    for seed in args.seeds:  # every plant's seed 0 first: two seeds of everything sooner than all of one
        for name in args.plants:
            for variant in args.variants:
                key = f"{name}/{variant}_seed{seed}"
                run_dir = run_folder(args, name, variant, seed)
                record = run_dir / "benchmark_training.json"
                if (run_dir / "trigger.zip").exists():
                    infos[key] = {**(json.loads(record.read_text()) if record.exists() else {}), "folder": str(run_dir)}
                    continue
                if args.eval_only:
                    continue
                print(f"training {key} ...", flush=True)
                start = time.perf_counter()
                plant = get_plant(name)
                if (run_dir / "checkpoint.zip").exists():
                    result = train_trigger(
                        plant,
                        out_dir=run_dir,
                        settings=TrainSettings(total_timesteps=args.timesteps),
                        resume=True,
                        report=QUIET,
                    )
                else:
                    result = train_trigger(
                        plant,
                        out_dir=run_dir,
                        seed=seed,
                        settings=TrainSettings(
                            total_timesteps=args.timesteps, train_scenarios="robust" if variant == "robust" else None
                        ),
                        report=QUIET,
                    )
                info = {
                    "seed": seed,
                    "scenarios": None if variant == "nominal" else list(result.hyperparams.train_scenarios),
                    "timesteps": result.timesteps,
                    "train_seconds": round(result.train_seconds, 1),
                    "wall_seconds": round(time.perf_counter() - start, 1),
                }
                atomic_write_text(record, json.dumps(info, indent=1))
                infos[key] = {**info, "folder": str(run_dir)}
                print(f"trained {key}: {info['wall_seconds']:.0f} s wall", flush=True)
    return infos


# -- evaluation ---------------------------------------------------------------------------------
def plant_scenarios(plant: Any) -> list[Any]:
    """The named scenarios of ``plant`` (``mismatched`` only where the plant has parameters)."""
    from etc_gym.envs.scenario import NAMED_SCENARIOS, named_scenario

    return [named_scenario(name, plant) for name in NAMED_SCENARIOS if name != "mismatched" or plant.spec.parameters]


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")


def result_path(args: argparse.Namespace, plant: str, family: str, seed: int | None, scenario: str) -> Path:
    tag = slug(family) + ("" if seed is None else f"_seed{seed}")
    return Path(args.out) / plant / "results" / f"{tag}__{scenario}.json"


def evaluation_starts(plant: Any, count: int) -> np.ndarray:
    """The reference starts, then held-out draws of the training distribution (the test stream of
    :func:`etc_gym.agents.training.comparison_initial_states`, never seen in training or model
    selection) up to ``count`` starts (at least the reference set)."""
    from etc_gym.agents.training import comparison_initial_states

    reference = plant.initial_set("reference").reshape(-1, plant.n)
    return comparison_initial_states(plant, max(0, count - reference.shape[0]))


def evaluate_one(trigger: Any, scenario: Any, plant: Any, seed: int, starts: np.ndarray) -> dict[str, Any]:
    """Per-episode numbers of ``trigger`` under ``scenario`` from ``starts`` (or the error)."""
    from etc_gym.evaluation.scenarios import evaluate_scenarios

    start = time.perf_counter()
    try:
        (row,) = evaluate_scenarios(trigger, [scenario], starts, plant=plant, seed=seed)
    except Exception as exc:  # noqa: BLE001 - a scenario the env refuses is a row of its own
        return {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}", "wall_seconds": 0.0}
    eps = row.result.episodes
    return {
        "episodes": {m: [float(getattr(e, m)) for e in eps] for m in METRICS},
        "breaches_avoidable": row.breaches_avoidable,
        "breaches_unavoidable": row.breaches_unavoidable,
        "failures": row.failures,
        "inter_event_mean": float(row.result.aggregate["inter_event_mean"]),
        "wall_seconds": round(time.perf_counter() - start, 1),
        "starts": np.asarray(starts).tolist(),
    }


def cached(path: Path, compute: Any) -> dict[str, Any]:
    from etc_gym.atomic import atomic_write_text

    if path.exists():
        return json.loads(path.read_text())
    value = compute()
    atomic_write_text(path, json.dumps(value, allow_nan=True))
    return value


def evaluate_plant(args: argparse.Namespace, name: str) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """``{family: {scenario: [result per seed]}}`` for one plant (missing training runs are skipped)."""
    from etc_gym.agents import load_trigger
    from etc_gym.baselines import make_rule
    from etc_gym.plants import get_plant

    plant = get_plant(name)
    scenarios = plant_scenarios(plant)
    starts = evaluation_starts(plant, args.starts)

    def stale(path: Path, source: str | None) -> bool:
        """A result of another trigger file (the run folder changed) or of other starts."""
        saved = json.loads(path.read_text())
        return saved.get("trigger_file", source) != source or saved.get("starts") != starts.tolist()

    results: dict[str, dict[str, list[dict[str, Any]]]] = {}
    start = time.perf_counter()

    def run(family: str, seed: int | None, make: Any, source: str | None = None) -> None:
        trigger = None
        for scenario in scenarios:
            path = result_path(args, name, family, seed, scenario.name)
            if path.exists() and stale(path, source):
                path.unlink()  # evaluate again
            if not path.exists() and trigger is None:
                trigger = make()

            def compute(scenario: Any = scenario, trigger: Any = trigger) -> dict[str, Any]:
                return {**evaluate_one(trigger, scenario, plant, args.seed, starts), "trigger_file": source}

            value = cached(path, compute)
            results.setdefault(family, {}).setdefault(scenario.name, []).append(value)
            tag = family + ("" if seed is None else f" seed {seed}")
            cell = value.get("error") or f"{np.mean(value['episodes']['updates']):.1f} updates"
            print(f"  {name}: {tag} / {scenario.name}: {cell} ({value['wall_seconds']:.0f} s)", flush=True)

    families = [f for f in FAMILIES if f in args.families]
    paper = make_rule("sigma_sf", plant)
    for family in families:
        if family == ANALYTIC[0]:
            run(family, None, lambda: paper)
        elif family == ANALYTIC[1]:
            run(family, None, lambda: make_rule("greedy_certified", plant, rho=0.0))
        elif family == ANALYTIC[2]:
            run(family, None, lambda: make_rule("dynamic_sigma_sf", plant, lam=0.01, theta=1.0))
        elif family == ANALYTIC[3]:
            paper_nominal = result_path(args, name, ANALYTIC[0], None, "nominal")
            if paper_nominal.exists() and stale(paper_nominal, None):
                paper_nominal.unlink()
            nominal = cached(paper_nominal, lambda: evaluate_one(paper, scenarios[0], plant, args.seed, starts))
            period = nominal["inter_event_mean"]
            run(family, None, lambda period=period: make_rule("time_triggered", plant, period=period))
        else:
            for seed in args.seeds:
                folder = run_folder(args, name, VARIANTS[family], seed)
                best = folder / "best_trigger.zip"
                if not (folder / "trigger.zip").exists():
                    print(f"  {name}: {family} seed {seed}: not trained yet ({folder})", flush=True)
                    continue
                run(family, seed, lambda best=best: load_trigger(best, plant=plant), source=str(best))
    print(f"<!-- {name}: evaluation {time.perf_counter() - start:.0f} s -->", flush=True)
    return results


# -- statistics and tables ----------------------------------------------------------------------
def pooled(values: list[dict[str, Any]], metric: str) -> np.ndarray:
    return np.concatenate([np.asarray(v["episodes"][metric], float) for v in values if "episodes" in v] or [[]])


def ratio_ci(scenario: np.ndarray, nominal: np.ndarray, seed: int, n: int = 4000) -> tuple[float, float, float]:
    """``mean(scenario) / mean(nominal)`` and a paired bootstrap 95 % interval over the units."""
    keep = np.isfinite(scenario) & np.isfinite(nominal)
    s, b = scenario[keep], nominal[keep]
    if s.size == 0 or b.mean() <= 0:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, s.size, size=(n, s.size))
    with np.errstate(divide="ignore", invalid="ignore"):
        boot = s[idx].mean(axis=1) / b[idx].mean(axis=1)
    low, high = np.nanpercentile(boot, [2.5, 97.5])
    return float(s.mean() / b.mean()), float(low), float(high)


def summarize(results: dict[str, dict[str, list[dict[str, Any]]]], seed: int) -> dict[str, Any]:
    from etc_gym.evaluation.statistics import mean_ci

    summary: dict[str, Any] = {}
    for family, by_scenario in results.items():
        nominal = by_scenario.get("nominal", [])
        for scenario, values in by_scenario.items():
            cell: dict[str, Any] = {"seeds": len(values)}
            errors = [v["error"] for v in values if "error" in v]
            if errors:
                cell["error"] = errors[0]
            if any("episodes" in v for v in values):
                for metric in METRICS:
                    data = pooled(values, metric)
                    ci = mean_ci(data, seed=seed)
                    cell[metric] = {"mean": ci.mean, "low": ci.low, "high": ci.high, "n": ci.n}
                    base = pooled(nominal, metric)
                    if base.size == data.size:
                        r, lo, hi = ratio_ci(data, base, seed)
                        cell[metric].update(ratio=r, ratio_low=lo, ratio_high=hi)
                good = [v for v in values if "episodes" in v]
                cell["breaches_avoidable"] = sum(v["breaches_avoidable"] for v in good)
                cell["breaches_unavoidable"] = sum(v["breaches_unavoidable"] for v in good)
                cell["failures"] = sum(v["failures"] for v in good)
                cell["episodes"] = sum(len(v["episodes"]["updates"]) for v in good)
            summary.setdefault(family, {})[scenario] = cell
    return summary


def _fmt(value: float, spec: str) -> str:
    return "-" if not math.isfinite(value) else f"{value:{spec}}"


def _cell(stat: dict[str, Any] | None, spec: str, ratio: bool = False) -> str:
    keys = ("ratio", "ratio_low", "ratio_high") if ratio else ("mean", "low", "high")
    if not stat or not math.isfinite(stat.get(keys[0], math.nan)):
        return "-"
    mean, low, high = (stat[k] for k in keys)
    return f"{_fmt(mean, spec)} [{_fmt(low, spec)}, {_fmt(high, spec)}]"


def table_lines(name: str, summary: dict[str, Any]) -> list[str]:
    """Two Markdown tables: the values, and the degradation (ratios to the same trigger's nominal)."""
    values = [
        f"**{name}**: means [95 % bootstrap interval] over the starts (PPO: the starts of every seed, pooled)",
        "",
        "| trigger | scenario | seeds | updates | D | J | ultimate bound | breaches avoidable / unavoidable | failures |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    ratios = [
        f"**{name}**: degradation, mean(scenario) / mean(nominal) of the same trigger [paired bootstrap 95 %]",
        "",
        "| trigger | scenario | updates | D | J | ultimate bound |",
        "|---|---|---|---|---|---|",
    ]
    for family in FAMILIES:
        for scenario, cell in summary.get(family, {}).items():
            if "episodes" not in cell:
                error = cell.get("error", "-").split(": the ")[0]  # the exception and its first clause
                values.append(f"| {family} | {scenario} | {cell['seeds']} | refused by the env: {error} | | | | | |")
                continue
            values.append(
                "| "
                + " | ".join(
                    [
                        family,
                        scenario,
                        str(cell["seeds"]),
                        _cell(cell["updates"], ".1f"),
                        _cell(cell["deviation"], ".2g"),
                        _cell(cell["cost"], ".3g"),
                        _cell(cell["ultimate_bound"], ".2g"),
                        f"{cell['breaches_avoidable']} / {cell['breaches_unavoidable']}",
                        f"{cell['failures']}/{cell['episodes']}",
                    ]
                )
                + " |"
            )
            if scenario != "nominal":
                ratios.append(
                    f"| {family} | {scenario} | "
                    + " | ".join(_cell(cell[m], ".3g", ratio=True) for m in METRICS)
                    + " |"
                )
    return [*values, "", *ratios]


def worst_scenarios(summaries: dict[str, dict[str, Any]]) -> list[str]:
    """Per plant and PPO family: the scenario with the largest J and D degradation, and failures."""
    lines = []
    for name, summary in summaries.items():
        for family in (PPO_NOMINAL, PPO_ROBUST):
            cells = {s: c for s, c in summary.get(family, {}).items() if s != "nominal" and "cost" in c}
            if not cells:
                continue
            for metric, label in (("cost", "J"), ("deviation", "D")):
                s, c = max(cells.items(), key=lambda kv: np.nan_to_num(kv[1][metric].get("ratio", math.nan), nan=-1))
                stat = c[metric]
                lines.append(
                    f"- {name}, {family}: largest {label} degradation under **{s}**: x{stat.get('ratio', math.nan):.3g} "
                    f"[{stat.get('ratio_low', math.nan):.3g}, {stat.get('ratio_high', math.nan):.3g}] "
                    f"({label} {stat['mean']:.3g} vs nominal {summary[family]['nominal'][metric]['mean']:.3g}); "
                    f"failures {c['failures']}/{c['episodes']}"
                )
    return lines


def plot(path: Path, summaries: dict[str, dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from etc_gym.atomic import atomic_savefig

    fig, axes = plt.subplots(3, len(summaries), figsize=(5.5 * len(summaries), 11), squeeze=False)
    for col, (name, summary) in enumerate(summaries.items()):
        scenarios = [s for s in next(iter(summary.values())) if s != "nominal"]
        families = [f for f in FAMILIES if f in summary]
        width = 0.8 / max(len(families), 1)
        panels = (("updates", "updates / nominal"), ("cost", "J / J nominal"), ("deviation", "D / D nominal"))
        for row, (metric, label) in enumerate(panels):
            ax = axes[row][col]
            for k, family in enumerate(families):
                xs, ys, err = [], [], [[], []]
                for j, s in enumerate(scenarios):
                    stat = summary[family].get(s, {}).get(metric)
                    if not stat or not math.isfinite(stat.get("ratio", math.nan)):
                        continue
                    xs.append(j + (k - len(families) / 2 + 0.5) * width)
                    ys.append(stat["ratio"])
                    err[0].append(max(stat["ratio"] - stat["ratio_low"], 0))
                    err[1].append(max(stat["ratio_high"] - stat["ratio"], 0))
                ax.bar(xs, ys, width, yerr=err, label=family, capsize=2)
            ax.axhline(1.0, color="k", lw=0.8)
            ax.set_yscale("log")
            ax.set_xticks(range(len(scenarios)), scenarios, rotation=30, fontsize=8)
            ax.set_ylabel(label)
            ax.set_title(f"{name}: {label}")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)
    from etc_gym.atomic import atomic_write_text

    start = time.perf_counter()
    infos = train_missing(args)
    if args.train_only:
        return 0
    summaries: dict[str, dict[str, Any]] = {}
    lines: list[str] = []
    for name in args.plants:
        plant_start = time.perf_counter()
        summary = summarize(evaluate_plant(args, name), args.seed)
        summaries[name] = summary
        plant_lines = table_lines(name, summary)
        atomic_write_text(Path(args.out) / name / "table.md", "\n".join(plant_lines) + "\n")
        lines += [*plant_lines, "", f"<!-- {name}: {time.perf_counter() - plant_start:.0f} s -->", ""]
    lines += ["Where the learned triggers degrade most:", "", *worst_scenarios(summaries), ""]
    walls = {k: v.get("wall_seconds") for k, v in infos.items()}
    lines += [
        f"Training wall times (s): {json.dumps(walls)}",
        f"Total wall time of this command: {time.perf_counter() - start:.0f} s",
    ]
    out = Path(args.out)
    atomic_write_text(out / "robustness.md", "\n".join(lines) + "\n")
    atomic_write_text(out / "robustness.json", json.dumps({"summaries": summaries, "training": infos}, indent=1))
    plot(out / "robustness.png", summaries)
    print("\n".join(lines))
    print(f"wrote {out / 'robustness.md'}, {out / 'robustness.json'}, {out / 'robustness.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
