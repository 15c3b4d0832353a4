"""Every door of etc-gym tried as an attacker would: hostile plant strings, planted links and FIFOs,
tampered trigger files, checkpoints and caches, signals, non-finite observations, bad command lines.

Each :class:`Attempt` runs in an empty folder (the current directory) and returns ``"clean"``
(refused with a one-line error, or handled correctly) or ``"silent-wrong: <what happened>"``;
an exception escaping it is a traceback.  A payload that runs creates the file ``PWNED`` in that
folder.  ``tests/test_hostile_doors.py`` runs every attempt (each must be clean and run no code);
``tools/hostile_doors.py`` runs each in a subprocess against a checkout of the package and
prints the table door x (tried, clean, traceback, hang, silent-wrong, code executed).

The attempts use only interfaces that exist on the main branch before the hostile-input work
(commit 389bfdb), so the same catalogue measures the code before and after; where an option is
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
    return refused(_textbook(exact_manifold=lambda ys: [f"-{ys[0]}**2+0*{CODE}"]))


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
    from test_safe_files import evil_sb3_zip

    path = folder / "evil_model.zip"
    path.write_bytes(evil_sb3_zip(_sb3_model(), Path(PWNED)))
    return path


def _old_trigger(folder: Path, evil: bool) -> Path:
    from test_safe_files import evil_sb3_zip, old_trigger_bytes, sb3_bytes

    model = _sb3_model()
    inner = evil_sb3_zip(model, Path(PWNED)) if evil else sb3_bytes(model)
    path = folder / ("evil_trigger.zip" if evil else "old_trigger.zip")
    path.write_bytes(old_trigger_bytes(inner, np.zeros(8), np.ones(8)))
    return path


def _evil_pickle(folder: Path) -> Path:
    import pickle

    from test_safe_files import Payload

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
        train_trigger(get_plant("example1"), out_dir=run, hyperparams=hp, progress_bar=False)
        return (Path(run) / "checkpoint.zip").read_bytes()


def _resume_refuses(folder: Path, edit: Callable[[dict], None]) -> str:
    with zipfile.ZipFile(io.BytesIO(_checkpoint_bytes())) as z:
        content = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(content["checkpoint.json"])
    edit(meta["run_state"])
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
    from etc_gym.baselines.certified import GreedyCertified, Shield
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
