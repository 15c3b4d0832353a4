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

import os
import sys

from etc_gym._version import __version__
from etc_gym.cli.common import SUBCOMMANDS, UsageError, signal_name
from etc_gym.cli.files import convert_main, evaluate_main
from etc_gym.cli.report import compare_and_report
from etc_gym.cli.train import Args, parse_train_args, train_main
from etc_gym.errors import EtcGymError
from etc_gym.moved import module_getattr
from etc_gym.variables import check_variables

__all__ = ["main", "SUBCOMMANDS", "Args", "UsageError", "parse_train_args", "compare_and_report"]

__getattr__ = module_getattr(__name__)  # names imported from it before it was a package (etc_gym.moved.MOVED)


COMMAND_SUMMARIES = {
    "train": "train a PPO trigger, then compare it with the analytic rules (the default command)",
    "evaluate": "compare a saved trigger with the analytic rules and the certified triggers",
    "convert-trigger": "rewrite an old-format or RL Zoo trigger (pickled, trusted) as a pickle-free file",
    "reproduce": "the paper's experiments (its figures and numbers beside ours)",
    "sweep": "grids of trials over plants, seeds, update costs and sigma (locally or on Ray)",
}
"""One line per command for ``etc-gym --help``."""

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
        print(f"interrupted ({signal_name(getattr(exc, 'signum', None))})", file=sys.stderr)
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
