"""The commands on trigger files: ``etc-gym evaluate`` (compare a saved trigger with the rules) and
``etc-gym convert-trigger`` (rewrite an old-format trigger in the pickle-free format)."""

from __future__ import annotations

import argparse
import sys

from etc_gym.atomic import check_output_folder
from etc_gym.cli.common import ALLOW_PICKLE_HELP, UsageError, named_folder
from etc_gym.cli.report import compare_and_report

__all__ = ["convert_main", "evaluate_main"]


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
    model = named_folder(args.model, "--model")
    if model.is_dir():
        raise UsageError(f"--model {model} is a folder; give a trigger file (e.g. {model / 'best_trigger.zip'})")
    out_dir = named_folder(args.out, "--out") if args.out is not None else model.parent / "evaluation"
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

    old, new = named_folder(args.old, "OLD"), named_folder(args.new, "NEW")
    if not old.is_file():
        raise UsageError(f"no such file: {old}" if not old.exists() else f"{old} is not a file")
    vecnormalize = None if args.vecnormalize is None else named_folder(args.vecnormalize, "--vecnormalize")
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
