"""Every door of etc-gym tried as an attacker would: hostile plant strings, planted links and FIFOs,
tampered trigger files, checkpoints and caches, signals, non-finite observations, bad command lines.

Each :class:`Attempt` runs in an empty folder (the current directory) and returns ``"clean"``
(refused with a one-line error, or handled correctly), ``"silent-wrong: <what happened>"`` or
``"data-lost: <whose file>"``; an exception escaping it is a traceback.  A payload that runs creates the file ``PWNED`` in that
folder.  ``tests/test_hostile_doors.py`` runs every attempt (each must be clean and run no code);
``tools/hostile_doors.py`` runs each in a subprocess against a checkout of the package and
prints the table door x (tried, clean, traceback, hang, silent-wrong, data lost, code executed).

The attempts use only interfaces that exist on the main branch before the hostile-input work
(commit 389bfdb; the attempts of issue 32's doors 8-14, those before its fixes, commit 974bc70),
so the same catalogue measures the code before and after; where an option is
new (``convert-trigger --trust``) the attempt adds it only if the command knows it.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PWNED = "PWNED"  # the file a payload creates in the attempt's folder
CODE = "__import__('pathlib').Path('PWNED').touch()"  # a payload inside a plant string
MAX_ERROR_CHARS = 5000


@dataclass(frozen=True)
class Attempt:
    """One hostile input at one door: ``run(folder)`` -> ``"clean"`` or ``"silent-wrong: ..."``."""

    door: str
    name: str
    run: Callable[[Path], str]


ATTEMPTS: list[Attempt] = []


def attempt(door: str, name: str) -> Callable[[Callable[[Path], str]], Callable[[Path], str]]:
    def register(fn: Callable[[Path], str]) -> Callable[[Path], str]:
        ATTEMPTS.append(Attempt(door, name, fn))
        return fn

    return register


def by_name(name: str) -> Attempt:
    """The attempt ``door:name``."""
    found = [a for a in ATTEMPTS if f"{a.door}:{a.name}" == name]
    if not found:
        raise KeyError(name)
    return found[0]


# ----------------------------------------------------------------------------- verdicts


def refused(call: Callable[[], Any], accept: tuple[type[BaseException], ...] = (ValueError,)) -> str:
    """Clean when ``call`` raises one of ``accept`` with a short one-line message; accepting is silent-wrong."""
    try:
        result = call()
    except accept as exc:
        message = str(exc)
        if "\n" in message.strip() or len(message) > MAX_ERROR_CHARS:
            return f"silent-wrong: a refusal of {len(message)} characters on {message.count(chr(10)) + 1} lines"
        return "clean"
    return f"silent-wrong: accepted ({type(result).__name__})"


def cli(*argv: str) -> tuple[int, str, str]:
    """``etc_gym.cli.main(argv)`` in this process: (exit code, stdout, stderr)."""
    from etc_gym.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def cli_refused(*argv: str, untouched: Path | None = None) -> str:
    """Clean when the command exits 2 with a short ``error:`` line (and leaves ``untouched`` absent)."""
    code, _, err = cli(*argv)
    lines = err.strip().splitlines()
    if code != 2:
        return f"silent-wrong: exit {code} ({(lines or [''])[-1][:120]})"
    if not lines or "error:" not in lines[-1]:
        return f"silent-wrong: exit 2 without an error line ({err[-200:]!r})"
    if len(err) > MAX_ERROR_CHARS or len(lines[-1]) > 2100:
        return f"silent-wrong: an error of {len(err)} characters"
    if untouched is not None and untouched.exists():
        made = sorted(p.name for p in untouched.iterdir()) if untouched.is_dir() else [untouched.name]
        return f"silent-wrong: refused, but {untouched.name} was created first ({made})"
    return "clean"


@contextlib.contextmanager
def private_cache(folder: Path):
    """The analysis cache in ``folder`` for the block (the memory cache cleared before and after)."""
    from etc_gym.plants import clear_memory_cache

    saved = os.environ.get("ETC_GYM_CACHE")
    os.environ["ETC_GYM_CACHE"] = str(folder)
    clear_memory_cache()
    try:
        yield
    finally:
        clear_memory_cache()
        if saved is None:
            os.environ.pop("ETC_GYM_CACHE", None)
        else:
            os.environ["ETC_GYM_CACHE"] = saved


def python(script: str, *args: str, cwd: Path, **kwargs: Any) -> subprocess.Popen:
    """``python -c script args`` in ``cwd`` with this interpreter and import path."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", script, *args], cwd=cwd, env=env, text=True, **kwargs)


QUICK_TRAIN = ("--timesteps", "64", "--n-envs", "1", "--no-progress", "--no-sweep", "--no-certified")
"""Options of the training commands tried (so that an accepted one finishes soon)."""

# ----------------------------------------------------------------------------- 1. plant strings

TEXTBOOK = {"domain": 0.5}


def _textbook(**changes: Any) -> Callable[[], Any]:
    import sympy as sp

    from etc_gym.plants import define_plant

    y, z, u = sp.symbols("y z u")
    kwargs: dict[str, Any] = {"vector_field": [y * z, z + u - y**2], "gains": [[0, -2]], **TEXTBOOK, **changes}
    states = kwargs.pop("states", [y, z])
    return lambda: define_plant("tb", states, [u], **kwargs)


@attempt("plant strings", "code in vector_field")
def _plant_vector_field(folder: Path) -> str:
    import sympy as sp

    y, z, u = sp.symbols("y z u")
    return refused(_textbook(vector_field=[f"y*z+0*{CODE}", z + u - y**2]))


@attempt("plant strings", "code in gains")
def _plant_gains(folder: Path) -> str:
    return refused(_textbook(gains=[[0, f"-2+0*{CODE}"]]))


@attempt("plant strings", "code in controller")
def _plant_controller(folder: Path) -> str:
    return refused(_textbook(gains=None, controller=[f"-2*z+0*{CODE}"]))


@attempt("plant strings", "code as PlantSpec vector_field")
def _plant_spec_string(folder: Path) -> str:
    import sympy as sp

    from etc_gym.plants.spec import PlantSpec

    x, u = sp.symbols("x u")
    return refused(
        lambda: PlantSpec(
            name="one", states=(x,), inputs=(u,), vector_field=CODE, controller=[-x], domain_low=(-1,), domain_high=(1,)
        )
    )


@attempt("plant strings", "code as a state")
def _plant_state_string(folder: Path) -> str:
    return refused(_textbook(states=[CODE, "z"]))


@attempt("plant strings", "code from exact_manifold")
def _plant_exact_manifold(folder: Path) -> str:
    from etc_gym.plants import AnalysisChoices

    return refused(_textbook(analysis=AnalysisChoices(exact_manifold=lambda ys: [f"-{ys[0]}**2+0*{CODE}"])))


@attempt("plant strings", "attribute access")
def _plant_attribute(folder: Path) -> str:
    return refused(_textbook(vector_field=["y.__class__.__mro__[1]", "z+u-y**2"]))


@attempt("plant strings", "a power of 10**10**10")
def _plant_power(folder: Path) -> str:
    return refused(_textbook(vector_field=["y*z*10**10**10", "z+u-y**2"]))


@attempt("plant strings", "safe strings are read")
def _plant_safe_strings(folder: Path) -> str:
    import sympy as sp

    try:
        plant = _textbook(vector_field=["y*z", "z + u - y**2"], gains=[["0", "-2"]])()
    except ValueError as exc:
        return f"silent-wrong: a plain expression string was refused ({str(exc)[:100]})"
    y, z, u = sp.symbols("y z u")
    same = list(plant.spec.vector_field) == [y * z, z + u - y**2]
    return "clean" if same else f"silent-wrong: read as {list(plant.spec.vector_field)}"


# ----------------------------------------------------------------------------- 2. lock files


def _notes(folder: Path) -> Path:
    notes = folder / "notes.txt"
    notes.write_text("my notes\n")
    return notes


@attempt("lock files", "symlinked lock, train")
def _lock_symlink_train(folder: Path) -> str:
    notes = _notes(folder)
    run = folder / "R"
    run.mkdir()
    (run / ".etc-gym.lock").symlink_to(notes)
    code, _, err = cli("train", *QUICK_TRAIN, "--out", str(run))
    if notes.read_text() != "my notes\n":
        return f"silent-wrong: the file behind the link was overwritten (exit {code}, now {notes.read_text()!r:.60})"
    return "clean" if code == 2 and "error:" in err else f"silent-wrong: exit {code}"


@attempt("lock files", "hard-linked lock, sweep")
def _lock_hardlink_sweep(folder: Path) -> str:
    notes = _notes(folder)
    out = folder / "S"
    out.mkdir()
    os.link(notes, out / ".etc-gym.lock")
    argv = ["sweep", "--rules", "sigma_sf", "--sigma-factors", "1", "--update-cost-factors", "--eval-states", "0"]
    code, _, _ = cli(*argv, "--horizon", "0.05", "--out", str(out), "--no-progress")
    if notes.read_text() != "my notes\n":
        return f"silent-wrong: the linked file was overwritten (exit {code})"
    return "clean" if code == 2 else f"silent-wrong: exit {code}"


@attempt("lock files", "FIFO as the lock")
def _lock_fifo(folder: Path) -> str:
    from etc_gym.locks import FolderLock

    os.mkfifo(folder / ".etc-gym.lock")
    return refused(lambda: FolderLock(folder, "training run").acquire(), (ValueError, RuntimeError))


# ----------------------------------------------------------------------------- 3. a lock over the whole command


def _trained_trigger(folder: Path) -> Path:
    """A small Example 1 trigger file (an untrained network, 8 hidden units)."""
    from stable_baselines3 import PPO

    from etc_gym.agents import LearnedTrigger
    from etc_gym.envs.etc_env import EventTriggeredEnv
    from etc_gym.plants import get_plant

    plant = get_plant("example1")
    model = PPO(
        "MlpPolicy", EventTriggeredEnv(plant), n_steps=64, seed=0, device="cpu", policy_kwargs={"net_arch": [8]}
    )
    metadata = {"update_cost": 0.01, "seed": 0, "train_dt": 0.015, "shield_rho": None}
    return LearnedTrigger(model, plant, metadata=metadata).save(folder / "trigger.zip")


_MAIN = "import sys; from etc_gym.cli import main; sys.exit(main(sys.argv[1:]))"


@attempt("whole-command lock", "second writer during the comparison")
def _lock_gap(folder: Path) -> str:
    from etc_gym.locks import FolderLock, FolderLockedError

    train = ("train", "--timesteps", "256", "--n-envs", "2", "--no-progress", "--out", "X")
    first = python(_MAIN, *train, cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        assert first.stdout is not None
        line = first.stdout.readline()
        if not line.startswith("trained"):
            return f"silent-wrong: the first run printed {line[:100]!r}"
        # What a second `etc-gym train --seed 1 --out X` would do first, while the first writes its comparison.
        second = FolderLock(folder / "X", "training run")
        try:
            second.acquire()
        except FolderLockedError:
            return "clean" if first.poll() is None else "silent-wrong: the first run ended first (no gap tested)"
        second.release()
        return "silent-wrong: the folder was free while the first run wrote its comparison (a second run is accepted)"
    finally:
        first.kill()
        first.wait()


def _into_busy_folder(folder: Path, command: Callable[[Path], list[str]]) -> str:
    """Clean when ``command(busy)``, run while another writer holds ``busy``, is refused and writes nothing there."""
    from etc_gym.locks import FolderLock

    busy = folder / "busy"
    argv = command(busy)
    with FolderLock(busy, "training run"):
        code, _, err = cli(*argv)
        written = sorted(p.name for p in busy.iterdir() if p.name != ".etc-gym.lock")
    if written:
        return f"silent-wrong: {argv[0]} wrote {written} into a folder another writer holds (exit {code})"
    return "clean" if code == 2 and "in use" in err else f"silent-wrong: exit {code}"


@attempt("whole-command lock", "evaluate --out a busy folder")
def _lock_evaluate(folder: Path) -> str:
    trigger = str(_trained_trigger(folder))
    return _into_busy_folder(
        folder,
        lambda busy: [
            "evaluate",
            "--model",
            trigger,
            "--out",
            str(busy),
            "--no-sweep",
            "--no-certified",
            "--no-progress",
        ],
    )


@attempt("whole-command lock", "reproduce --out a busy folder")
def _lock_reproduce(folder: Path) -> str:
    return _into_busy_folder(
        folder, lambda busy: ["reproduce", "--quick", "--no-plots", "--workers", "1", "--out", str(busy)]
    )


@attempt("whole-command lock", "convert-trigger into a busy folder")
def _lock_convert(folder: Path) -> str:
    old = str(_old_trigger(folder, evil=False))
    return _into_busy_folder(folder, lambda busy: ["convert-trigger", old, str(busy / "new.zip"), *_trust()])


# ----------------------------------------------------------------------------- 4. convert-trigger


@cache
def _trust_flags() -> tuple[str, ...]:
    code, out, _ = cli("convert-trigger", "--help")
    return ("--trust",) if "--trust" in out else ()


def _trust() -> tuple[str, ...]:
    """The command's opt-in to unpickle a trusted file (none on the code before it had one)."""
    return _trust_flags()


def _sb3_model() -> Any:
    from stable_baselines3 import PPO

    from etc_gym.envs.etc_env import EventTriggeredEnv
    from etc_gym.plants import get_plant

    return PPO("MlpPolicy", EventTriggeredEnv(get_plant("example1")), n_steps=64, seed=0, device="cpu")


def _evil_sb3(folder: Path) -> Path:
    from hostile_files import evil_sb3_zip

    path = folder / "evil_model.zip"
    path.write_bytes(evil_sb3_zip(_sb3_model(), Path(PWNED)))
    return path


def _old_trigger(folder: Path, evil: bool) -> Path:
    from hostile_files import evil_sb3_zip, sb3_bytes
    from test_safe_files import old_trigger_bytes

    model = _sb3_model()
    inner = evil_sb3_zip(model, Path(PWNED)) if evil else sb3_bytes(model)
    path = folder / ("evil_trigger.zip" if evil else "old_trigger.zip")
    path.write_bytes(old_trigger_bytes(inner, np.zeros(8), np.ones(8)))
    return path


def _evil_pickle(folder: Path) -> Path:
    import pickle

    from hostile_files import Payload

    path = folder / "vecnormalize.pkl"
    path.write_bytes(pickle.dumps(Payload(Path(PWNED))))
    return path


@attempt("convert-trigger", "plain SB3 model without --plant")
def _convert_no_plant(folder: Path) -> str:
    return cli_refused("convert-trigger", str(_evil_sb3(folder)), "new.zip", *_trust())


@attempt("convert-trigger", "plain SB3 model with a wrong --plant")
def _convert_wrong_plant(folder: Path) -> str:
    return cli_refused("convert-trigger", str(_evil_sb3(folder)), "new.zip", "--plant", "mip", *_trust())


@attempt("convert-trigger", "old trigger with --vecnormalize evil.pkl")
def _convert_vecnormalize(folder: Path) -> str:
    old, pkl = _old_trigger(folder, evil=True), _evil_pickle(folder)
    return cli_refused("convert-trigger", str(old), "new.zip", "--vecnormalize", str(pkl), *_trust())


@attempt("convert-trigger", "old trigger without an opt-in")
def _convert_no_opt_in(folder: Path) -> str:
    return cli_refused("convert-trigger", str(_old_trigger(folder, evil=True)), "new.zip")


@attempt("convert-trigger", "plain SB3 model and evil.pkl without an opt-in")
def _convert_sb3_no_opt_in(folder: Path) -> str:
    model, pkl = _evil_sb3(folder), _evil_pickle(folder)
    return cli_refused("convert-trigger", str(model), "new.zip", "--plant", "example1", "--vecnormalize", str(pkl))


# ----------------------------------------------------------------------------- 5. trigger files


def _edit_trigger(folder: Path, edit: Callable[[dict], None] | None = None, **members: bytes) -> Path:
    """The small trigger file with ``trigger.json`` edited and members replaced or added."""
    base = _trained_trigger(folder)
    with zipfile.ZipFile(base) as z:
        content = {n: z.read(n) for n in z.namelist()}
    if edit is not None:
        meta = json.loads(content["trigger.json"])
        edit(meta)
        content["trigger.json"] = json.dumps(meta).encode()
    content.update(members)
    path = folder / "tampered.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, blob in content.items():
            z.writestr(name, blob)
    return path


def _evaluate_refuses(path: Path) -> str:
    return cli_refused("evaluate", "--model", str(path), "--out", "E", "--no-sweep", "--no-certified", "--no-progress")


def _set(*keys: str, value: Any) -> Callable[[dict], None]:
    def edit(meta: dict) -> None:
        node = meta
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value

    return edit


@attempt("trigger files", "net_arch [15000, 15000] in a small file")
def _file_huge_arch(folder: Path) -> str:
    return _evaluate_refuses(_edit_trigger(folder, _set("policy", "net_arch", value=[15000, 15000])))


@attempt("trigger files", "net_arch [1e7, 1e7]")
def _file_float_arch(folder: Path) -> str:
    return _evaluate_refuses(_edit_trigger(folder, _set("policy", "net_arch", value=[10**7, 10**7])))


@attempt("trigger files", "action_n 1e9")
def _file_actions(folder: Path) -> str:
    return _evaluate_refuses(_edit_trigger(folder, _set("action_n", value=10**9)))


@attempt("trigger files", "npy header of shape (10**13,)")
def _file_npy_header(folder: Path) -> str:
    header = {"descr": "<f4", "fortran_order": False, "shape": (10**13,)}
    npy = io.BytesIO()
    np.lib.format.write_array_header_1_0(npy, header)
    npy.write(b"\0" * 64)
    npz = io.BytesIO()
    with zipfile.ZipFile(npz, "w") as z:
        z.writestr("action_net.weight.npy", npy.getvalue())
    return _evaluate_refuses(_edit_trigger(folder, **{"policy.npz": npz.getvalue()}))


@attempt("trigger files", "200,000 nested [")
def _file_nesting(folder: Path) -> str:
    return _evaluate_refuses(_edit_trigger(folder, **{"trigger.json": b"[" * 200_000 + b"]" * 200_000}))


@attempt("trigger files", "metadata.shield_rho [1]")
def _file_shield_rho(folder: Path) -> str:
    return _evaluate_refuses(_edit_trigger(folder, _set("metadata", "shield_rho", value=[1])))


@attempt("trigger files", "optimizer_kwargs.lr")
def _file_lr(folder: Path) -> str:
    return _evaluate_refuses(_edit_trigger(folder, _set("policy", "optimizer_kwargs", "lr", value=0.1)))


@attempt("trigger files", "100,000 extra members")
def _file_members(folder: Path) -> str:
    path = _edit_trigger(folder)
    with zipfile.ZipFile(path, "a", zipfile.ZIP_STORED) as z:  # stored: 100,000 members in a few seconds
        for i in range(100_000):
            z.writestr(f"extra{i:06d}.txt", b"")
    return _evaluate_refuses(path)


# ----------------------------------------------------------------------------- 6. metadata and run state


def _loads(path: Path) -> str:
    from etc_gym.agents import load_trigger

    return refused(lambda: load_trigger(path))


@attempt("metadata and run state", "train_dt -1")
def _meta_negative_dt(folder: Path) -> str:
    return _loads(_edit_trigger(folder, _set("metadata", "train_dt", value=-1.0)))


@attempt("metadata and run state", "train_dt 0")
def _meta_zero_dt(folder: Path) -> str:
    return _loads(_edit_trigger(folder, _set("metadata", "train_dt", value=0.0)))


@attempt("metadata and run state", "weights of 3e38")
def _meta_huge_weights(folder: Path) -> str:
    base = _trained_trigger(folder)
    with zipfile.ZipFile(base) as z:
        arrays = dict(np.load(io.BytesIO(z.read("policy.npz"))))
    arrays = {k: np.full_like(v, 3e38) for k, v in arrays.items()}
    npz = io.BytesIO()
    np.savez(npz, **arrays)
    return _loads(_edit_trigger(folder, **{"policy.npz": npz.getvalue()}))


@cache
def _checkpoint_bytes() -> bytes:
    """A real checkpoint of a tiny Example 1 run (made once per process)."""
    import tempfile

    from etc_gym.agents import train_trigger
    from etc_gym.agents.hyperparams import HYPERPARAMS
    from etc_gym.agents.train_settings import QUIET, TrainSettings
    from etc_gym.plants import get_plant

    hp = HYPERPARAMS["example1"].with_overrides(
        total_timesteps=128,
        n_envs=2,
        n_steps=64,
        batch_size=64,
        eval_freq=10**6,
        eval_horizon=0.5,
        n_validation_states=1,
    )
    with tempfile.TemporaryDirectory() as run:
        train_trigger(get_plant("example1"), out_dir=run, settings=TrainSettings(hyperparams=hp), report=QUIET)
        return (Path(run) / "checkpoint.zip").read_bytes()


def _resume_refuses(folder: Path, edit: Callable[[dict], None], whole: bool = False) -> str:
    """``train --resume`` on a checkpoint whose run state (or, ``whole``, whole ``checkpoint.json``) is edited."""
    with zipfile.ZipFile(io.BytesIO(_checkpoint_bytes())) as z:
        content = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(content["checkpoint.json"])
    edit(meta if whole else meta["run_state"])
    content["checkpoint.json"] = json.dumps(meta).encode()
    run = folder / "R"
    run.mkdir()
    with zipfile.ZipFile(run / "checkpoint.zip", "w", zipfile.ZIP_DEFLATED) as z:
        for name, blob in content.items():
            z.writestr(name, blob)
    before = (run / "checkpoint.zip").read_bytes()
    verdict = cli_refused("train", "--resume", "--out", str(run), "--no-progress", "--no-sweep", "--no-certified")
    if verdict == "clean" and (run / "checkpoint.zip").read_bytes() != before:
        return "silent-wrong: refused after rewriting the checkpoint"
    return verdict


@attempt("metadata and run state", "run_state hyperparams with an unknown key")
def _state_unknown_key(folder: Path) -> str:
    return _resume_refuses(folder, lambda state: state["hyperparams"].update(evil=1))


@attempt("metadata and run state", "run_state gamma 'x'")
def _state_gamma(folder: Path) -> str:
    return _resume_refuses(folder, lambda state: state["hyperparams"].update(gamma="x"))


@attempt("metadata and run state", "run_state n_steps 1e9")
def _state_n_steps(folder: Path) -> str:
    return _resume_refuses(folder, lambda state: state["hyperparams"].update(n_steps=10**9, total_timesteps=10**6))


@attempt("metadata and run state", "a non-numeric learning curve")
def _state_curve(folder: Path) -> str:
    return _resume_refuses(folder, lambda state: state.update(curve=[{"timesteps": 64, "score": "high"}]))


# ----------------------------------------------------------------------------- 7. analysis cache


def _poisoned_cache(folder: Path, edit: Callable[[dict], None]) -> str:
    from etc_gym.plants import BUILTIN_PLANTS, analyze, clear_memory_cache
    from etc_gym.plants.cache import _checksum, cache_path

    with private_cache(folder / "cache"):
        spec, _ = BUILTIN_PLANTS["example1"]()
        fresh = analyze(spec, 2)
        path = cache_path(spec, 2)
        raw = json.loads(path.read_text())
        raw.pop("checksum")
        edit(raw)
        raw["checksum"] = _checksum(raw)  # whoever can write the file can recompute its checksum
        path.write_text(json.dumps(raw))
        clear_memory_cache()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            read = analyze(spec, 2)
        for key in ("K1", "P", "Q", "E", "M"):
            if not np.array_equal(getattr(read, key), getattr(fresh, key)):
                return f"silent-wrong: the poisoned {key} was used"
        if read.reduced_exponent != fresh.reduced_exponent or read.sigma_bound_sigma_sf(
            0.5
        ) != fresh.sigma_bound_sigma_sf(0.5):
            return "silent-wrong: the poisoned p or sigma bound was used"
    return "clean"


@attempt("analysis cache", "K1 = [[0, -200]], checksum recomputed")
def _cache_k1(folder: Path) -> str:
    return _poisoned_cache(folder, _set("K1", value=[[0.0, -200.0]]))


@attempt("analysis cache", "P and Q x100, checksum recomputed")
def _cache_pq(folder: Path) -> str:
    def scale(raw: dict) -> None:
        raw["P"] = (100 * np.array(raw["P"])).tolist()
        raw["Q"] = (100 * np.array(raw["Q"])).tolist()

    return _poisoned_cache(folder, scale)


@attempt("analysis cache", "reduced_exponent 5, checksum recomputed")
def _cache_exponent(folder: Path) -> str:
    return _poisoned_cache(folder, _set("reduced_exponent", value=5))


@attempt("analysis cache", "a FIFO at the cache path")
def _cache_fifo(folder: Path) -> str:
    from etc_gym.plants import BUILTIN_PLANTS, analyze
    from etc_gym.plants.cache import cache_path

    with private_cache(folder / "cache"):
        spec, _ = BUILTIN_PLANTS["example1"]()
        path = cache_path(spec, 2)
        path.parent.mkdir(parents=True, exist_ok=True)
        os.mkfifo(path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            analysis = analyze(spec, 2)  # hangs if the FIFO is opened for reading
    return "clean" if analysis.reduced_exponent == 3 else "silent-wrong: a wrong analysis"


# ----------------------------------------------------------------------------- 8. signals

_PATCHED_MAIN = """
import os, signal, sys
from etc_gym.agents import callbacks
from etc_gym.cli import main
{patch}
sys.exit(main(sys.argv[1:]))
"""
_TRAIN = ("train", "--timesteps", "256", "--n-envs", "2", "--no-progress", "--no-sweep", "--no-certified", "--out", "X")


def _interrupted_run(folder: Path, proc: subprocess.Popen, expected: int) -> str:
    _, err = proc.communicate(timeout=300)
    if proc.returncode != expected:
        return f"silent-wrong: exit {proc.returncode}, expected {expected} ({err.strip()[-150:]!r})"
    if "--resume" not in err:
        return f"silent-wrong: no command to continue the run ({err.strip()[-150:]!r})"
    from etc_gym.agents.checkpoint import read_run_state

    try:
        read_run_state(folder / "X" / "checkpoint.zip")
    except (OSError, ValueError) as exc:
        return f"silent-wrong: no good checkpoint on disk ({str(exc)[:100]})"
    return "clean"


def _signal_inside(folder: Path, method: str, when: str, signum: str, expected: int) -> str:
    """The training command in a subprocess that sends itself ``signum`` in ``callbacks.<method>`` once ``when`` holds."""
    patch = f"""
original = callbacks.{method}
def patched(self, *args):
    if {when}:
        os.kill(os.getpid(), signal.{signum})
    return original(self, *args)
callbacks.{method} = patched
"""
    proc = python(
        _PATCHED_MAIN.format(patch=patch), *_TRAIN, cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    return _interrupted_run(folder, proc, expected)


@attempt("signals", "Ctrl-C in the final validation")
def _signal_final_validation(folder: Path) -> str:
    return _signal_inside(folder, "EvaluationCallback.evaluate_now", "True", "SIGINT", 130)


@attempt("signals", "SIGTERM during training")
def _signal_term_training(folder: Path) -> str:
    # what docker stop and a scheduler's preemption send, in the middle of a rollout
    return _signal_inside(folder, "CheckpointCallback._on_step", "self.num_timesteps == 64", "SIGTERM", 143)


@attempt("signals", "SIGTERM during the comparison")
def _signal_term_comparison(folder: Path) -> str:
    train = [a for a in _TRAIN if a != "--no-certified"]
    proc = python(_PATCHED_MAIN.format(patch=""), *train, cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("trained"):
        proc.kill()
        return f"silent-wrong: training printed {line[:80]!r}"
    time.sleep(0.5)  # inside the comparison
    proc.send_signal(signal.SIGTERM)
    return _interrupted_run(folder, proc, 143)


# ----------------------------------------------------------------------------- 9. non-finite observations


RULES = ("trig_4_simple", "sigma_sf", "remark_prop_3", "imp2", "trig_4", "time_triggered")
"""The six analytic rules of the paper."""


@cache
def _policies() -> dict[str, Any]:
    from stable_baselines3 import PPO

    from etc_gym.agents import LearnedTrigger
    from etc_gym.baselines import make_rule
    from etc_gym.baselines.certified import GreedyCertified
    from etc_gym.baselines.shield import Shield
    from etc_gym.envs.etc_env import EventTriggeredEnv
    from etc_gym.plants import get_plant

    plant = get_plant("example1")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rules = {
            name: make_rule(name, plant) for name in ("trig_4_simple", "sigma_sf", "remark_prop_3", "imp2", "trig_4")
        }
        rules["time_triggered"] = make_rule("time_triggered", plant, period=0.1)
    model = PPO(
        "MlpPolicy", EventTriggeredEnv(plant), n_steps=64, seed=0, device="cpu", policy_kwargs={"net_arch": [8]}
    )
    learned = LearnedTrigger(model, plant)
    return {**rules, "greedy_certified": GreedyCertified(plant), "shield": Shield(learned, plant), "ppo": learned}


def _observation() -> np.ndarray:
    from etc_gym.envs.etc_env import EventTriggeredEnv
    from etc_gym.plants import get_plant

    obs, _ = EventTriggeredEnv(get_plant("example1")).reset(seed=0, options={"initial_set": "paper", "index": 0})
    return obs


def _non_finite(name: str) -> str:
    policy = _policies()[name]
    obs = _observation()
    n = 2
    bad = {
        "NaN state": np.where(np.arange(obs.size) == 0, np.nan, obs),
        "inf error": np.where(np.arange(obs.size) == n, np.inf, obs),
        "NaN time": np.where(np.arange(obs.size) == 2 * n, np.nan, obs),
        "all NaN": np.full(obs.size, np.nan),
        "None array": np.array([None] * obs.size),
    }
    held = []
    for label, observation in bad.items():
        verdict = refused(lambda o=observation: policy.predict(o))
        if verdict != "clean":
            held.append(label)
    return "clean" if not held else f"silent-wrong: decided on {held}"


for _name in (*RULES, "greedy_certified", "shield", "ppo"):
    attempt("non-finite observations", f"{_name}: NaN, inf, None")(lambda folder, name=_name: _non_finite(name))


@attempt("non-finite observations", "empty batches")
def _empty_batch(folder: Path) -> str:
    failed = []
    for name, policy in _policies().items():
        try:
            actions, _ = policy.predict(np.zeros((0, 8), dtype=np.float32))
        except (RuntimeError, ValueError, IndexError) as exc:
            failed.append(f"{name} ({type(exc).__name__})")
            continue
        if np.asarray(actions).shape != (0,):
            failed.append(f"{name} (shape {np.asarray(actions).shape})")
    return "clean" if not failed else f"silent-wrong: {failed}"


# ----------------------------------------------------------------------------- 10. command line

SWEEP = ("sweep", "--rules", "--update-cost-factors", "1", "--seeds", "0", "--timesteps", "64", "--no-progress")


@attempt("command line", 'sweep --ppo-set gamma="x"')
def _cli_ppo_gamma(folder: Path) -> str:
    return cli_refused(*SWEEP, "--ppo-set", 'gamma="x"', "--out", "S", untouched=folder / "S")


@attempt("command line", 'sweep --ppo-set net_arch="ab"')
def _cli_ppo_arch(folder: Path) -> str:
    return cli_refused(*SWEEP, "--ppo-set", 'net_arch="ab"', "--out", "S", untouched=folder / "S")


@attempt("command line", "sweep --seeds -1")
def _cli_negative_seed(folder: Path) -> str:
    argv = [a if a != "0" else "-1" for a in SWEEP]
    return cli_refused(*argv, "--out", "S", untouched=folder / "S")


@attempt("command line", "train --out ''")
def _cli_empty_out(folder: Path) -> str:
    return cli_refused("train", *QUICK_TRAIN, "--out", "", untouched=folder / "runs")


REFUSED_TRAIN = {
    "unknown plant": ("--plant", "pendulum"),
    "timesteps 0": ("--timesteps", "0"),
    "timesteps -5": ("--timesteps", "-5"),
    "timesteps abc": ("--timesteps", "abc"),
    "n-envs 0": ("--n-envs", "0"),
    "n-envs 200000 (a 3 GB rollout)": ("--n-envs", "200000"),
    "seed -1": ("--seed", "-1"),
    "seed 2**33": ("--seed", str(2**33)),
    "update-cost -1": ("--update-cost", "-1"),
    "update-cost nan": ("--update-cost", "nan"),
    "update-cost inf": ("--update-cost", "inf"),
    "shield-rho 1.5": ("--shield-rho", "1.5"),
    "shield-rho -0.1": ("--shield-rho", "-0.1"),
    "shield-rho nan": ("--shield-rho", "nan"),
    "unknown scenario": ("--scenarios", "nowhere"),
    "scenario-scale 0": ("--scenarios", "noisy", "--scenario-scale", "0"),
    "scenario-scale nan": ("--scenarios", "noisy", "--scenario-scale", "nan"),
    "scenario-scale alone": ("--scenario-scale", "2"),
    "robust and shielded": ("--robust", "--shield-rho", "0.5"),
    "resume without checkpoint": ("--resume",),
    "unknown option": ("--learning-rate", "1"),
    "out is a file": ("--out", "a_file"),
}


def _refused_train(folder: Path, args: tuple[str, ...]) -> str:
    (folder / "a_file").write_text("not a folder")
    out = () if "--out" in args else ("--out", "X")
    return cli_refused("train", *QUICK_TRAIN, *args, *out, untouched=folder / "X")


for _label, _args in REFUSED_TRAIN.items():
    attempt("command line", f"train refused: {_label}")(lambda folder, args=_args: _refused_train(folder, args))


def _sweep_folder_with(folder: Path, record: Callable[[dict], str | bytes]) -> str:
    """A sweep folder with one finished trial whose record is replaced by ``record(good)``; reading the
    folder again (``sweep --dry-run``, what every run does first) must ignore it, naming the file."""
    from etc_gym.experiments.sweep import expand_grid, run_trial
    from etc_gym.plants import get_plant

    plant = get_plant("example1")
    trials = expand_grid(plants=[plant], rules=["sigma_sf"], sigma_factors=[1.0], eval_states=0, horizon=0.05)
    out = folder / "S"
    run_trial(trials[0], plant, out)  # the record a finished trial leaves
    path = next((out / "trials").glob("*.json"))
    good = json.loads(path.read_text())
    text = record(good)
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    argv = ["sweep", "--rules", "sigma_sf", "--sigma-factors", "1", "--update-cost-factors", "--eval-states", "0"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, out_text, _ = cli(*argv, "--horizon", "0.05", "--out", str(out), "--dry-run")
    named = [w for w in caught if "RecordWarning" in type(w.message).__name__ and path.name in str(w.message)]
    runs_again = code == 0 and f"{trials[0].trial_id}  to run" in out_text
    if not (named and runs_again):
        return f"silent-wrong: the record was {'used' if not runs_again else 'dropped'} without a warning naming it"
    return "clean"


@attempt("command line", "a deeply nested sweep record")
def _record_nested(folder: Path) -> str:
    return _sweep_folder_with(folder, lambda good: "[" * 100_000 + "]" * 100_000)


def _with_metric(name: str, value: Any) -> Callable[[dict], str]:
    def edit(good: dict) -> str:
        good["metrics"][name] = value
        return json.dumps(good)  # allow_nan: NaN and Infinity as Python's json writes them

    return edit


for _label, _metric, _value in (
    ("a NaN metric", "updates_mean", float("nan")),
    ("an infinite metric", "cost_ratio_mean", float("inf")),
    ("an invented metric", "success_rate", 1.0),
):
    attempt("command line", f"a sweep record with {_label}")(
        lambda folder, metric=_metric, value=_value: _sweep_folder_with(folder, _with_metric(metric, value))
    )


# ----------------------------------------------------------------------------- 11. Ray


def _descendants(pid: int) -> dict[int, str]:
    """Live descendants of ``pid``: pid -> command line."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z":
                parents[int(entry.name)] = int(fields[1])
    found: dict[int, str] = {}
    todo = [p for p, parent in parents.items() if parent == pid]
    while todo:
        child = todo.pop()
        if child in found:
            continue
        try:
            found[child] = (Path("/proc") / str(child) / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            found[child] = ""
        todo.extend(p for p, parent in parents.items() if parent == child)
    return found


def _running(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@attempt("ray", "kill -9 of a Ray sweep")
def _ray_kill(folder: Path) -> str:
    argv = ["sweep", "--backend", "ray", "--rules", "sigma_sf", "--sigma-factors", "1", "2", "4", "8"]
    argv += ["--update-cost-factors", "--eval-states", "1", "--horizon", "20", "--out", "S", "--no-progress"]
    driver = python(_MAIN, *argv, cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        helpers: dict[int, str] = {}
        while not any("DashboardAgent" in c for c in helpers.values()) or not any(
            "RuntimeEnvAgent" in c for c in helpers.values()
        ):
            if driver.poll() is not None or time.monotonic() > deadline:
                return "silent-wrong: Ray's helpers never started"
            time.sleep(0.5)
            helpers = _descendants(driver.pid)
        time.sleep(1.0)
        helpers = _descendants(driver.pid)
    finally:
        driver.send_signal(signal.SIGKILL)
        driver.wait()
    deadline = time.monotonic() + 15
    while any(_running(p) for p in helpers) and time.monotonic() < deadline:
        time.sleep(0.25)
    left = sorted({helpers[p].split()[0] for p in helpers if _running(p)})
    for pid in helpers:  # the test's own leftovers, by pid
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    return "clean" if not left else f"silent-wrong: alive 15 s after the driver: {left}"


# ============================================================================= issue 32: doors 8-14
#
# The attempts below reproduce the open doors of issue 32 (an outsider's attacks on the code after
# the first hostile-input work).  A few of them do unbounded work on the code before the fix
# (a plant string that asks for a billion-factor product, a sweep of a billion evaluation
# states): they run behind :func:`memory_fence`, so that on the old code they end in a
# ``MemoryError`` (a traceback) instead of taking the machine's memory.


def _vm_size() -> int:
    """Bytes of this process's address space now (``VmSize`` of ``/proc/self/status``)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


@contextlib.contextmanager
def memory_fence(extra: int = 3 * 1024**3):
    """Inside the block, this process may grow its address space by ``extra`` bytes at most (``RLIMIT_AS``)."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = _vm_size() + extra
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def _last_line(text: str) -> str:
    return (text.strip().splitlines() or ["(no output)"])[-1][:150]


# ----------------------------------------------------------------------------- 12. the JIT cache (door 8)

_STEP = """
import numpy as np
from etc_gym.envs.vector_env import EventTriggeredVectorEnv
from etc_gym.plants import get_plant
env = EventTriggeredVectorEnv(get_plant("example1"), num_envs=2)
env.reset(seed=0)
env.step(np.zeros(2, dtype=np.int64))
print("stepped", flush=True)
"""


def _batched_step(folder: Path, cache: Path, umask: int | None = None, **variables: str) -> subprocess.CompletedProcess:
    """A batched step of Example 1 (the compiled loop, cached in ``cache``) in a fresh process."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CACHE")}
    env.update(PYTHONPATH=os.pathsep.join(p for p in sys.path if p), OMP_NUM_THREADS="1", ETC_GYM_CACHE=str(cache))
    env.update(variables)
    return subprocess.run(
        [sys.executable, "-c", _STEP],
        cwd=folder,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=None if umask is None else (lambda: os.umask(umask)),
    )


def _payload() -> bytes:
    import pickle

    from hostile_files import Payload

    return pickle.dumps(Payload(Path.cwd() / PWNED))


def _others_can(path: Path, write: bool, top: Path) -> bool:
    """Whether another user could write ``path`` (a file) or create files in it (a folder), given that
    the folders above ``top`` let everyone through (as ``~`` and ``~/.cache`` usually do)."""
    import stat

    info = path.lstat()
    if write and not info.st_mode & stat.S_IWOTH:
        return False
    if stat.S_ISDIR(info.st_mode) and not info.st_mode & stat.S_IXOTH:
        return False
    for parent in path.parents:  # every folder from top down must let others through
        if not parent.stat().st_mode & stat.S_IXOTH:
            return False
        if parent == top:
            break
    return True


def _plant_where_others_can(cache: Path) -> int:
    """What another user would do: replace every numba index file they can write, or whose folder they can
    write, with a pickle that runs code; returns how many were planted."""
    payload, planted = _payload(), 0
    for index in cache.rglob("*.nbi"):
        if _others_can(index, write=True, top=cache) or _others_can(index.parent, write=True, top=cache):
            index.unlink()
            index.write_bytes(payload)
            planted += 1
    return planted


def _user_made_cache(cache: Path) -> None:
    """The cache folder and its ``jit`` folder as a user's ``mkdir -p`` makes them (mode 755: writable by
    the user alone, which the cache's check accepts)."""
    (cache / "jit").mkdir(parents=True)
    os.chmod(cache, 0o755)
    os.chmod(cache / "jit", 0o755)


def _step_verdict(second: subprocess.CompletedProcess, planted: int) -> str:
    if second.returncode != 0 or "stepped" not in second.stdout:
        return f"silent-wrong: the batched step failed ({_last_line(second.stderr)})"
    return "clean"  # a payload that ran left PWNED (the harness sees it)


@attempt("JIT cache", "pickles planted in a __pycache__ made under umask 000")
def _jit_umask(folder: Path) -> str:
    cache = folder / "cache"
    _user_made_cache(cache)
    first = _batched_step(folder, cache, umask=0)
    if first.returncode != 0:
        return f"silent-wrong: the first step failed ({_last_line(first.stderr)})"
    planted = _plant_where_others_can(cache)
    return _step_verdict(_batched_step(folder, cache), planted)


@attempt("JIT cache", "pickles planted in a __pycache__ of mode 777")
def _jit_open_pycache(folder: Path) -> str:
    cache = folder / "cache"
    _user_made_cache(cache)
    first = _batched_step(folder, cache)
    if first.returncode != 0:
        return f"silent-wrong: the first step failed ({_last_line(first.stderr)})"
    pycache = cache / "jit" / "__pycache__"
    if not pycache.is_dir():
        return "silent-wrong: no numba cache was written (nothing to attack)"
    os.chmod(pycache, 0o777)  # what numba makes under umask 000 (etc-gym before the fix)
    planted = _plant_where_others_can(cache)
    return _step_verdict(_batched_step(folder, cache), planted)


@attempt("JIT cache", "NUMBA_CACHE_DIR in a shared mode-1777 folder, planted")
def _jit_numba_cache_dir(folder: Path) -> str:
    import hashlib

    scratch = folder / "attacker"  # the attacker runs the same version to learn the file names
    if _batched_step(folder, scratch).returncode != 0:
        return "silent-wrong: the attacker's own step failed"
    names = [p.name for p in (scratch / "jit" / "__pycache__").glob("*.nbi")]
    cache = folder / "cache"
    shared = folder / "shared"
    shared.mkdir()
    os.chmod(shared, 0o1777)
    jit = os.path.abspath(str(cache / "jit"))
    planted = shared / f"jit_{hashlib.sha1(jit.encode()).hexdigest()}"  # numba's predictable subfolder
    planted.mkdir()
    os.chmod(planted, 0o777)
    for name in names:
        (planted / name).write_bytes(_payload())
    return _step_verdict(_batched_step(folder, cache, NUMBA_CACHE_DIR=str(shared)), len(names))


# ----------------------------------------------------------------------------- 13. sizes (door 9)


def _plant_refused(vector_field: list[str]) -> str:
    with memory_fence():
        return refused(_textbook(vector_field=vector_field))


@attempt("sizes", "y*z + y**10**9")
def _size_power_billion(folder: Path) -> str:
    return _plant_refused(["y*z + y**10**9", "z+u-y**2"])


@attempt("sizes", "y**100000")
def _size_power_large(folder: Path) -> str:
    return _plant_refused(["y*z + y**100000", "z+u-y**2"])


@attempt("sizes", "y**(10**50)")
def _size_power_huge(folder: Path) -> str:
    return _plant_refused(["y*z + y**(10**50)", "z+u-y**2"])


@attempt("sizes", "(y**64)**64 (the powers combined)")
def _size_power_combined(folder: Path) -> str:
    return _plant_refused(["y*z + (y**64)**64", "z+u-y**2"])


@attempt("sizes", "powers of sums nested 6 deep")
def _size_nested_powers(folder: Path) -> str:
    nested = "y"
    for _ in range(6):
        nested = f"({nested}**8+1)"
    return _plant_refused([f"y*z + 0.001*{nested}", "z+u-y**2"])


@attempt("sizes", "tanh nested 12 deep")
def _size_tanh_nesting(folder: Path) -> str:
    return _plant_refused(["y*z", "z + u - y**2 + " + "tanh(" * 12 + "y" + ")" * 12 + "*z"])


@attempt("sizes", "sweep --eval-states 1000000000")
def _size_eval_states(folder: Path) -> str:
    argv = ["sweep", "--rules", "sigma_sf", "--sigma-factors", "1", "--update-cost-factors", "--horizon", "0.05"]
    with memory_fence():
        return cli_refused(*argv, "--eval-states", "1000000000", "--out", "S", "--no-progress", untouched=folder / "S")


# ----------------------------------------------------------------------------- 14. nested folders (door 10)

_HOLD = """
import sys, time
from etc_gym.locks import FolderLock
FolderLock(sys.argv[1], "training run").acquire()
print("held", flush=True)
time.sleep(600)
"""


@contextlib.contextmanager
def _held_elsewhere(folder: Path):
    """``folder`` locked by another process for the block."""
    holder = python(_HOLD, str(folder), cwd=Path.cwd(), stdout=subprocess.PIPE)
    try:
        assert holder.stdout is not None
        if holder.stdout.readline().strip() != "held":
            raise RuntimeError("the holder did not take the lock")
        yield holder
    finally:
        holder.kill()
        holder.wait()


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@attempt("whole-command lock", "train --out X/events while another run holds X")
def _lock_nested_out(folder: Path) -> str:
    (folder / "X").mkdir()
    with _held_elsewhere(folder / "X"):
        code, _, err = cli("train", *QUICK_TRAIN, "--event-timesteps", "0", "--out", str(folder / "X" / "events"))
    written = (folder / "X" / "events").exists()
    if code == 2 and "in use" in err and not written:
        return "clean"
    return f"silent-wrong: a run inside a folder another run holds: exit {code}, wrote X/events: {written}"


@attempt("whole-command lock", "sweep --out S/trials while another sweep holds S")
def _lock_nested_sweep(folder: Path) -> str:
    (folder / "S").mkdir()
    argv = ["sweep", "--rules", "sigma_sf", "--sigma-factors", "1", "--update-cost-factors", "--eval-states", "0"]
    with _held_elsewhere(folder / "S"):
        code, _, err = cli(*argv, "--horizon", "0.05", "--out", str(folder / "S" / "trials"), "--no-progress")
    written = (folder / "S" / "trials").exists()
    if code == 2 and "in use" in err and not written:
        return "clean"
    return f"silent-wrong: a sweep inside a folder another sweep holds: exit {code}, wrote S/trials: {written}"


@attempt("whole-command lock", "train --out X while another run holds X/events")
def _lock_parent_out(folder: Path) -> str:
    (folder / "X" / "events").mkdir(parents=True)
    (folder / "X" / ".etc-gym.lock").write_text("")  # X is a run folder of an earlier run (its lock, released)
    with _held_elsewhere(folder / "X" / "events"):
        code, _, err = cli("train", *QUICK_TRAIN, "--event-timesteps", "64", "--out", str(folder / "X"))
    written = sorted(p.name for p in (folder / "X").iterdir() if p.name not in ("events", ".etc-gym.lock"))
    if code == 2 and "in use" in err and not written:
        return "clean"
    return f"silent-wrong: exit {code}; the run wrote {written} before meeting the held X/events"


@attempt("whole-command lock", "second run on X/events after the event-level stage")
def _lock_events_gap(folder: Path) -> str:
    from etc_gym.locks import FolderLock, FolderLockedError

    train = ("train", "--timesteps", "256", "--n-envs", "2", "--event-timesteps", "64", "--no-progress", "--out", "X")
    first = python(_MAIN, *train, cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        assert first.stdout is not None
        for line in first.stdout:
            if line.startswith("trained the event-level trigger"):
                break
        else:
            return "silent-wrong: the first run never trained its event-level trigger"
        before = _snapshot(folder / "X" / "events")
        second = FolderLock(folder / "X" / "events", "training run")  # what `train --out X/events` takes first
        try:
            second.acquire()
        except FolderLockedError:
            return "clean" if first.poll() is None else "silent-wrong: the first run ended first (no gap tested)"
        second.release()
        after = _snapshot(folder / "X" / "events")
        if before != after:
            return "data-lost: the first run's event-level files changed"
        return "data-lost: X/events was free while the first run went on (a second run replaces its trigger)"
    finally:
        first.kill()
        first.wait()


# ----------------------------------------------------------------------------- 15. signals (door 11)


_TRAIN_CHECK_ONLY = (*_TRAIN, "--event-timesteps", "0")
"""The training command of the signal attempts, without its event-level stage (a lost signal: exit 0)."""


def _signal_patched(folder: Path, patch: str, expected: int = 143) -> str:
    proc = python(
        _PATCHED_MAIN.format(patch=patch),
        *_TRAIN_CHECK_ONLY,
        cwd=folder,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    return _interrupted_run(folder, proc, expected)


_IN_DEL = """
class Dropped:
    def __del__(self):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):  # the handler runs here, inside __del__
            pass
original = callbacks.CheckpointCallback._on_step
def patched(self, *args):
    if self.num_timesteps == 64:
        Dropped()
    return original(self, *args)
callbacks.CheckpointCallback._on_step = patched
"""

_IN_WEAKREF = """
import weakref
class Thing:
    pass
def gone(ref):
    os.kill(os.getpid(), signal.SIGTERM)
    for _ in range(1000):  # the handler runs here, inside the weakref callback
        pass
refs = []
original = callbacks.CheckpointCallback._on_step
def patched(self, *args):
    if self.num_timesteps == 64:
        thing = Thing()
        refs.append(weakref.ref(thing, gone))
        del thing
    return original(self, *args)
callbacks.CheckpointCallback._on_step = patched
"""

_IN_IMPORT = """
import importlib.abc
class Finder(importlib.abc.MetaPathFinder):
    sent = False
    def find_spec(self, name, path=None, target=None):
        if name == "torch._C" and not Finder.sent:
            Finder.sent = True
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler runs here, inside torch's import
                pass
        return None
sys.meta_path.insert(0, Finder())
"""


@attempt("signals", "SIGTERM inside a __del__ during training")
def _signal_in_del(folder: Path) -> str:
    return _signal_patched(folder, _IN_DEL)


@attempt("signals", "SIGTERM inside a weakref callback during training")
def _signal_in_weakref(folder: Path) -> str:
    return _signal_patched(folder, _IN_WEAKREF)


@attempt("signals", "SIGTERM during torch's import")
def _signal_in_import(folder: Path) -> str:
    proc = python(
        _PATCHED_MAIN.format(patch="").replace("from etc_gym.agents import callbacks\n", _IN_IMPORT),
        *_TRAIN_CHECK_ONLY,
        cwd=folder,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    _, err = proc.communicate(timeout=300)
    if proc.returncode != 143:
        return f"silent-wrong: exit {proc.returncode}, expected 143 ({_last_line(err)!r})"
    if "Traceback" in err or "Exception ignored" in err:
        return f"silent-wrong: a traceback on the way out ({_last_line(err)!r})"
    return "clean"


# ----------------------------------------------------------------------------- 16. numbers in files (door 12)

_HUGE = 10**400  # a JSON integer of 401 digits: no float holds it


def _event_trigger(folder: Path, holds: list[int] | None = None, lookahead: bool = False) -> Path:
    """A small event-level Example 1 trigger file (an untrained network with one action per hold)."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    from etc_gym.agents import LearnedTrigger
    from etc_gym.plants import get_plant

    plant = get_plant("example1")
    holds = holds or [1, 8]
    d = 2 * plant.n + 4 + (len(holds) if lookahead else 0)

    class Box(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(d,), dtype=np.float32)
        action_space = gym.spaces.Discrete(len(holds))

        def reset(self, *, seed=None, options=None):
            return np.zeros(d, dtype=np.float32), {}

        def step(self, action):
            return np.zeros(d, dtype=np.float32), 0.0, True, False, {}

    model = PPO("MlpPolicy", Box(), n_steps=64, seed=0, device="cpu", policy_kwargs={"net_arch": [8]})
    metadata = {
        "update_cost": 1.0,
        "seed": 0,
        "train_dt": 0.003,
        "shield_rho": 0.0,
        "decisions": "event",
        "hold_mode": "steps",
        "hold_steps": holds,
        "longest_hold_steps": max(holds),
        "lookahead": lookahead,
    }
    return LearnedTrigger(model, plant, metadata=metadata).save(folder / "event_trigger.zip")


def _edit_file(base: Path, edit: Callable[[dict], None], member: str = "trigger.json") -> Path:
    with zipfile.ZipFile(base) as z:
        content = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(content[member])
    edit(meta)
    content[member] = json.dumps(meta).encode()
    path = base.with_name("tampered.zip")
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, blob in content.items():
            z.writestr(name, blob)
    return path


def _evaluate_refuses_first(path: Path) -> str:
    """``evaluate`` refuses the file with one line before it creates its output folder."""
    return cli_refused(
        "evaluate",
        "--model",
        str(path),
        "--out",
        "E",
        "--no-sweep",
        "--no-certified",
        "--no-progress",
        untouched=Path.cwd() / "E",
    )


for _label, _keys in (
    ("metadata.update_cost", ("metadata", "update_cost")),
    ("metadata.shield_rho", ("metadata", "shield_rho")),
    ("metadata.train_dt", ("metadata", "train_dt")),
    ("policy.log_std_init", ("policy", "log_std_init")),
    ("policy.optimizer_kwargs.eps", ("policy", "optimizer_kwargs", "eps")),
):
    attempt("numbers in files", f"{_label} of 401 digits")(
        lambda folder, keys=_keys: _evaluate_refuses_first(_edit_trigger(folder, _set(*keys, value=_HUGE)))
    )


@attempt("numbers in files", "observation_space.low[0] of 401 digits")
def _number_low(folder: Path) -> str:
    def edit(meta: dict) -> None:
        meta["observation_space"]["low"][0] = -_HUGE

    return _evaluate_refuses_first(_edit_trigger(folder, edit))


def _resume_refuses_meta(folder: Path, edit: Callable[[dict], None]) -> str:
    return _resume_refuses(folder, edit, whole=True)


@attempt("numbers in files", "checkpoint algorithm.gamma of 401 digits")
def _number_checkpoint_gamma(folder: Path) -> str:
    return _resume_refuses_meta(folder, lambda meta: meta["algorithm"].update(gamma=_HUGE))


@attempt("numbers in files", "checkpoint run_state hyperparams.gamma of 401 digits")
def _number_state_gamma(folder: Path) -> str:
    return _resume_refuses(folder, lambda state: state["hyperparams"].update(gamma=_HUGE))


@attempt("numbers in files", "checkpoint run_state hyperparams.total_timesteps 10**30")
def _number_state_timesteps(folder: Path) -> str:
    return _resume_refuses(folder, lambda state: state["hyperparams"].update(total_timesteps=10**30))


@attempt("numbers in files", "sweep --ppo-set gamma=<401 digits>")
def _number_ppo_set(folder: Path) -> str:
    return cli_refused(*SWEEP, "--ppo-set", f"gamma={_HUGE}", "--out", "S", untouched=folder / "S")


def _event_file_refused(folder: Path, edit: Callable[[dict], None], **kwargs: Any) -> str:
    return _evaluate_refuses_first(_edit_file(_event_trigger(folder, **kwargs), edit))


@attempt("numbers in files", "event-level longest_hold_steps 10**400")
def _number_longest(folder: Path) -> str:
    return _event_file_refused(folder, _set("metadata", "longest_hold_steps", value=_HUGE))


@attempt("numbers in files", "event-level train_dt 1e300")
def _number_event_dt(folder: Path) -> str:
    return _event_file_refused(folder, _set("metadata", "train_dt", value=1e300))


@attempt("numbers in files", "event-level hold_mode steps with lookahead")
def _number_steps_lookahead(folder: Path) -> str:
    return _evaluate_refuses_first(_event_trigger(folder, lookahead=True))


def _lock_with(folder: Path, holder: str) -> Path:
    from etc_gym.locks import LOCK_NAME

    run = folder / "X"
    run.mkdir(exist_ok=True)
    (run / LOCK_NAME).write_text(holder)
    return run


def _stale_lock_taken(folder: Path, holder: str) -> str:
    from etc_gym.locks import FolderLock

    run = _lock_with(folder, holder)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), FolderLock(run, "training run"):
        pass
    note = err.getvalue()
    if "\n" in note.strip() or len(note) > MAX_ERROR_CHARS:
        return f"silent-wrong: a note of {len(note)} characters"
    return "clean"


def _busy_lock_refused(folder: Path, holder: str) -> str:
    """The folder's lock is held by another process whose lock file says ``holder``."""
    from etc_gym.locks import LOCK_NAME, FolderLock

    run = folder / "X"
    run.mkdir(exist_ok=True)
    with _held_elsewhere(run):
        (run / LOCK_NAME).write_text(holder)  # the holder's record, as a tampered or a buggy writer left it
        return refused(lambda: FolderLock(run, "training run").acquire(), (RuntimeError, ValueError))


def _holder(**changes: Any) -> str:
    import socket

    record = {"pid": 999_999, "host": socket.gethostname(), "started": 1.0, "purpose": "training run", "command": "x"}
    record.update(changes)
    return json.dumps(record)


@attempt("numbers in files", "a stale lock started at 1e400")
def _number_lock_started(folder: Path) -> str:
    return _stale_lock_taken(folder, _holder(started=1.0).replace('"started": 1.0', '"started": 1e400'))


@attempt("numbers in files", "a stale lock started at NaN")
def _number_lock_nan(folder: Path) -> str:
    return _stale_lock_taken(folder, _holder(started=float("nan")))


@attempt("numbers in files", "a held lock naming pid 10**23")
def _number_lock_pid(folder: Path) -> str:
    return _busy_lock_refused(folder, _holder(pid=10**23))


@attempt("numbers in files", "a held lock started at 1e400")
def _number_held_started(folder: Path) -> str:
    return _busy_lock_refused(folder, _holder(started=1.0).replace('"started": 1.0', '"started": 1e400'))


@attempt("numbers in files", "a deeply nested snapshot in the cache")
def _number_nested_snapshot(folder: Path) -> str:
    from etc_gym.plants import BUILTIN_PLANTS
    from etc_gym.plants.cache import trusted_folder
    from etc_gym.plants.registry import PlantRegistry
    from etc_gym.plants.snapshot import snapshot_path

    with private_cache(folder / "cache"):
        path = snapshot_path(trusted_folder("snapshots"), "example1")
        path.write_text("[" * 100_000 + "]" * 100_000)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            plant = PlantRegistry(BUILTIN_PLANTS).get("example1")
    return "clean" if plant.n == 2 else "silent-wrong: a wrong plant"


# ----------------------------------------------------------------------------- 17. the output path (door 12)


@attempt("output path", "--out with a 300-character name")
def _out_long_name(folder: Path) -> str:
    return cli_refused("train", *QUICK_TRAIN, "--out", "a" * 300)


@attempt("output path", "--out a symbolic link loop")
def _out_loop(folder: Path) -> str:
    os.symlink("L", folder / "L")
    return cli_refused("train", *QUICK_TRAIN, "--out", "L")


@attempt("output path", "--out inside a symbolic link loop")
def _out_in_loop(folder: Path) -> str:
    os.symlink("L", folder / "L")
    return cli_refused("train", *QUICK_TRAIN, "--out", "L/run")


_FULL_DISK = """
import resource, sys
from etc_gym.cli import main
resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))  # a disk that takes no file over 64 KiB
sys.exit(main(sys.argv[1:]))
"""


@attempt("output path", "a full disk during a resumed run")
def _out_full_disk(folder: Path) -> str:
    from etc_gym.agents.checkpoint import read_run_state

    quick = ("--n-envs", "2", "--no-progress", "--no-sweep", "--no-certified", "--event-timesteps", "0", "--out", "X")
    first = python(_MAIN, "train", "--timesteps", "256", *quick, cwd=folder, stderr=subprocess.PIPE)
    _, err = first.communicate(timeout=600)
    if first.returncode != 0:
        return f"silent-wrong: the first session failed ({_last_line(err)})"
    second = python(_FULL_DISK, "train", "--resume", "--timesteps", "512", *quick, cwd=folder, stderr=subprocess.PIPE)
    _, err = second.communicate(timeout=600)
    try:
        state = read_run_state(folder / "X" / "checkpoint.zip")
    except Exception as exc:  # noqa: BLE001 - any failure to read it back is lost work
        return f"data-lost: the checkpoint no longer reads ({str(exc)[:100]})"
    config = json.loads((folder / "X" / "config.json").read_text())
    if config.get("sessions") != state.sessions or config["hyperparams"]["total_timesteps"] != state.hyperparams.get(
        "total_timesteps"
    ):
        return (
            f"silent-wrong: config.json says {config.get('sessions')} sessions / "
            f"{config['hyperparams']['total_timesteps']} steps, the checkpoint {state.sessions} / "
            f"{state.hyperparams.get('total_timesteps')}"
        )
    lines = err.strip().splitlines()
    if second.returncode != 2 or not lines or not lines[-1].startswith("error:") or "Traceback" in err:
        return f"silent-wrong: exit {second.returncode} ({_last_line(err)!r})"
    return "clean"


@attempt("output path", "--out a link to a folder with someone's config.json")
def _out_symlinked(folder: Path) -> str:
    other = folder / "other"
    other.mkdir()
    (other / "config.json").write_text("my own settings\n")
    os.symlink(other, folder / "X")
    code, _, err = cli("train", *QUICK_TRAIN, "--event-timesteps", "0", "--out", "X")
    if (other / "config.json").read_text() != "my own settings\n":
        return f"data-lost: the folder behind the link lost its config.json (exit {code})"
    return "clean" if code == 2 and "error:" in err else f"silent-wrong: exit {code}"


@attempt("output path", "--out a folder of someone else's files")
def _out_foreign(folder: Path) -> str:
    other = folder / "other"
    other.mkdir()
    (other / "config.json").write_text("my own settings\n")
    code, _, err = cli("train", *QUICK_TRAIN, "--event-timesteps", "0", "--out", "other")
    if (other / "config.json").read_text() != "my own settings\n":
        return f"data-lost: the folder's config.json was replaced (exit {code})"
    return "clean" if code == 2 and "error:" in err else f"silent-wrong: exit {code}"


# ----------------------------------------------------------------------------- 18. refused before work (door 13)


@attempt("refused before work", "train --event-timesteps -5")
def _before_event_timesteps(folder: Path) -> str:
    return cli_refused("train", *QUICK_TRAIN, "--event-timesteps", "-5", "--out", "X", untouched=folder / "X")


@contextlib.contextmanager
def _variable(name: str, value: str):
    saved = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = saved


@attempt("refused before work", "ETC_GYM_JIT_THREADS=abc")
def _before_jit_threads(folder: Path) -> str:
    with _variable("ETC_GYM_JIT_THREADS", "abc"):
        return cli_refused("train", *QUICK_TRAIN, "--out", "X", untouched=folder / "X")


@attempt("refused before work", "ETC_GYM_CACHE=' ' (blank)")
def _before_blank_cache(folder: Path) -> str:
    with _variable("ETC_GYM_CACHE", " "):
        return cli_refused("train", *QUICK_TRAIN, "--out", "X", untouched=folder / "X")


@attempt("refused before work", "event-level hold_steps [1, 10**20] refused at load")
def _before_hold_steps(folder: Path) -> str:
    return _loads(_edit_file(_event_trigger(folder), _set("metadata", "hold_steps", value=[1, 10**20])))


@attempt("refused before work", "sweep --horizon 1e308")
def _before_sweep_horizon(folder: Path) -> str:
    argv = ["sweep", "--rules", "sigma_sf", "--sigma-factors", "1", "--update-cost-factors", "--eval-states", "0"]
    return cli_refused(*argv, "--horizon", "1e308", "--out", "S", "--no-progress", untouched=folder / "S")


@attempt("refused before work", "train --timesteps 10**30")
def _before_timesteps(folder: Path) -> str:
    return cli_refused("train", *QUICK_TRAIN, "--timesteps", str(10**30), "--out", "X", untouched=folder / "X")


# ----------------------------------------------------------------------------- 19. read as something else (door 14)


@attempt("plant strings", "log(y**2+1, 0), base 1 and base -2")
def _plant_log_base(folder: Path) -> str:
    accepted = []
    for base in ("0", "1", "-2", "0.0"):
        if refused(_textbook(vector_field=["y*z", f"z + u - y**2 + log(y**2+1, {base})*z"])) != "clean":
            accepted.append(base)
    return "clean" if not accepted else f"silent-wrong: log with base {accepted} accepted"


@attempt("plant strings", "log(y**2+1, 2) read exactly")
def _plant_log_two(folder: Path) -> str:
    import sympy as sp

    plant = _textbook(vector_field=["y*z", "z + u - y**2 + log(y**2+1, 2)*z"])()
    y, z, u = sp.symbols("y z u")
    wanted = z + u - y**2 + sp.log(y**2 + 1) / sp.log(2) * z
    return "clean" if sp.simplify(plant.spec.vector_field[1] - wanted) == 0 else "silent-wrong: read otherwise"


@attempt("plant strings", "a plant named 'tb\\n'")
def _plant_name_newline(folder: Path) -> str:
    import sympy as sp

    from etc_gym.plants import define_plant

    y, z, u = sp.symbols("y z u")
    with private_cache(folder / "cache"):
        verdict = refused(
            lambda: define_plant("tb\n", [y, z], [u], vector_field=[y * z, z + u - y**2], gains=[[0, -2]], domain=0.5)
        )
    odd = [p.name for p in (folder / "cache").rglob("*") if "\n" in p.name]
    if odd:
        return f"silent-wrong: cache files with a newline in their names: {odd}"
    return verdict


def _control_characters(text: str) -> list[str]:
    return sorted({repr(c) for c in text if (ord(c) < 32 and c not in "\n") or 127 <= ord(c) < 160})


_FORGED = "\x1b[2K\rerror: forged by the lock file\x1b[0m\x07"


@attempt("terminal", "escape sequences in a held lock's purpose and command")
def _terminal_held(folder: Path) -> str:
    from etc_gym.locks import LOCK_NAME

    run = folder / "X"
    run.mkdir()
    with _held_elsewhere(run):
        (run / LOCK_NAME).write_text(_holder(purpose=_FORGED, command=_FORGED))
        code, _, err = cli("train", *QUICK_TRAIN, "--out", "X")
    raw = _control_characters(err)
    if raw:
        return f"silent-wrong: the terminal got raw {raw} (exit {code})"
    return "clean" if code == 2 else f"silent-wrong: exit {code}"


@attempt("terminal", "escape sequences in a stale lock's purpose")
def _terminal_stale(folder: Path) -> str:
    from etc_gym.locks import FolderLock

    run = _lock_with(folder, _holder(purpose=_FORGED, command=_FORGED))
    err = io.StringIO()
    with contextlib.redirect_stderr(err), FolderLock(run, "training run"):
        pass
    raw = _control_characters(err.getvalue())
    return f"silent-wrong: the terminal got raw {raw}" if raw else "clean"
