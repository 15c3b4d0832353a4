"""Learned event-level triggers that learn from the planner: the ablation, paired against the planner rows.

For one plant and each training seed, the event-level trigger is trained in several ways (the
*variants*), each in its own folder ``<out>/<plant>/<variant>_seed<s>`` (a folder with a
``best_trigger.zip`` and ``bench.json`` is reused, so the script can be stopped and run again):

* ``ppo_log``: PPO from scratch on today's grid (the plant's event-level hyperparameters: 16
  log-spaced fractions of the certified hold, the lookahead features);
* ``ppo_edge``: PPO from scratch on the new grid and features of the plant's imitation settings
  (40 holds dense at the certified hold's end, the certified-hold feature, the refinement), with
  the from-scratch step sizes of the event-level hyperparameters;
* ``bc``: behaviour cloning of the planner alone (:func:`etc_gym.agents.imitation.train_imitation`
  with ``finetune=False``);
* ``bc_ppo``: cloning, then PPO fine-tuning behind the shield (the plant's imitation settings);
* ``dagger_ppo``: cloning, ``--dagger-rounds`` rounds of DAgger (the clone's own episodes labelled
  by the planner), then PPO.

The expert data of a seed are generated once (cached under ``<out>/<plant>/expert``, shared by the
imitation variants of that seed) and their seconds recorded.  Every best trigger, and the
seed-independent planner rows (``robust_planner``: the limit; ``certified_planner``;
``greedy_certified`` at rho = 0), are evaluated with strict breach counting
(:func:`etc_gym.evaluation.certificate.evaluate_certified`, rho = 0) from two sets of held-out
starts never used in training: ``in`` (the reference set plus draws of the training distribution,
20 in all) and ``out`` (draws scaled by 2, inside the domain: ``certified_ppo.ood_initial_states``).
The verdicts are paired: ratios of mean updates and differences of mean D with 95 % intervals of a
bootstrap over training seeds and the shared starts
(:func:`etc_gym.evaluation.statistics.paired_seeds_starts_ci`); the last column is the mean
per-start ratio to the robust planner's updates (``mean_ratio``: on starts as uneven as Example 2's,
where one start needs ten times the others' updates, the ratio of means is that start's).

With ``--robustness EPS ...`` every row is also evaluated from 8 perturbed copies of every start at
each relative size ``EPS`` and with 2 RK4 substeps per check
(:func:`etc_gym.evaluation.robustness.check_robustness`; cached per row, set and size): updates,
avoidable breaches and failures, a row that breaches or fails flagged, as in the certified tables'
robustness column.

The cost per decision (:func:`etc_gym.evaluation.cost.decision_cost`) of every row is measured side
by side in one run, one episode at a time (a deployed trigger decides for one plant), from the
first ``--cost-starts`` ``in`` starts: a hold trigger's decision is its ``choose_holds`` (the
planner's search; the learned trigger's features, network and refinement), its shield's test at
each check instant is reported apart; the greedy rule decides at every check instant.

    python benchmarks/imitation.py --plant example1 --seeds 0 1 2 --variants bc bc_ppo dagger_ppo

Writes ``<out>/<plant>/imitation.json`` and ``<out>/<plant>/table.txt``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for path in (ROOT, ROOT / "benchmarks"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from etc_gym.atomic import atomic_write_text  # noqa: E402 - after the path set-up

VARIANTS = ("ppo_log", "ppo_edge", "bc", "bc_ppo", "dagger_ppo")
REFERENCES = {
    "robust_planner (limit)": ("robust_planner", {}),
    "certified_planner": ("certified_planner", {}),
    "greedy_certified (rho=0)": ("greedy_certified", {}),
}
LIMIT, PLANNER, GREEDY = REFERENCES


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--plant", default="example1")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=["bc", "bc_ppo", "dagger_ppo"])
    parser.add_argument("--episodes", type=int, default=None, help="expert episodes (default: the plant's settings)")
    parser.add_argument("--finetune-timesteps", type=int, default=None, help="PPO fine-tuning decisions")
    parser.add_argument("--scratch-timesteps", type=int, default=None, help="decisions of the from-scratch PPO runs")
    parser.add_argument("--dagger-rounds", type=int, default=2)
    parser.add_argument("--dagger-episodes", type=int, default=50)
    parser.add_argument("--in-starts", type=int, default=20)
    parser.add_argument("--ood-starts", type=int, default=20)
    parser.add_argument("--ood-scale", type=float, default=2.0)
    parser.add_argument("--cost-starts", type=int, default=5, help="starts of the cost measurement")
    parser.add_argument("--boot", type=int, default=4999, help="bootstrap resamples")
    parser.add_argument("--out", default="runs/benchmark_imitation")
    parser.add_argument(
        "--ppo",
        default="{}",
        help="JSON object of learner settings (PPOHyperparams fields: hold grid, features, refine) for every variant",
    )
    parser.add_argument("--tag", default="", help="suffix of the run folders (a variant of the settings)")
    parser.add_argument(
        "--skip-planner",
        action="store_true",
        help="leave out the certified_planner row (on the MIP it plans for about 0.4 s per decision: "
        "hours for the 40 evaluation episodes); its ratio column shows '-'",
    )
    parser.add_argument(
        "--robustness",
        nargs="*",
        type=float,
        default=[],
        metavar="EPS",
        help="also check every row from 8 perturbed copies per start at each EPS and with 2 substeps "
        "(etc_gym.evaluation.robustness.check_robustness; e.g. --robustness 1e-6 1e-9)",
    )
    parser.add_argument("--train-only", action="store_true")
    parser.add_argument(
        "--existing-only", action="store_true", help="train nothing: report the runs of these seeds already trained"
    )
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    return parser.parse_args(argv)


def starts(plant: Any, args: argparse.Namespace) -> dict[str, np.ndarray]:
    from certified_ppo import ood_initial_states

    from etc_gym.agents.training import comparison_initial_states

    reference = plant.initial_set("reference").reshape(-1, plant.n)
    inside = comparison_initial_states(plant, max(0, args.in_starts - reference.shape[0]))[: args.in_starts]
    return {"in": inside, "out": ood_initial_states(plant, args.ood_starts, args.ood_scale, 0)}


def imitation_settings(plant: Any, variant: str, args: argparse.Namespace) -> Any:
    from etc_gym.agents.hyperparams import imitation_settings_for

    ppo = json.loads(args.ppo)
    if args.finetune_timesteps is not None:
        ppo["total_timesteps"] = args.finetune_timesteps
    settings = imitation_settings_for(plant).with_overrides(episodes=args.episodes, ppo=ppo or None)
    if variant == "bc":
        return settings.with_overrides(finetune=False)
    if variant == "dagger_ppo":
        return settings.with_overrides(dagger_rounds=args.dagger_rounds, dagger_episodes=args.dagger_episodes)
    return settings


def scratch_hyperparams(plant: Any, variant: str, args: argparse.Namespace) -> Any:
    from etc_gym.agents.hyperparams import hyperparams_for, imitation_settings_for

    event = hyperparams_for(plant, "event")
    if variant == "ppo_log":
        hp = event
    else:  # the new grid and features, PPO's from-scratch step sizes
        grid = imitation_settings_for(plant).ppo.with_overrides(**json.loads(args.ppo))
        hp = event.with_overrides(
            hold_mode="fraction",
            hold_grid=grid.hold_grid,
            hold_count=grid.hold_count,
            refine=grid.refine,
            certified_feature=grid.certified_feature,
            lookahead=grid.lookahead,
        )
    return hp.with_overrides(total_timesteps=args.scratch_timesteps)


def train(plant: Any, variant: str, seed: int, args: argparse.Namespace, plant_dir: Path) -> dict[str, Any]:
    """Train one variant for one seed (or reuse its folder): the best trigger's path and the seconds."""
    run_dir = plant_dir / f"{variant}{args.tag}_seed{seed}"
    record = run_dir / "bench.json"
    if record.exists() and (run_dir / "best_trigger.zip").exists():
        return json.loads(record.read_text())
    began = time.perf_counter()
    if variant.startswith("ppo_"):
        from etc_gym.agents.train_settings import TrainReporting, TrainSettings
        from etc_gym.agents.training import train_trigger

        result = train_trigger(
            plant,
            out_dir=run_dir,
            seed=seed,
            settings=TrainSettings(hyperparams=scratch_hyperparams(plant, variant, args)),
            resume=(run_dir / "checkpoint.zip").exists(),
            report=TrainReporting(progress_bar=args.progress),
        )
        if result.interrupted:
            raise KeyboardInterrupt
        info = {"train_seconds": result.train_seconds, "timesteps": result.timesteps, "expert_seconds": 0.0}
    else:
        from etc_gym.agents.imitation import train_imitation

        result = train_imitation(
            plant,
            run_dir,
            seed=seed,
            settings=imitation_settings(plant, variant, args),
            progress=args.progress,
            expert_dir=plant_dir / "expert",
            resume=(run_dir / "checkpoint.zip").exists(),
        )
        if result.interrupted:
            raise KeyboardInterrupt
        summary = json.loads((run_dir / "imitation.json").read_text())
        seconds = summary["seconds"]
        info = {
            "expert_seconds": seconds["expert"],
            "cloning_seconds": seconds["cloning"],
            "dagger_seconds": seconds["dagger"],
            "finetune_seconds": seconds.get("finetune", 0.0),
            "train_seconds": seconds["cloning"] + seconds["dagger"] + seconds.get("finetune", 0.0),
            "decisions": summary["decisions"],
            "fits": summary["fits"],
        }
    info.update(variant=variant, seed=seed, best=str(run_dir / "best_trigger.zip"), wall=time.perf_counter() - began)
    atomic_write_text(record, json.dumps(info, indent=1, default=float))
    return info


def evaluate_rows(trigger: Any, plant: Any, sets: dict[str, np.ndarray]) -> dict[str, dict[str, list[float]]]:
    from etc_gym.evaluation.certificate import evaluate_certified

    out = {}
    for name, states in sets.items():
        result = evaluate_certified(trigger, states, rho=0.0, plant=plant)
        out[name] = {
            "updates": [float(e.updates) for e in result.episodes],
            "deviation": [float(e.deviation) for e in result.episodes],
            "breaches_avoidable": [float(e.breaches_avoidable or 0) for e in result.episodes],
            "failed": [float(e.failed) for e in result.episodes],
        }
    return out


def cached(path: Path, make: Any) -> Any:
    if path.exists():
        return json.loads(path.read_text())
    value = make()
    atomic_write_text(path, json.dumps(value, default=float))
    return value


def robustness_rows(
    plant: Any, sets: dict[str, np.ndarray], makers: dict[str, list[tuple[Path, Any]]], sizes: list[float], key: str
) -> dict[str, dict[str, dict[str, Any]]]:
    """Every row's :func:`~etc_gym.evaluation.robustness.check_robustness` summary per set and
    perturbation size, pooled over its seeds (``makers``: per row, a cache folder and a maker of
    the trigger for each seed)."""
    from etc_gym.evaluation.robustness import Perturbation, check_robustness

    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name, seeds in makers.items():
        for set_name, states in sets.items():
            for eps in sizes:
                summaries = [
                    cached(  # one file per row (the reference rows share a folder), set and size
                        folder / f"robustness_{name.split()[0]}_{set_name}_{eps:g}_{key}.json",
                        lambda m=make, x=states, e=eps: check_robustness(
                            m(), plant, x, perturbation=Perturbation(eps=e)
                        ).summary(),
                    )
                    for folder, make in seeds
                ]
                out.setdefault(name, {})[f"{set_name} {eps:g}"] = {
                    "seeds": len(summaries),
                    "perturbed_updates": float(np.mean([s["perturbed"]["updates_mean"] for s in summaries])),
                    "spread_max": max(s["perturbed"]["updates_spread_max"] for s in summaries),
                    "perturbed_avoidable": sum(s["perturbed"]["breaches_avoidable"] for s in summaries),
                    "perturbed_failures": sum(s["perturbed"]["failures"] for s in summaries),
                    "perturbed_episodes": sum(s["perturbed"]["episodes"] for s in summaries),
                    "finer_updates": float(np.mean([s["finer"]["updates_mean"] for s in summaries])),
                    "finer_avoidable": sum(s["finer"]["breaches_avoidable"] for s in summaries),
                    "finer_failures": sum(s["finer"]["failures"] for s in summaries),
                    "finer_episodes": sum(s["finer"]["episodes"] for s in summaries),
                    "flagged": sum(bool(s["flagged"]) for s in summaries),
                }
    return out


def robustness_lines(robust: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """The robustness table: per row, set and perturbation size."""
    lines = [
        "\nrobustness (8 perturbed copies per start at eps, and 2 RK4 substeps; strict counting): updates, the "
        "largest spread of a start's copies, avoidable breaches, failures / episodes; flagged: seeds that breach or fail"
    ]
    lines.append(
        f"{'row':<26} {'set, eps':<10} {'seeds':>5} {'perturbed':>9} {'spread':>6} {'avoid.':>6} {'failed':>9} "
        f"{'2 substeps':>10} {'avoid.':>6} {'failed':>7} {'flagged':>7}"
    )
    for name, cells in robust.items():
        for cell_name, c in cells.items():
            lines.append(
                f"{name:<26} {cell_name:<10} {c['seeds']:>5} {c['perturbed_updates']:>9.2f} {c['spread_max']:>6d} "
                f"{c['perturbed_avoidable']:>6d} {c['perturbed_failures']:>4d}/{c['perturbed_episodes']:<4d} "
                f"{c['finer_updates']:>10.2f} {c['finer_avoidable']:>6d} {c['finer_failures']:>3d}/{c['finer_episodes']:<3d} "
                f"{c['flagged']:>7d}"
            )
    return lines


def measure_costs(plant: Any, triggers: dict[str, Any], states: np.ndarray) -> dict[str, dict[str, float]]:
    """Every trigger's cost per decision, side by side in one run (module docstring)."""
    from etc_gym.evaluation.cost import decision_cost

    costs = {}
    for name, trigger in triggers.items():
        decision_cost(trigger, states[:1], plant=plant)  # warm (compiled loops, caches)
        costs[name] = decision_cost(trigger, states, plant=plant).to_dict()
    return costs


def paired(a: list[list[float]], b: list[list[float]], statistic: str, boot: int) -> dict[str, float]:
    from etc_gym.evaluation.statistics import paired_seeds_starts_ci

    ci = paired_seeds_starts_ci(np.asarray(a), np.asarray(b), statistic=statistic, n_resamples=boot, seed=0)
    return {"mean": float(ci.mean), "low": float(ci.low), "high": float(ci.high)}


def _cell(ci: dict[str, float] | None, spec: str = ".3f") -> str:
    if ci is None:
        return "-"
    return f"{ci['mean']:{spec}} [{ci['low']:{spec}}, {ci['high']:{spec}}]"


def report(
    plant: Any, sets: dict[str, np.ndarray], rows: dict[str, Any], runs: dict[str, list[dict[str, Any]]],
    evals: dict[str, dict[int, Any]], costs: dict[str, Any], boot: int,
) -> tuple[dict[str, Any], str]:  # fmt: skip
    summary: dict[str, Any] = {"plant": plant.name, "sets": {k: v.tolist() for k, v in sets.items()}, "rows": {}}
    lines = []
    for set_name in sets:
        lines.append(f"\n{plant.name}, starts '{set_name}' ({len(sets[set_name])}), rho = 0, strict breach counting")
        lines.append(
            f"{'row':<26} {'seeds':>5} {'updates':>7} {'D':>8} {'avoid.':>6} "
            f"{'upd / robust_planner':>24} {'upd / certified_planner':>24} {'upd / greedy':>24} {'D - greedy':>30} "
            f"{'per start / robust_planner':>26}"
        )
        table = {name: [rows[name][set_name]] for name in REFERENCES if name in rows}
        table.update({v: [evals[v][s][set_name] for s in sorted(evals[v])] for v in evals if evals[v]})
        for name, per_seed in table.items():
            upd = [r["updates"] for r in per_seed]
            dev = [r["deviation"] for r in per_seed]
            entry = {
                "seeds": len(per_seed),
                "updates_mean": float(np.mean(upd)),
                "deviation_mean": float(np.mean(dev)),
                "breaches_avoidable": int(np.sum([r["breaches_avoidable"] for r in per_seed])),
                "failed": int(np.sum([r["failed"] for r in per_seed])),
            }
            for ref, key in ((LIMIT, "vs_limit"), (PLANNER, "vs_planner"), (GREEDY, "vs_greedy")):
                entry[key] = (
                    None
                    if name == ref or ref not in rows
                    else paired(upd, [rows[ref][set_name]["updates"]], "ratio_of_means", boot)
                )
            limit_upd = [rows[LIMIT][set_name]["updates"]]
            entry["vs_limit_per_start"] = None if name == LIMIT else paired(upd, limit_upd, "mean_ratio", boot)
            g_dev = [rows[GREEDY][set_name]["deviation"]]
            entry["d_minus_greedy"] = None if name == GREEDY else paired(dev, g_dev, "difference", boot)
            summary["rows"].setdefault(name, {})[set_name] = entry
            lines.append(
                f"{name:<26} {entry['seeds']:>5} {entry['updates_mean']:>7.2f} {entry['deviation_mean']:>8.4f} "
                f"{entry['breaches_avoidable']:>6d} {_cell(entry['vs_limit']):>24} {_cell(entry['vs_planner']):>24} "
                f"{_cell(entry['vs_greedy']):>24} {_cell(entry['d_minus_greedy'], '.4f'):>30} "
                f"{_cell(entry['vs_limit_per_start']):>26}"
            )
    lines.append("\ncost per decision (one episode at a time, one run; ms): decision, shield per check, all per update")
    for name, c in costs.items():
        lines.append(
            f"{name:<26} {c['seconds_per_decision'] * 1e3:>10.4f} {c['shield_seconds_per_check'] * 1e3:>10.5f} "
            f"{c['seconds_per_update'] * 1e3:>10.3f}"
        )
    lines.append("\ntraining (seconds per seed: expert data, cloning, DAgger, PPO)")
    for variant, infos in runs.items():
        for info in infos:
            lines.append(
                f"{variant:<12} seed {info['seed']}: expert {info.get('expert_seconds', 0):.0f} s, "
                f"cloning {info.get('cloning_seconds', 0):.0f} s, DAgger {info.get('dagger_seconds', 0):.0f} s, "
                f"PPO {info.get('finetune_seconds', info.get('train_seconds', 0)):.0f} s"
                + (f", {info['decisions']} labelled decisions" if "decisions" in info else "")
            )
    summary["costs"] = costs
    summary["runs"] = runs
    return summary, "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from etc_gym.agents import load_trigger
    from etc_gym.baselines import make_rule
    from etc_gym.plants import get_plant

    plant = get_plant(args.plant)
    plant_dir = Path(args.out) / plant.name
    plant_dir.mkdir(parents=True, exist_ok=True)
    sets = starts(plant, args)
    runs: dict[str, list[dict[str, Any]]] = {}
    for variant in args.variants:
        variant_name = variant + args.tag
        for seed in args.seeds:
            if args.existing_only and not (plant_dir / f"{variant_name}_seed{seed}" / "bench.json").exists():
                continue
            print(f"== {variant} seed {seed}", flush=True)
            runs.setdefault(variant_name, []).append(train(plant, variant, seed, args, plant_dir))
    if args.train_only:
        return 0
    key = f"{args.in_starts}-{args.ood_starts}-{args.ood_scale:g}"
    references = {name: ref for name, ref in REFERENCES.items() if not (args.skip_planner and name == PLANNER)}
    rows = {
        name: cached(plant_dir / f"reference_{rule}_{key}.json", lambda r=rule, s=kw: evaluate_rows(make_rule(r, plant, rho=0.0, **s), plant, sets))
        for name, (rule, kw) in references.items()
    }  # fmt: skip
    evals: dict[str, dict[int, Any]] = {}
    for variant, infos in runs.items():
        for info in infos:
            path = Path(info["best"]).parent / f"evaluation_{key}.json"
            evals.setdefault(variant, {})[info["seed"]] = cached(
                path, lambda p=info["best"]: evaluate_rows(load_trigger(p, plant=plant), plant, sets)
            )
    triggers = {name: make_rule(rule, plant, rho=0.0, **kw) for name, (rule, kw) in references.items()}
    for variant, infos in runs.items():
        triggers[f"{variant} (seed {infos[0]['seed']})"] = load_trigger(infos[0]["best"], plant=plant)
    costs = measure_costs(plant, triggers, sets["in"][: args.cost_starts])
    summary, text = report(plant, sets, rows, runs, evals, costs, args.boot)
    if args.robustness:
        makers: dict[str, list[tuple[Path, Any]]] = {
            name: [(plant_dir, lambda r=rule, s=kw: make_rule(r, plant, rho=0.0, **s))]
            for name, (rule, kw) in references.items()
        }
        for variant, infos in runs.items():
            makers[variant] = [
                (Path(i["best"]).parent, lambda p=i["best"]: load_trigger(p, plant=plant)) for i in infos
            ]
        robust = robustness_rows(plant, sets, makers, args.robustness, key)
        summary["robustness"] = robust
        text += "\n" + "\n".join(robustness_lines(robust))
    summary["command"] = " ".join(sys.argv)
    atomic_write_text(plant_dir / f"imitation{args.tag}.json", json.dumps(summary, indent=1, default=float))
    atomic_write_text(plant_dir / f"table{args.tag}.txt", text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
