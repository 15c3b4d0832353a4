"""The command line of etc-gym: ``etc-gym train | evaluate | convert-trigger | reproduce | sweep`` (also ``python train.py``).

    etc-gym                                           # = etc-gym train: Example 1, a few minutes
    etc-gym train --plant example2 --timesteps 500000 --seed 1 --update-cost 0.005
    etc-gym train --resume                            # continue runs/example1_seed0 from its checkpoint
    etc-gym train --plant example2 --robust           # robust: every episode under a random scenario
    etc-gym train --scenarios disturbed lossy --scenario-scale 1.5
    etc-gym evaluate --model runs/example1_seed0/best_trigger.zip
    etc-gym evaluate --model sb3_model.zip --plant example1 --allow-pickle   # a plain SB3 file you trust
    etc-gym convert-trigger old.zip new.zip --trust   # once, for trigger files of etc-gym 0.x you trust
    etc-gym reproduce                                 # the paper's experiments
    etc-gym sweep --help                              # grids over plants, seeds, costs

Everything a training run writes goes under ``runs/<plant>_seed<seed>/`` (or ``--out``): the
checkpoint, the best and last triggers, the learning curve, ``comparison.{json,csv}`` and the
plots ``pareto.png``, ``trajectories.png``, ``learning_curve.png``.  The work is done by
library functions (:mod:`etc_gym.agents`, :mod:`etc_gym.experiments`); this module reads the
command line, resolves names (plants, rules) and calls them in order.  Layer 8, the top.

Opening a file runs nothing from it: trigger files and checkpoints are pickle-free
(:mod:`etc_gym.agents.serialization`).  Files holding pickled data (a plain SB3 ``.zip``, a
trigger or checkpoint of the old format) are refused unless ``--allow-pickle`` is given, which
is only for files you trust: unpickling runs whatever code the file carries (``convert-trigger``
needs ``--trust`` and checks every argument before it unpickles anything).  Every user error
(bad option, plant, file, output folder) prints ``error: ...`` on one line and exits 2, before any
work starts and before anything is created; an output folder is locked for the whole command.
Ctrl-C and SIGTERM end a command with a message and exit 130 / 143 (``train`` keeps its last
checkpoint and prints the command that continues it).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from etc_gym._version import __version__
from etc_gym.atomic import check_output_folder
from etc_gym.errors import EtcGymError
from etc_gym.variables import check_variables

if TYPE_CHECKING:  # the commands import their libraries when they run: --help and --version answer at once
    import numpy as np

    from etc_gym.plants import Plant
    from etc_gym.protocols import Trigger

__all__ = ["main", "SUBCOMMANDS", "Args", "UsageError", "parse_train_args", "compare_and_report", "check_output_folder"]

SUBCOMMANDS = ("train", "evaluate", "convert-trigger", "reproduce", "sweep")

COMMAND_SUMMARIES = {
    "train": "train a PPO trigger, then compare it with the analytic rules (the default command)",
    "evaluate": "compare a saved trigger with the analytic rules and the certified triggers",
    "convert-trigger": "rewrite an old-format or RL Zoo trigger (pickled, trusted) as a pickle-free file",
    "reproduce": "the paper's experiments (its figures and numbers beside ours)",
    "sweep": "grids of trials over plants, seeds, update costs and sigma (locally or on Ray)",
}
"""One line per command for ``etc-gym --help``."""

ALLOW_PICKLE_HELP = (
    "also open files that hold pickled data (a plain SB3 .zip, an old-format trigger or checkpoint); "
    "ONLY for files you trust: unpickling runs any code the file carries"
)


USER_ERRORS: tuple[type[BaseException], ...] = (
    EtcGymError,
    FileNotFoundError,
    PermissionError,
    IsADirectoryError,
    NotADirectoryError,
)
"""What :func:`main` reports as one ``error: ...`` line and exit code 2: every exception etc-gym raises on
purpose (:class:`~etc_gym.errors.EtcGymError`: bad input, a refused file, a locked folder) and the
operating system's refusals of a path the user named (a missing ``--model``, an ``--out`` that cannot be
written).  Every other exception is a bug and keeps its traceback."""


class UsageError(EtcGymError, ValueError):
    """A bad command line (a model that is a folder, an existing output file, ...): ``error: ...``, exit 2."""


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
        return _named_folder(args.out, "--out")
    return Path("runs") / f"{args.plant}_seed{args.seed}"


def _named_folder(text: str, option: str) -> Path:
    """The folder an option names; an empty or blank name is refused (it would silently mean another folder)."""
    if not text.strip():
        raise UsageError(f"{option} must name a folder, got {text!r}")
    return Path(text)


def _resume_command(plant: str, out_dir: Path, allow_pickle: bool) -> str:
    """The command that continues (or finishes) the run in ``out_dir``."""
    extra = " --allow-pickle" if allow_pickle else ""
    return f"etc-gym train --resume --plant {plant} --out {out_dir}{extra}"


def _interruption_note(stage: str, signum: int | None, out_dir: Path, args: Args) -> str:
    """What an interruption of ``etc-gym train`` kept, and the command that continues the run."""
    from etc_gym.agents.training import CHECKPOINT_FILE

    name = _signal_name(signum)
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


def _signal_name(signum: int | None) -> str:
    """``SIGINT`` (Ctrl-C, also for None) or ``SIGTERM``."""
    import signal

    return signal.Signals(signum or signal.SIGINT).name


def compare_and_report(
    trigger: Trigger,
    plant: Plant,
    out_dir: Path,
    n_test_states: int,
    sweep: bool,
    progress: bool,
    certified: bool = True,
    event_trigger: Trigger | None = None,
    event_label: str = "event-level ppo + shield",
) -> None:
    """Evaluate the trigger and every analytic rule on the test states; print and write the results
    (with ``event_trigger``, an event-level trigger, in the certified comparison too, as ``event_label``)."""
    from etc_gym import baselines
    from etc_gym.agents.training import comparison_initial_states
    from etc_gym.evaluation import evaluate
    from etc_gym.experiments.compare import PAPER_RULE, analytic_baselines, compare, pareto_series
    from etc_gym.experiments.plots import plot_pareto, plot_trajectories

    states = comparison_initial_states(plant, n_test_states)
    # Time-triggered control at the learned trigger's average rate needs that rate first.
    learned = evaluate(trigger, states, plant=plant, reference=False, record_trajectory=True)
    ppo_rate = learned.aggregate["updates_per_second"]
    policies = {"ppo": trigger, **analytic_baselines(plant, ppo_updates_per_second=ppo_rate)}
    comparison = compare(
        policies, plant, states, record=("ppo", PAPER_RULE), progress=progress, known_results={"ppo": learned}
    )
    print(comparison.table())
    paths = comparison.write(out_dir)

    series = []
    if sweep:
        reference_costs = comparison.reference_costs
        if reference_costs is None:
            raise RuntimeError("the comparison has no reference costs for the Pareto lines")
        sigma = plant.reference_sigma
        sigmas: dict[str, Trigger] = {
            f"{f:g}x": baselines.make_rule(PAPER_RULE, plant, sigma=f * sigma) for f in (0.25, 1, 4, 16)
        }
        series.append(pareto_series(f"{PAPER_RULE} over sigma", sigmas, plant, states, reference_costs))
        mean_iet = comparison.row(PAPER_RULE).inter_event_mean_ms / 1e3
        periods: dict[str, Trigger] = {
            f"{f:g}x": baselines.make_rule("time_triggered", plant, period=f * mean_iet) for f in (1, 4, 16)
        }
        series.append(pareto_series("time-triggered over period", periods, plant, states, reference_costs))
    points = {r.name: (r.updates_mean, r.cost_ratio_mean) for r in comparison.rows if r.name not in ("never",)}
    failed = [r.name for r in comparison.rows if r.failures]
    plot_pareto(out_dir / "pareto.png", plant.name, points, series, failed)
    plot_trajectories(out_dir / "trajectories.png", plant, comparison.results, ("ppo", PAPER_RULE))
    print(f"wrote {paths['json']}, {paths['csv']}, {out_dir / 'pareto.png'}, {out_dir / 'trajectories.png'}")
    if certified:
        certified_report(
            trigger, plant, out_dir, states, progress, event_trigger=event_trigger, event_label=event_label
        )


def certified_report(
    trigger: Trigger | None,
    plant: Plant,
    out_dir: Path,
    states: np.ndarray,
    progress: bool,
    event_trigger: Trigger | None = None,
    event_label: str = "event-level ppo + shield",
) -> None:
    """The certified comparison (rho = 0): the learned trigger bare and behind the shield (an
    event-level one behind its shield), beside the analytic certified frontier (the limit, the
    robust planner, and the open-loop schedule at :data:`~etc_gym.experiments.certified.MAIN_JOB_BUDGET`),
    every row with its robustness column; printed, written as JSON and drawn (updates against D)."""
    from etc_gym.agents import LearnedTrigger
    from etc_gym.agents.events import EventLevelTrigger
    from etc_gym.agents.shielded import ShieldedTrigger, shielded
    from etc_gym.experiments.certified import MAIN_JOB_BUDGET, analytic_frontier, certified_comparison

    triggers: dict[str, Trigger] = {}
    focus = None
    if isinstance(trigger, EventLevelTrigger):
        event_trigger, trigger = trigger, None
    if trigger is not None:
        learned = trigger.trigger if isinstance(trigger, ShieldedTrigger) else trigger  # the network's own decisions
        triggers["ppo (no shield)"] = learned
        if isinstance(learned, LearnedTrigger):
            triggers["ppo + shield (rho=0)"] = shielded(learned, rho=0.0)
            focus = "ppo + shield (rho=0)"
    if event_trigger is not None:
        triggers[event_label] = event_trigger
        focus = event_label
    triggers.update(analytic_frontier(plant, states, rho=0.0, schedule_budget=MAIN_JOB_BUDGET, progress=progress))
    comparison = certified_comparison(triggers, plant, states, rho=0.0, progress=progress)
    print()
    print(comparison.table(focus=focus))
    path = comparison.write(out_dir)
    comparison.plot(out_dir / "certified.png")
    print(f"wrote {path}, {out_dir / 'certified.png'}")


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


def evaluate_main(argv: list[str], prog: str = "etc-gym evaluate") -> int:
    """``etc-gym evaluate --model FILE``: compare a saved trigger with the rules."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Compare a saved trigger with the rules.  Trigger files of etc-gym open without "
        "running anything from them; a plain SB3 .zip (or an old-format trigger) holds pickled data "
        "and needs --allow-pickle, only for files you trust.",
    )
    parser.add_argument("--model", required=True, help="trigger file (best_trigger.zip or trigger.zip of a run)")
    parser.add_argument("--plant", default=None, help="plant to evaluate on (default: the one it was trained for)")
    parser.add_argument("--out", default=None, help="output folder (default: <model folder>/evaluation)")
    parser.add_argument("--no-sweep", dest="sweep", action="store_false", help="no sigma/period sweep")
    parser.add_argument(
        "--no-certified", dest="certified", action="store_false", help="no certified comparison (shield, frontier)"
    )
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    parser.add_argument("--allow-pickle", action="store_true", help=ALLOW_PICKLE_HELP)
    args = parser.parse_args(argv)
    from etc_gym.agents import hyperparams_for, load_trigger
    from etc_gym.locks import LOCK_NAME, FolderLock
    from etc_gym.plants import get_plant

    plant = None if args.plant is None else get_plant(args.plant)
    model = _named_folder(args.model, "--model")
    if model.is_dir():
        raise UsageError(f"--model {model} is a folder; give a trigger file (e.g. {model / 'best_trigger.zip'})")
    out_dir = _named_folder(args.out, "--out") if args.out is not None else model.parent / "evaluation"
    check_output_folder(out_dir, written_by=LOCK_NAME)
    trigger = load_trigger(model, plant=plant, allow_pickle=args.allow_pickle)
    plant = trigger.plant
    n_test = hyperparams_for(plant).n_test_states
    with FolderLock(out_dir, "evaluation"):  # one writer per folder: a second evaluation or a run refuses
        compare_and_report(trigger, plant, out_dir, n_test, args.sweep, args.progress, certified=args.certified)
    return 0


def convert_main(argv: list[str], prog: str = "etc-gym convert-trigger") -> int:
    """``etc-gym convert-trigger OLD NEW --trust``: rewrite an old-format trigger file in the pickle-free format, once.

    Every argument is checked before OLD is opened with the pickle opt-in (nothing is unpickled
    for a wrong or missing ``--plant``, a misplaced ``--vecnormalize``, an existing NEW, ...);
    ``--trust`` (or ``--allow-pickle``) is required, and a warning names what will be unpickled.
    """
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Convert a trigger file of the old format (a model.zip inside, pickled), or a plain "
        "SB3 / RL Zoo PPO model with --plant (and --vecnormalize), to the pickle-free format.  This opens OLD "
        "with the pickle opt-in, i.e. it unpickles it: run it only on files you trust (ones you trained "
        "yourself), and say so with --trust.  NEW then opens safely anywhere.",
    )
    parser.add_argument("old", help="the old trigger file, or a plain SB3 / RL Zoo PPO .zip (trusted)")
    parser.add_argument("new", help="the new file to write")
    parser.add_argument(
        "--plant", help="for a plain SB3 / RL Zoo model: the plant it acts on (example1, example2, mip)"
    )
    parser.add_argument(
        "--vecnormalize",
        help="for a plain SB3 / RL Zoo model: its VecNormalize statistics (the zoo's vecnormalize.pkl, trusted)",
    )
    parser.add_argument("--force", action="store_true", help="replace NEW if it exists")
    parser.add_argument(
        "--trust",
        "--allow-pickle",
        dest="trust",
        action="store_true",
        help="required: you trust OLD (and --vecnormalize), which are unpickled; unpickling runs any code they carry",
    )
    args = parser.parse_args(argv)
    from etc_gym.agents import convert_trigger
    from etc_gym.agents.trigger import check_conversion
    from etc_gym.locks import FolderLock
    from etc_gym.plants import get_plant

    old, new = _named_folder(args.old, "OLD"), _named_folder(args.new, "NEW")
    if not old.is_file():
        raise UsageError(f"no such file: {old}" if not old.exists() else f"{old} is not a file")
    vecnormalize = None if args.vecnormalize is None else _named_folder(args.vecnormalize, "--vecnormalize")
    if vecnormalize is not None and not vecnormalize.is_file():
        raise UsageError(f"no such VecNormalize file: {vecnormalize}")
    plant = None if args.plant is None else get_plant(args.plant)
    if new.is_dir():
        raise UsageError(f"{new} is a folder; give the new file's name")
    if new.exists() and not args.force:
        raise UsageError(f"{new} exists; choose another name or pass --force")
    check_output_folder(new.parent, option="the folder of")
    info = check_conversion(old, new, plant=plant, vecnormalize=vecnormalize)  # reads names and JSON only
    unpickled = info.pickled + ("" if vecnormalize is None else f" and {vecnormalize} (a pickle)")
    if not args.trust:
        raise UsageError(
            f"converting unpickles {unpickled}, which runs any code they carry; if you trust them "
            "(you trained them yourself), pass --trust"
        )
    print(f"warning: unpickling {unpickled} (trusted with --trust)", file=sys.stderr)
    with FolderLock(new.parent, "trigger conversion"):
        convert_trigger(old, new, plant=plant, vecnormalize=vecnormalize)
    print(f"converted {old} -> {new} (pickle-free: it opens without --allow-pickle)")
    return 0


def _run_reproduce(argv: list[str], prog: str) -> int:
    from etc_gym.experiments import reproduce

    return reproduce.main(argv, prog=prog)


def _run_sweep(argv: list[str], prog: str) -> int:
    from etc_gym.experiments import sweep

    return sweep.main(argv, prog=prog)


def print_help(prog: str = "etc-gym") -> None:
    """``etc-gym --help``: every command, one line each."""
    width = max(map(len, SUBCOMMANDS))
    print(
        f"usage: {prog} [COMMAND] [options]   ({prog} [options] = {prog} train [options])\n\n"
        f"etc-gym {__version__}: event-triggered control with learned and analytic triggers.\n\ncommands:\n"
        + "".join(f"  {name:<{width}}  {COMMAND_SUMMARIES[name]}\n" for name in SUBCOMMANDS)
        + f"\nEach command has --help ({prog} train --help, ...).\n\noptions:\n"
        "  -h, --help  show this help and exit\n"
        "  --version   show etc-gym's version and exit\n\n"
        "PyTorch runs on one thread (OMP_NUM_THREADS=1) unless OMP_NUM_THREADS is set."
    )


def main(argv: list[str] | None = None, prog: str = "etc-gym") -> int:
    """Run one command (``train`` when the first argument is no command); returns the exit code.

    ``--help`` lists the commands, ``--version`` prints the version (neither imports PyTorch).
    Commands run PyTorch on one thread unless ``OMP_NUM_THREADS`` is set.  User errors (a bad
    plant, a missing or incompatible model file, a bad option, ...: :data:`USER_ERRORS`) print
    ``error: ...`` (one line) and return 2; any other exception (a bug) keeps its traceback; ``--help`` returns 0; Ctrl-C returns 130 and SIGTERM 143 (both after a
    message; ``train`` also keeps its last checkpoint and prints the command that continues the run).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["-h"], ["--help"]):
        print_help(prog)
        return 0
    if argv[:1] == ["--version"]:
        print(f"etc-gym {__version__}")
        return 0
    _one_torch_thread()
    from etc_gym.messages import one_line

    try:
        check_variables()  # every environment variable, before any work (a retired one: a warning)
    except EtcGymError as exc:
        print(f"error: {one_line(str(exc), limit=2000)}", file=sys.stderr)
        return 2
    command = argv.pop(0) if argv and argv[0] in SUBCOMMANDS else "train"
    commands = {
        "train": train_main,
        "evaluate": evaluate_main,
        "convert-trigger": convert_main,
        "reproduce": _run_reproduce,
        "sweep": _run_sweep,
    }
    from etc_gym.interrupts import check_interrupt, exit_code, signals_as_interrupts

    try:
        with signals_as_interrupts():  # SIGTERM (docker stop, schedulers) is handled as Ctrl-C is
            code = int(commands[command](argv, prog=f"{prog} {command}") or 0)
            check_interrupt()  # a signal that came after the last safe point still ends the command so
            return code
    except USER_ERRORS as exc:
        # A user error (bad plant, missing or incompatible model, ...): one line, not a traceback.
        # Anything else is a bug and keeps its traceback.
        print(f"error: {one_line(str(exc), limit=2000)}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.filename is None:  # not about a path: a bug, with its traceback
            raise
        # The operating system refused a path of the command (a name too long, a loop of links, a full disk)
        print(f"error: {one_line(_os_error(exc), limit=2000)}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # argparse: --help (0) or a bad option (2, message already printed)
        return exc.code if isinstance(exc.code, int) else 2
    except KeyboardInterrupt as exc:
        print(f"interrupted ({_signal_name(getattr(exc, 'signum', None))})", file=sys.stderr)
        return exit_code(exc)


def _os_error(exc: OSError) -> str:
    """One line for an ``OSError`` on a path: the path(s) and the system's reason."""
    where = str(exc.filename) if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
    return f"cannot use {where}: {exc.strerror or exc}"


def _one_torch_thread() -> None:
    """One PyTorch thread for etc-gym's commands, unless ``OMP_NUM_THREADS`` says otherwise: on a
    small machine more threads only contend with the environments (and with other processes)."""
    if "OMP_NUM_THREADS" in os.environ:
        return
    os.environ["OMP_NUM_THREADS"] = "1"  # read by torch when it is imported (and by its workers)
    if "torch" in sys.modules:  # already imported (e.g. by the caller): set it directly
        sys.modules["torch"].set_num_threads(1)
