"""The limits and checks that close the hostile-input doors 8-14 of issue 32, each tested at its edge.

The catalogue (``tests/hostile_doors.py``, run by ``tests/test_hostile_doors.py``) tries each door
as an attacker would; these tests pin what the fixes promise: the value just inside a limit is
accepted and the one just outside is refused with one line naming the limit, a signal inside a
``__del__`` is raised at the next safe point, a nested folder of another process's folder is
refused while one's own is not, numba's cache folders are created owner-only whatever the umask.
"""

from __future__ import annotations

import errno
import gc
import json
import os
import signal
import stat
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import sympy as sp

from etc_gym.atomic import OutputFolderError, OutputWriteError, atomic_write_bytes, check_output_folder
from etc_gym.errors import InvalidInputError
from etc_gym.interrupts import (
    Interrupted,
    check_interrupt,
    deferred_interrupts,
    immediate_interrupts,
    interrupt_pending,
    signals_as_interrupts,
)
from etc_gym.locks import LOCK_NAME, FolderLock, FolderLockedError, held_folders
from etc_gym.messages import one_line, printable
from etc_gym.plants.codegen import MAX_GENERATED_OPERATIONS, generated_size
from etc_gym.plants.errors import PlantError
from etc_gym.plants.expressions import MAX_CALL_DEPTH, MAX_CALLS, MAX_EXPONENT, parse_expression

pytestmark = pytest.mark.faults

ROOT = Path(__file__).resolve().parents[1]
Y, Z, U = sp.symbols("y z u")


# ----------------------------------------------------------------------------- plant strings (door 9, 14)


def parse(text: str) -> sp.Expr:
    return parse_expression(text, [Y, Z, U])


def test_integer_powers_up_to_the_limit_and_not_beyond():
    assert parse(f"y**{MAX_EXPONENT}") == Y**MAX_EXPONENT
    assert parse(f"y**(-{MAX_EXPONENT})") == Y**-MAX_EXPONENT
    for text in (f"y**{MAX_EXPONENT + 1}", "y**10**9", "y**(10**50)", "(y**8)**9", "y**40*y**40", "sin(y)**64*sin(y)"):
        with pytest.raises(PlantError, match=f"integer powers up to {MAX_EXPONENT}") as info:
            parse(text)
        assert "\n" not in str(info.value) and len(str(info.value)) < 400


def test_numeric_powers_keep_their_own_bound():
    assert parse("2**100*y") == 2**100 * Y
    with pytest.raises(PlantError, match="bits"):
        parse("10**10**10*y")


def test_function_calls_nested_up_to_the_limit_and_not_beyond():
    inside = "tanh(" * MAX_CALL_DEPTH + "y" + ")" * MAX_CALL_DEPTH
    assert parse(inside).has(sp.tanh)
    deeper = "tanh(" * (MAX_CALL_DEPTH + 1) + "y" + ")" * (MAX_CALL_DEPTH + 1)
    with pytest.raises(PlantError, match=f"nested more than {MAX_CALL_DEPTH} deep"):
        parse(deeper)


def test_at_most_max_calls_calls():
    assert parse("+".join(f"sin({i}*y)" for i in range(1, MAX_CALLS + 1))).count(sp.sin) == MAX_CALLS
    with pytest.raises(PlantError, match=f"more than {MAX_CALLS} function calls"):
        parse("+".join(f"sin({i}*y)" for i in range(1, MAX_CALLS + 2)))


def test_a_long_flat_sum_is_one_level_and_read_exactly():
    # A sum of 300 terms was refused as "nested deeper than 64 levels" (each + a level of the tree).
    text = " + ".join(f"{i}*y**2*z" for i in range(300)) + " - y/3/z * 2"
    assert parse(text) == sum(i * Y**2 * Z for i in range(300)) - Y / 3 / Z * 2


def test_nested_powers_of_sums_are_bounded_by_the_generated_size():
    nested = "y"
    for _ in range(6):
        nested = f"({nested}**8+1)"
    assert generated_size(parse_expression_unchecked(nested)) > MAX_GENERATED_OPERATIONS
    with pytest.raises(PlantError, match=f"more than {MAX_GENERATED_OPERATIONS} operations"):
        parse(nested)
    smaller = "((y**8+1)**8+1)**8"
    assert parse(smaller).is_Pow


def parse_expression_unchecked(text: str) -> sp.Expr:
    """The sympy expression of ``text`` without the parser's size limits (sympy's own parser, trusted text)."""
    return sp.sympify(text, locals={"y": Y})


def test_generated_size_counts_powers_as_products():
    assert generated_size(Y) == 1
    assert generated_size(Y**3) == 1 + 3
    assert generated_size((Y**2 + 1) ** 3) == 1 + 3 * (1 + (1 + 2) + 1)
    assert generated_size(Y**100_000, limit=1000) == 1001  # counting stops past the limit


def test_sympy_input_with_a_huge_power_is_refused_by_the_code_generator():
    from etc_gym.plants.codegen import Source

    with pytest.raises(InvalidInputError, match="operations as generated code"):
        Source().expression_function("_f", ["y"], [Y**100_000], [Y])


@pytest.mark.parametrize("base", ["0", "1", "1.0", "-2", "0.0", "-1/2"])
def test_a_log_base_must_be_a_positive_number_other_than_one(base):
    with pytest.raises(PlantError, match="positive number other than 1"):
        parse(f"log(y**2+1, {base})")


def test_a_log_base_is_read_as_sympy_reads_it():
    assert parse("log(y**2+1, 2)") == sp.log(Y**2 + 1) / sp.log(2)
    assert parse("log(y**2+1, E)") == sp.log(Y**2 + 1)
    assert parse("log(y**2+1, 1/2)") == sp.log(Y**2 + 1) / sp.log(sp.Rational(1, 2))


def test_a_plant_name_with_a_trailing_newline_is_refused():
    from etc_gym.plants.spec import PlantSpec

    x, u = sp.symbols("x u")
    for name in ("tb\n", "tb\r", "tb\n\n", "\ntb"):
        with pytest.raises(PlantError, match="name must start with a letter"):
            PlantSpec(
                name=name,
                states=(x,),
                inputs=(u,),
                vector_field=[u],
                controller=[-x],
                domain_low=(-1,),
                domain_high=(1,),
            )


# ----------------------------------------------------------------------------- terminal output (door 14)


def test_printable_escapes_every_control_character():
    forged = "\x1b[2K\rerror: forged\x07\x9b\u202e\u2028ok\n\t"
    shown = printable(forged)
    assert not any((ord(c) < 32 and c not in "\n\t") or 127 <= ord(c) < 160 for c in shown)
    assert "\\x1b[2K\\x0derror: forged\\x07\\x9b\\u202e\\u2028ok\n\t" == shown
    assert one_line(forged) == "\\x1b[2K\\x0derror: forged\\x07\\x9b\\u202e\\u2028ok"


def test_a_lock_holder_s_fields_are_shown_escaped_and_range_checked(tmp_path, capsys):
    holder = {"pid": 10**23, "host": "h\x1b[31m", "started": float("nan"), "purpose": "x\r\x1b[2K", "command": "c\x07"}
    (tmp_path / LOCK_NAME).write_text(json.dumps(holder))
    with FolderLock(tmp_path, "training run") as lock:
        assert lock.took_over is not None
    note = capsys.readouterr().err
    assert "\x1b" not in note and "\r" not in note and "\x07" not in note
    assert "since ?" in note and "'x\\r\\x1b[2K'" in note


# ----------------------------------------------------------------------------- locks (door 10)

_HOLD = "import sys, time; from etc_gym.locks import FolderLock; FolderLock(sys.argv[1], 'sweep').acquire(); print('held', flush=True); time.sleep(60)"


@pytest.fixture
def held_elsewhere():
    procs = []

    def hold(folder: Path) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-c", _HOLD, str(folder)],
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
        procs.append(proc)
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        return proc

    yield hold
    for proc in procs:
        proc.kill()
        proc.wait()


def test_a_folder_inside_another_process_s_folder_is_refused(tmp_path, held_elsewhere):
    outer = tmp_path / "S"
    holder = held_elsewhere(outer)
    inner = outer / "trials" / "deep"
    with pytest.raises(
        FolderLockedError, match=rf"inside {outer}, which is in use by another sweep \(pid {holder.pid}"
    ):
        FolderLock(inner).acquire()
    assert not inner.exists()  # refused before anything was created
    assert (outer / LOCK_NAME).exists()


def test_a_folder_inside_this_process_s_own_folder_is_allowed(tmp_path):
    with FolderLock(tmp_path / "X", "training run"), FolderLock(tmp_path / "X" / "events", "training run") as inner:
        assert inner.held
        assert {Path(os.path.realpath(tmp_path / "X")), Path(os.path.realpath(tmp_path / "X" / "events"))} <= set(
            held_folders()
        )
    assert not held_folders()


def test_a_process_this_one_started_may_lock_inside_its_folder(tmp_path):
    # A sweep holds its folder while its spawned workers train trials in <sweep>/trials/<id>/run.
    child = "import sys; from etc_gym.locks import FolderLock; FolderLock(sys.argv[1]).acquire(); print('inside')"
    with FolderLock(tmp_path / "S", "sweep"):
        done = subprocess.run(
            [sys.executable, "-c", child, str(tmp_path / "S" / "trials" / "run")],
            capture_output=True,
            text=True,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            check=False,
        )
    assert done.returncode == 0 and done.stdout.strip() == "inside", done.stderr[-500:]


def test_a_stale_lock_above_does_not_refuse(tmp_path):
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": 999_999, "host": "elsewhere"}))  # no flock held
    with FolderLock(tmp_path / "run") as lock:
        assert lock.held


def test_a_busy_lock_naming_an_impossible_pid_is_refused_in_one_line(tmp_path, held_elsewhere):
    held_elsewhere(tmp_path / "X")
    (tmp_path / "X" / LOCK_NAME).write_text(
        json.dumps({"pid": 10**23, "host": os.uname().nodename, "started": 1e308 * 10})
    )
    with pytest.raises(FolderLockedError) as info:
        FolderLock(tmp_path / "X").acquire()
    assert "\n" not in str(info.value) and "since ?" in str(info.value)


# ----------------------------------------------------------------------------- signals (door 11)


class _Dropped:
    def __del__(self):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):  # the handler runs in here
            pass


def test_sigterm_inside_a_del_is_raised_at_the_next_safe_point():
    with signals_as_interrupts():
        _Dropped()
        gc.collect()
        assert interrupt_pending() == signal.SIGTERM  # recorded, not raised inside __del__ (and lost)
        with pytest.raises(Interrupted) as info:
            check_interrupt()
        assert info.value.signum == signal.SIGTERM
        check_interrupt()  # raised once


def test_an_interrupted_python_had_to_ignore_is_recorded_again():
    with signals_as_interrupts(), immediate_interrupts():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _Dropped()  # raised at once inside __del__, which Python ignores: the unraisable hook re-arms it
        assert interrupt_pending() == signal.SIGTERM
        with pytest.raises(Interrupted):
            check_interrupt()


def test_a_second_signal_raises_at_once():
    with signals_as_interrupts():
        os.kill(os.getpid(), signal.SIGINT)
        with pytest.raises(Interrupted) as info:
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):
                pass
        assert info.value.signum == signal.SIGTERM


def test_deferred_interrupts_hold_the_signal_to_the_end_of_the_block():
    done = []
    with signals_as_interrupts():
        with pytest.raises(Interrupted):
            with deferred_interrupts():
                os.kill(os.getpid(), signal.SIGTERM)
                os.kill(os.getpid(), signal.SIGTERM)  # not a "second signal" inside a deferred block
                check_interrupt()  # no safe point inside the block
                done.append(True)
    assert done == [True]


def test_outside_the_command_line_ctrl_c_is_python_s():
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):
            pass


# ----------------------------------------------------------------------------- output folders and writes (door 12, 14)


def test_output_folder_checks(tmp_path):
    (tmp_path / "loop").symlink_to("loop")
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text("{}")
    (tmp_path / "link").symlink_to(other)
    ours = tmp_path / "ours"
    ours.mkdir()
    (ours / LOCK_NAME).write_text("")
    (ours / "config.json").write_text("{}")
    refused = {
        "a" * 300: "File name too long",
        "loop": "symbolic link",
        "loop/run": "broken symbolic link",
        "link": "symbolic link",
        "other": "holds files no etc-gym command wrote (config.json)",
    }
    for name, reason in refused.items():
        with pytest.raises(OutputFolderError, match=reason.replace("(", r"\(").replace(")", r"\)")):
            check_output_folder(tmp_path / name, written_by=LOCK_NAME)
    for name in ("ours", "new/deeper", "link/new"):
        check_output_folder(tmp_path / name, written_by=LOCK_NAME)
    check_output_folder(other)  # a command that writes one named file takes any folder


def test_a_refused_write_names_the_file_and_keeps_the_previous_one(tmp_path, monkeypatch):
    target = tmp_path / "config.json"
    target.write_text("previous")

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OutputWriteError, match=r"cannot write .*config.json: No space left on device"):
        atomic_write_bytes(target, b"new")
    assert target.read_text() == "previous"
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"]  # no temporary file left


def test_cli_reports_an_os_error_on_a_path_as_one_line(tmp_path, monkeypatch, capsys):
    from etc_gym import cli

    def refuse(argv, prog):
        raise OSError(errno.ELOOP, "Too many levels of symbolic links", str(tmp_path / "L"))

    monkeypatch.setitem(cli.__dict__, "train_main", refuse)
    assert cli.main(["train"]) == 2
    assert capsys.readouterr().err.startswith(f"error: cannot use {tmp_path / 'L'}: Too many levels")


def test_cli_refuses_a_bad_variable_before_any_work(tmp_path, monkeypatch, capsys):
    from etc_gym import cli

    monkeypatch.setenv("ETC_GYM_JIT_THREADS", "abc")
    monkeypatch.chdir(tmp_path)
    assert cli.main(["train", "--out", "X"]) == 2
    assert "ETC_GYM_JIT_THREADS" in capsys.readouterr().err
    assert not (tmp_path / "X").exists()


def test_a_retired_variable_warns_before_any_work(tmp_path, monkeypatch, capsys):
    from etc_gym import cli, variables

    monkeypatch.setenv("ETC_GYM_JIT", "garbage")
    monkeypatch.setattr(variables, "_WARNED", set())
    monkeypatch.chdir(tmp_path)
    with pytest.warns(variables.RetiredVariableWarning, match="ETC_GYM_JIT is no longer read"):
        assert cli.main(["train", "--event-timesteps", "-5", "--out", "X"]) == 2
    assert "--event-timesteps" in capsys.readouterr().err
    assert not (tmp_path / "X").exists()


# ----------------------------------------------------------------------------- numbers in files (door 12, 13)


def test_file_numbers_are_range_checked_not_overflowed():
    from etc_gym.agents.serialization import SchemaError
    from etc_gym.agents.serialization.schema import MAX_FILE_INTEGER, check_metadata, read_float, read_int

    with pytest.raises(SchemaError, match="must be a finite number"):
        read_float(10**400, "metadata.update_cost")
    with pytest.raises(SchemaError, match="integer in"):
        read_int(MAX_FILE_INTEGER + 1, "progress.num_timesteps", 0)
    assert read_int(MAX_FILE_INTEGER, "x", 0) == MAX_FILE_INTEGER
    with pytest.raises(SchemaError, match="train_dt"):
        check_metadata({"train_dt": 1e300}, "metadata")
    with pytest.raises(SchemaError, match="seed"):
        check_metadata({"seed": 2**32}, "metadata")


def test_event_level_metadata_is_checked_at_load():
    import numpy as np

    from etc_gym.agents.events import event_trigger_from_metadata
    from etc_gym.agents.serialization import TriggerFileError
    from etc_gym.envs.config import MAX_STEPS

    class Network:  # the parts of a LearnedTrigger the check reads
        action_count = 2

        def __init__(self, **metadata):
            self.metadata = {"train_dt": 0.003, "hold_mode": "steps", "hold_steps": [1, 8], **metadata}

    bad = {
        "hold_steps [1, 10**20]": {"hold_steps": [1, 10**20]},
        "hold_steps past MAX_STEPS": {"hold_steps": [1, MAX_STEPS + 1]},
        "longest_hold_steps 10**400": {"longest_hold_steps": 10**400},
        "train_dt 1e300": {"train_dt": 1e300},
        "train_dt 10**400": {"train_dt": 10**400},
        "steps with lookahead": {"lookahead": True},
        "fractions above 1": {"hold_mode": "fraction", "fractions": [0.5, 1.5]},
        "decreasing": {"hold_steps": [8, 1]},
    }
    for label, change in bad.items():
        with pytest.raises(TriggerFileError) as info:
            event_trigger_from_metadata(Network(**change))  # type: ignore[arg-type]
        assert "\n" not in str(info.value) and len(str(info.value)) < 300, label
    assert np.isfinite(MAX_STEPS)


def test_hyperparameters_refuse_numbers_no_float_holds():
    from etc_gym.agents.hyperparams import HYPERPARAMS
    from etc_gym.agents.hyperparams.base import MAX_TIMESTEPS

    hp = HYPERPARAMS["example1"]
    for change in (
        {"gamma": 10**400},
        {"total_timesteps": MAX_TIMESTEPS + 1},
        {"shield_rho": 10**400},
        {"n_test_states": 10**6},
    ):
        with pytest.raises(InvalidInputError):
            hp.with_overrides(**change)
    assert hp.with_overrides(total_timesteps=MAX_TIMESTEPS).total_timesteps == MAX_TIMESTEPS


def test_sweep_sizes_are_bounded_before_any_trial():
    from etc_gym.experiments.sweep import expand_grid
    from etc_gym.experiments.sweep.grid import MAX_EVAL_STATES, MAX_TRIALS
    from etc_gym.plants import get_plant

    plant = get_plant("example1")
    grid = dict(plants=[plant], rules=["sigma_sf"], sigma_factors=[1.0])
    assert expand_grid(**grid, eval_states=MAX_EVAL_STATES)[0].eval_states == MAX_EVAL_STATES
    with pytest.raises(InvalidInputError, match=f"from 0 to {MAX_EVAL_STATES}"):
        expand_grid(**grid, eval_states=10**9)
    with pytest.raises(InvalidInputError, match="check periods per episode"):
        expand_grid(**grid, horizon=1e308)
    with pytest.raises(InvalidInputError, match=f"more than {MAX_TRIALS}"):
        expand_grid(plants=[plant], rules=["sigma_sf"], sigma_factors=[1.0 + i for i in range(MAX_TRIALS + 1)])


# ----------------------------------------------------------------------------- the JIT's cache folders (door 8)


def _numba_folder(monkeypatch, tmp_path: Path, cache_dir: str = "") -> Path | None:
    from numba.core import config

    from etc_gym.envs.jit_module import _numba_cache_folder
    from etc_gym.plants import cache

    monkeypatch.setenv("ETC_GYM_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(config, "CACHE_DIR", cache_dir)
    monkeypatch.setattr(cache, "_REFUSED", set())
    return _numba_cache_folder(cache.trusted_folder("jit"))


def test_numba_s_cache_folder_is_made_owner_only_under_umask_000(monkeypatch, tmp_path):
    old = os.umask(0)
    try:
        folder = _numba_folder(monkeypatch, tmp_path)
    finally:
        os.umask(old)
    assert folder == tmp_path / "cache" / "jit" / "__pycache__"
    for path in (tmp_path / "cache", tmp_path / "cache" / "jit", folder):
        assert stat.S_IMODE(path.stat().st_mode) == 0o700, path


def test_an_open_pycache_is_refused(monkeypatch, tmp_path):
    from etc_gym.plants.cache import CacheWarning

    (tmp_path / "cache" / "jit" / "__pycache__").mkdir(parents=True, mode=0o700)
    os.chmod(tmp_path / "cache" / "jit" / "__pycache__", 0o777)
    with pytest.warns(CacheWarning, match="writable by others"):
        assert _numba_folder(monkeypatch, tmp_path) is None


def test_numba_cache_dir_is_checked(monkeypatch, tmp_path):
    from etc_gym.plants.cache import CacheWarning

    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o1777)
    with pytest.warns(CacheWarning, match="NUMBA_CACHE_DIR"):
        assert _numba_folder(monkeypatch, tmp_path, str(shared)) is None
    own = tmp_path / "own"
    folder = _numba_folder(monkeypatch, tmp_path, str(own))
    assert folder is not None and folder.parent == own and folder.name.startswith("jit_")
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700 and stat.S_IMODE(own.stat().st_mode) == 0o700
