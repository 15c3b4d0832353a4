"""``etc-gym train`` (also ``python train.py``): train a PPO trigger (and the event-level trigger beside
it), then compare it with the analytic rules (:mod:`etc_gym.cli.report`)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from etc_gym.atomic import check_output_folder
from etc_gym.cli.common import SUBCOMMANDS, named_folder, signal_name
from etc_gym.cli.report import compare_and_report
from etc_gym.errors import EtcGymError

__all__ = ["Args", "parse_train_args", "run_folder", "train_main"]


@dataclass
class Args:
    """Options of the training command (``python train.py [options]``)."""

    plant: str = "example1"
    """plant to train on (example1, example2, mip)"""
    timesteps: int | None = None
    """training steps (default: the plant's hyperparameter file)"""
    seed: int = 0
    """training seed"""
    update_cost: float | None = None
    """reward cost of one control update (default: the plant's hyperparameter file)"""
    n_envs: int | None = None
    """parallel training environments (default: the plant's hyperparameter file)"""
    out: str | None = None
    """run folder (default: runs/<plant>_seed<seed>)"""
    resume: bool = False
    """continue the run in the run folder from its last checkpoint"""
    tensorboard: bool = False
    """write TensorBoard logs (if tensorboard is installed)"""
    sweep_baselines: bool = True
    """add the paper's rule over sigma and time-triggered control over periods to the Pareto plot"""
    certified: bool = True
    """print the certified comparison (shield, greedy and dynamic rules, certified period)"""
    shield_rho: float | None = None
    """train behind the shield with this rho (default: unshielded training)"""
    scenarios: tuple[str, ...] | None = None
    """robust training: each episode under one of these named scenarios, drawn at random with a random
    magnitude (("robust",): every named scenario of the plant); None: nominal training"""
    scenario_scale: float | None = None
    """with scenarios: the largest training magnitude as a multiple of the named one (default 1)"""
    progress: bool = True
    """show progress bars"""
    allow_pickle: bool = False
    """with resume: accept an old-format checkpoint (unpickles it; only for run folders you trust)"""
    event_timesteps: int | None = None
    """decisions of the event-level trigger trained beside (in <run folder>/events; default: the
    plant's event-level hyperparameters; 0: none); learned from a planner: its PPO fine-tuning's"""
    decisions: str = "both"
    """which triggers: "check" (deciding at every check instant), "event" (once per update, in the
    run folder itself) or "both" (the event-level one in <run folder>/events)"""
    imitate: str = "auto"
    """the event-level trigger learns from this planner first ("planner": the plant's expert, or a rule
    name such as robust_planner, certified_planner; "none": PPO alone; "auto": the plant's expert where
    its module declares imitation settings)"""
    imitation_episodes: int | None = None
    """expert episodes of learning from a planner (default: the plant's imitation settings)"""


def parse_train_args(argv: list[str], prog: str = "etc-gym train") -> Args:
    """The training options (``etc-gym train`` / ``python train.py``)."""
    from etc_gym.experiments.options import add_scenario_options

    parser = argparse.ArgumentParser(
        prog=prog,
        description="Train a PPO trigger, then compare it with the analytic rules.",
        epilog=f"other commands: {', '.join(SUBCOMMANDS[1:])} ({prog.split()[0]} --help lists them); each has --help",
    )
    parser.add_argument("--plant", default=Args.plant, help="plant name (example1, example2, mip)")
    parser.add_argument(
        "--timesteps", type=_step_count(1), default=None, help="training steps (plant default if omitted)"
    )
    parser.add_argument("--seed", type=int, default=Args.seed, help="training seed")
    parser.add_argument("--update-cost", type=float, default=None, help="reward cost of one update")
    parser.add_argument("--n-envs", type=int, default=None, help="parallel training environments")
    parser.add_argument("--out", default=None, help="run folder (default runs/<plant>_seed<seed>)")
    parser.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    parser.add_argument("--tensorboard", action="store_true", help="TensorBoard logs (needs tensorboard)")
    parser.add_argument("--no-sweep", dest="sweep_baselines", action="store_false", help="no sigma/period sweep")
    parser.add_argument(
        "--no-certified", dest="certified", action="store_false", help="no certified comparison (shield, frontier)"
    )
    parser.add_argument(
        "--shield-rho", type=float, default=None, help="train behind the shield with this rho in [0, 1)"
    )
    add_scenario_options(parser, what="robust training", of="the plant")
    parser.add_argument(
        "--scenario-scale",
        type=float,
        default=None,
        help="with --scenarios/--robust: the largest training magnitude as a multiple of the named one (default 1)",
    )
    parser.add_argument(
        "--event-timesteps",
        type=_step_count(0),
        default=None,
        help="decisions of the event-level trigger (one decision per update, behind the shield) trained "
        "beside the per-check one in <run folder>/events (default: the plant's file; 0: none)",
    )
    parser.add_argument(
        "--decisions",
        choices=("check", "event", "both"),
        default=Args.decisions,
        help="train the trigger deciding at every check instant, the event-level one (one decision per update, "
        "in the run folder itself), or both (the event-level one in <run folder>/events; the default)",
    )
    parser.add_argument(
        "--imitate",
        default=Args.imitate,
        help="the event-level trigger learns from a planner first, then PPO fine-tunes it: 'planner' (the "
        "plant's expert), a rule name (robust_planner, certified_planner), 'none' (PPO alone), or 'auto' "
        "(the default: the plant's expert where its module declares imitation settings)",
    )
    parser.add_argument(
        "--imitation-episodes",
        type=_step_count(1),
        default=None,
        help="expert episodes of learning from a planner (default: the plant's imitation settings)",
    )
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    parser.add_argument(
        "--allow-pickle",
        action="store_true",
        help="with --resume: accept a checkpoint of the old format, which holds pickled data; "
        "ONLY for run folders you trust (unpickling runs any code the file carries)",
    )
    values = vars(parser.parse_args(argv))
    if values["scenarios"] is not None:
        values["scenarios"] = tuple(values["scenarios"])
    if values["scenario_scale"] is not None and values["scenarios"] is None and not values["resume"]:
        parser.error("--scenario-scale needs --scenarios or --robust")
    return Args(**values)


def _step_count(minimum: int) -> Callable[[str], int]:
    """An ``argparse`` type: a whole number of steps from ``minimum`` to the largest training budget."""

    def parse(text: str) -> int:
        from etc_gym.agents.hyperparams.base import MAX_TIMESTEPS
        from etc_gym.checks import integer, short_repr

        try:
            value = int(text) if len(text) <= 40 else None
        except ValueError:
            value = None
        try:
            return integer(value, "steps", minimum=minimum, maximum=MAX_TIMESTEPS)
        except EtcGymError:
            raise argparse.ArgumentTypeError(
                f"a whole number of steps from {minimum} to {MAX_TIMESTEPS:.0e}, got {short_repr(text, 60)}"
            ) from None

    return parse


def run_folder(args: Args) -> Path:
    """The run folder: ``--out`` or ``runs/<plant>_seed<seed>``.

    :raises UsageError: an empty ``--out``.
    """
    if args.out is not None:
        return named_folder(args.out, "--out")
    return Path("runs") / f"{args.plant}_seed{args.seed}"


def _resume_command(plant: str, out_dir: Path, allow_pickle: bool) -> str:
    """The command that continues (or finishes) the run in ``out_dir``."""
    extra = " --allow-pickle" if allow_pickle else ""
    return f"etc-gym train --resume --plant {plant} --out {out_dir}{extra}"


def _interruption_note(stage: str, signum: int | None, out_dir: Path, args: Args) -> str:
    """What an interruption of ``etc-gym train`` kept, and the command that continues the run."""
    from etc_gym.agents.training import CHECKPOINT_FILE

    name = signal_name(signum)
    checkpoint = out_dir / CHECKPOINT_FILE
    if not checkpoint.exists():
        return f"interrupted ({name}) before the first checkpoint: nothing to resume; start the run again"
    resume = _resume_command(args.plant, out_dir, args.allow_pickle)
    if stage == "comparison":
        return (
            f"interrupted ({name}) during the comparison: training is complete and saved in {checkpoint}; "
            f"write the comparison with: {resume}"
        )
    return f"interrupted ({name}) {stage}; the last checkpoint is {checkpoint}; continue with: {resume}"


def train_main(argv: list[str], prog: str = "etc-gym train") -> int:
    """``etc-gym train``: train, then compare with the analytic rules.

    The run folder is locked from the start of training to the last file of the comparison
    (nothing is created before every setting is checked).  Ctrl-C or SIGTERM at any moment: a
    message, the last good checkpoint kept, the command that continues the run, exit 130 / 143.
    """
    from etc_gym.interrupts import check_interrupt, exit_code
    from etc_gym.locks import LOCK_NAME, FolderLock

    args = parse_train_args(argv, prog)
    from etc_gym.agents import hyperparams_for, load_trigger, train_trigger
    from etc_gym.agents.hyperparams import EVENT_HYPERPARAMS
    from etc_gym.agents.imitation import imitation_plan, train_imitation
    from etc_gym.agents.train_settings import Resume, TrainReporting, TrainSettings
    from etc_gym.agents.training import check_train_settings
    from etc_gym.experiments.plots import plot_learning_curve
    from etc_gym.plants import get_plant

    plant = get_plant(args.plant)  # an unknown plant fails here, with the list of known ones
    out_dir = run_folder(args)
    # A new run replaces the folder's files: the folder must be new, empty or an etc-gym run folder (its lock
    # file).  --resume continues the checkpoint in it, which is vetted whole before any work.
    check_output_folder(out_dir, written_by=None if args.resume else LOCK_NAME)
    hp = hyperparams_for(plant)
    per_check = args.decisions != "event"
    event_dir = out_dir / "events" if per_check else out_dir
    imitation = None  # (--event-timesteps 0: no event-level stage beside the per-check one)
    if args.event_timesteps != 0 or args.decisions == "event":
        imitation = imitation_plan(plant, args.imitate, args.imitation_episodes, args.event_timesteps)
    events_stage = args.decisions == "event" or (
        args.decisions == "both"
        and args.event_timesteps != 0
        and (args.event_timesteps is not None or plant.name in EVENT_HYPERPARAMS or imitation is not None)
    )
    # Both stages' settings (a checkpoint to resume included) before the first file: a bad event-level
    # setting is refused before the per-check trigger is trained.
    settings = TrainSettings(
        total_timesteps=args.timesteps,
        update_cost=args.update_cost,
        n_envs=args.n_envs,
        shield_rho=args.shield_rho,
        train_scenarios=args.scenarios,
        train_scenario_scale=args.scenario_scale,
    )
    resume = Resume(allow_pickle=args.allow_pickle) if args.resume else False
    if per_check:
        check_train_settings(plant, out_dir, seed=args.seed, settings=settings, resume=resume)
    event_resume = args.resume and (event_dir / "checkpoint.zip").exists()
    event_run: dict = {}
    if events_stage:
        event_run = dict(
            seed=args.seed,
            settings=TrainSettings(
                hyperparams=hyperparams_for(plant, "event") if imitation is None else imitation.ppo,
                total_timesteps=None if imitation is not None else args.event_timesteps,
            ),
            resume=event_resume,
        )
        check_train_settings(plant, event_dir, **event_run)
    start = time.perf_counter()
    # One lock over every folder the command writes, for the whole command: the run folder and, when an
    # event-level trigger is trained beside, its folder (a second run on X/events is refused from the start).
    lock = FolderLock(out_dir, "training run")
    event_lock = FolderLock(event_dir, "training run (event-level stage)") if events_stage and per_check else None
    stage = "during training"
    try:
        lock.__enter__()
        if event_lock is not None:
            event_lock.__enter__()
        trigger = None
        if per_check:
            result = train_trigger(
                plant,
                out_dir=out_dir,
                seed=args.seed,
                settings=settings,
                resume=resume,
                report=TrainReporting(progress_bar=args.progress, tensorboard=args.tensorboard),
                folder_lock=lock,
            )
            if result.interrupted:
                note = _interruption_note(f"at step {result.timesteps}", result.interrupt_signal, out_dir, args)
                print(note, file=sys.stderr)
                return exit_code(result.interrupt_signal)
            print(
                f"trained {result.timesteps} steps in {result.train_seconds:.0f} s (this session "
                f"{time.perf_counter() - start:.0f} s); best trigger: {result.best_path}",
                flush=True,
            )
            if result.curve:
                plot_learning_curve(out_dir / "learning_curve.png", result.curve, args.plant)
            trigger = result.trigger(best=True, plant=plant)
        event_trigger = None
        event_label = "event-level ppo + shield"
        if events_stage:
            stage = "during the event-level training"
            check_interrupt()
            started = time.perf_counter()
            folder = event_lock or lock
            if imitation is not None:
                learned = train_imitation(
                    plant, event_dir, seed=args.seed, settings=imitation, progress=args.progress,
                    folder_lock=folder, resume=event_resume,
                )  # fmt: skip
                interrupted, signum, best = learned.interrupted, learned.interrupt_signal, learned.best_path
                what = (
                    f"from {imitation.expert}: {learned.expert_episodes} expert episodes, {learned.decisions} decisions"
                )
                event_label = "event-level ppo from planner + shield"
            else:
                events = train_trigger(
                    plant,
                    out_dir=event_dir,
                    report=TrainReporting(progress_bar=args.progress),
                    folder_lock=folder,
                    **event_run,
                )
                interrupted, signum, best = events.interrupted, events.interrupt_signal, events.best_path
                what = f"{events.timesteps} decisions in {events.train_seconds:.0f} s"
            if interrupted:
                print(_interruption_note("during the event-level training", signum, out_dir, args), file=sys.stderr)
                return exit_code(signum)
            print(
                f"trained the event-level trigger ({what}; this session {time.perf_counter() - started:.0f} s); "
                f"best: {best}",
                flush=True,
            )
            event_trigger = load_trigger(best, plant=plant)
        stage = "comparison"
        check_interrupt()
        compare_and_report(
            trigger if trigger is not None else event_trigger,  # type: ignore[arg-type]
            plant,
            out_dir,
            hp.n_test_states,
            args.sweep_baselines,
            args.progress,
            certified=args.certified,
            event_trigger=event_trigger if trigger is not None else None,
            event_label=event_label,
        )
    except KeyboardInterrupt as exc:
        print(file=sys.stderr)
        print(_interruption_note(stage, getattr(exc, "signum", None), out_dir, args), file=sys.stderr)
        return exit_code(exc)
    finally:
        if event_lock is not None:
            event_lock.release()
        lock.release()
    return 0
