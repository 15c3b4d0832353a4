"""``python train.py sweep`` / ``etc-gym sweep``: the command line over the sweep API."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from etc_gym import baselines
from etc_gym.atomic import OutputFolderError, check_output_folder
from etc_gym.errors import EtcGymError, InvalidInputError
from etc_gym.experiments.options import add_scenario_options
from etc_gym.experiments.sweep.backends import RAY_CONNECT_TIMEOUT_S, run_trials
from etc_gym.experiments.sweep.grid import CERTIFIED_RULES, expand_grid
from etc_gym.experiments.sweep.report import format_table, merge_records, plot_pareto, write_table
from etc_gym.experiments.sweep.trials import read_record, record_path
from etc_gym.interrupts import exit_code
from etc_gym.locks import LOCK_NAME
from etc_gym.messages import one_line
from etc_gym.plants.registry import get_plant

__all__ = ["add_sweep_arguments", "run_sweep", "main"]


def add_sweep_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the sweep options to ``parser`` (``train.py sweep`` and ``etc-gym sweep``)."""
    grid = parser.add_argument_group("grid")
    grid.add_argument("--plants", nargs="+", default=["example1"], help="plant names (default: example1)")
    grid.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="PPO training seeds (default: 0 1 2)")
    grid.add_argument(
        "--update-cost-factors",
        nargs="*",
        type=float,
        default=[0.3, 1.0, 3.0],
        help="PPO update costs as multiples of each plant's hyperparameter-file cost; the flag with no value: "
        "none (default: 0.3 1 3)",
    )
    grid.add_argument("--update-costs", nargs="*", type=float, default=[], help="absolute PPO update costs")
    grid.add_argument(
        "--timesteps", type=int, default=None, help="PPO training steps per trial (default: the plant's file)"
    )
    grid.add_argument(
        "--ppo-set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a PPO hyperparameter for every PPO trial, e.g. --ppo-set n_envs=4 (repeatable)",
    )
    add_scenario_options(grid, what="robust PPO training (part of the trial id)", of="each plant")
    grid.add_argument(
        "--rules",
        nargs="*",
        default=["sigma_sf"],
        help="analytic rules; the flag with no value: no analytic trials (default: sigma_sf)",
    )
    grid.add_argument(
        "--sigma-factors",
        nargs="*",
        type=float,
        default=[0.25, 0.5, 1.0, 2.0, 4.0],
        help="thresholds as multiples of each plant's reference sigma (the paper's for its plants; default: 0.25 0.5 1 2 4)",
    )
    grid.add_argument("--sigmas", nargs="*", type=float, default=[], help="absolute thresholds, for every plant")
    grid.add_argument(
        "--certified-rhos",
        nargs="*",
        type=float,
        default=[],
        help="certified trials (the rules of --certified-rules) at these rho in [0, 1) (default: none)",
    )
    grid.add_argument(
        "--certified-rules",
        nargs="+",
        choices=list(CERTIFIED_RULES),
        default=["greedy_certified"],
        help="with --certified-rhos: greedy_certified, certified_planner, robust_planner (the limit), "
        "exact_schedule (the open-loop schedule searched on the exact model from each evaluation start and "
        "replayed, a diagnostic; default: greedy_certified)",
    )
    grid.add_argument(
        "--decisions",
        choices=["check", "event"],
        default="check",
        help="PPO trials decide at every check instant (check) or once per update behind the shield (event: "
        "the plant's event-level hyperparameters; give --shield-rhos 0)",
    )
    grid.add_argument(
        "--shield-rhos",
        nargs="+",
        type=_shield_rho,
        default=[None],
        help="every PPO point once per entry: 'none' unshielded, a rho in [0, 1): trained and evaluated behind the "
        "Lyapunov shield (default: none)",
    )
    grid.add_argument(
        "--eval-states",
        type=int,
        default=10,
        help="random test states added to each plant's reference set for every evaluation (default: 10)",
    )
    grid.add_argument("--horizon", type=float, default=None, help="evaluation episode length in s (plant default)")
    grid.add_argument(
        "--eval-scenario",
        default=None,
        metavar="NAME",
        help="evaluate every trial under this named scenario (disturbed, noisy, mismatched, delayed, lossy; "
        "the plant's magnitudes, see etc_gym.envs.scenario.named_scenario); default: nominal",
    )
    run = parser.add_argument_group("execution")
    run.add_argument("--backend", choices=["local", "ray"], default="local", help="local processes or Ray Tune")
    run.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    run.add_argument("--address", default=None, help="Ray cluster address, e.g. auto or ray://head:10001")
    run.add_argument(
        "--ray-timeout",
        type=float,
        default=RAY_CONNECT_TIMEOUT_S,
        help=f"seconds to wait for the Ray cluster at a host:port --address (default: {RAY_CONNECT_TIMEOUT_S:g})",
    )
    run.add_argument("--cpus-per-trial", type=float, default=1.0, help="CPUs Ray reserves per trial (default: 1)")
    run.add_argument("--out", default="runs/sweep", help="sweep folder (default: runs/sweep)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--dry-run", action="store_true", help="list the trials (and whether done) and exit")
    return parser


def _shield_rho(text: str) -> float | None:
    """``"none"`` -> None, else a float (checked by the grid)."""
    if text.strip().lower() == "none":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a shield rho is 'none' or a number in [0, 1), got {text!r}") from None


def _parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["n_envs=4", "net_arch=[32, 32]"]`` -> ``{"n_envs": 4, "net_arch": [32, 32]}`` (JSON values, else text)."""
    overrides: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise InvalidInputError(f"--ppo-set takes NAME=VALUE, got {item!r}")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        overrides[name.strip()] = value
    return overrides


def run_sweep(args: argparse.Namespace) -> int:
    """Run the sweep described by parsed :func:`add_sweep_arguments` options; returns an exit code
    (0 when every trial is ``ok``, 1 when some failed, 2 on bad input)."""
    if args.backend != "ray" and args.address is not None:
        print("error: --address is only used with --backend ray", file=sys.stderr)
        return 2
    try:
        plants = [get_plant(name) for name in args.plants]  # names end here: unknown -> the known ones
        trials = expand_grid(
            plants=plants,
            seeds=args.seeds,
            update_costs=args.update_costs,
            update_cost_factors=args.update_cost_factors,
            hyperparams=_parse_overrides(args.ppo_set),
            rules=args.rules,
            sigma_factors=args.sigma_factors,
            sigmas=args.sigmas,
            timesteps=args.timesteps,
            eval_states=args.eval_states,
            horizon=args.horizon,
            certified_rhos=args.certified_rhos,
            certified_rules=args.certified_rules,
            decisions=args.decisions,
            shield_rhos=args.shield_rhos,
            scenarios=getattr(args, "scenarios", None),
            eval_scenario=args.eval_scenario,
        )
        _check_rules(args.rules)
    except EtcGymError as exc:
        print(f"error: {one_line(str(exc), limit=2000)}", file=sys.stderr)
        return 2
    if not args.out.strip():
        print(f"error: --out must name a folder, got {args.out!r}", file=sys.stderr)
        return 2
    out_dir = Path(args.out)
    if not args.dry_run:
        try:
            check_output_folder(out_dir, written_by=LOCK_NAME)
        except OutputFolderError as exc:
            print(f"error: {one_line(str(exc), limit=2000)}", file=sys.stderr)
            return 2
    print(f"sweep: {len(trials)} trials -> {out_dir.resolve()} (backend {args.backend})")
    if args.dry_run:
        for trial in trials:
            previous = read_record(record_path(out_dir, trial))
            print(f"{trial.trial_id}  {previous['status'] if previous else 'to run'}")
        return 0
    try:
        result = run_trials(
            trials,
            plants,
            out_dir,
            backend=args.backend,
            workers=args.workers,
            address=args.address,
            cpus_per_trial=args.cpus_per_trial,
            progress=not args.no_progress,
            connect_timeout=args.ray_timeout,
        )
    except EtcGymError as exc:  # bad input, a locked folder, Ray missing or unreachable
        print(f"error: {one_line(str(exc), limit=2000)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM under the command line
        done = sum(1 for t in trials if (read_record(record_path(out_dir, t)) or {}).get("status") == "ok")
        print(f"\ninterrupted: {done}/{len(trials)} trials done; run the same command to continue", file=sys.stderr)
        return exit_code(exc)
    rows = merge_records(result.records)
    csv_path, json_path = write_table(rows, out_dir)
    plots = plot_pareto(rows, out_dir) + plot_pareto(rows, out_dir, y_metric="deviation_mean", stem="pareto_D")
    print(format_table(rows))
    print(
        f"\n{len(result.ran)} trials run, {len(result.skipped)} skipped (already done), "
        f"{len(result.failed)} failed; wall time {result.wall_time_s:.1f} s"
    )
    for record in result.failed:
        print(f"  FAILED {record['trial_id']}: {record['error']}")
    print(f"table: {csv_path}, {json_path}")
    print("plots: " + ", ".join(str(p) for p in plots))
    return 1 if result.failed else 0


def _check_rules(rules: Sequence[str]) -> None:
    """Unknown rule names fail before any trial runs."""
    if not rules:
        return
    sweepable = sorted(name for name, cls in baselines.RULE_CLASSES.items() if issubclass(cls, baselines.ThresholdRule))
    certified = [r for r in rules if r in CERTIFIED_RULES]
    if certified:
        raise InvalidInputError(f"rules {certified} take a certificate rho, not a sigma: use --certified-rhos")
    unknown = [r for r in rules if r not in sweepable]
    if unknown:
        raise InvalidInputError(
            f"rules {unknown} cannot be swept over sigma; rules with a threshold sigma: {sweepable}"
        )


def main(argv: Sequence[str] | None = None, prog: str = "etc-gym sweep") -> int:
    """The sweep command line: parse ``argv`` and :func:`run_sweep`."""
    parser = add_sweep_arguments(argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0]))
    return run_sweep(parser.parse_args(argv))
