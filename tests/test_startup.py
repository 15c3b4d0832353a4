"""Cheap to start: what a fresh process imports, the built-in plants' snapshots, the JIT's disk
cache and the trust checks of the cache folders, the command line's help and version.

Import costs are checked as the modules a fresh interpreter holds afterwards (never as timings:
``benchmarks/startup.py`` prints those).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from etc_gym.plants import cache
from etc_gym.plants.analysis import clear_memory_cache
from etc_gym.plants.errors import NonPolynomialWarning
from etc_gym.plants.registry import BUILTIN_PLANTS
from etc_gym.plants.snapshot import SnapshotSpec, builtin_plant, check_kernel_source, snapshot_path

HEAVY = ("sympy", "scipy", "torch", "stable_baselines3", "numba", "matplotlib")


def _python(code: str, cache_dir: Path, **env: str) -> subprocess.CompletedProcess:
    environ = {**os.environ, "ETC_GYM_CACHE": str(cache_dir), **env}
    out = subprocess.run([sys.executable, "-c", code], env=environ, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def _imported(out: subprocess.CompletedProcess) -> list[str]:
    return json.loads(out.stdout.strip().splitlines()[-1])


REPORT = f"import json, sys; print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"


def test_import_etc_gym_imports_no_sympy_scipy_torch_or_sb3(tmp_path):
    out = _python(
        f"import etc_gym, gymnasium; assert 'etc_gym/MobileInvertedPendulum-v0' in gymnasium.registry\n{REPORT}",
        tmp_path,
    )
    assert _imported(out) == []


def test_making_every_env_with_a_warm_cache_imports_no_sympy_and_no_sb3(tmp_path):
    """The first process builds the plants from their equations (sympy) and writes their analyses and
    snapshots; the second makes, resets and steps every id (single and batched) from them: it imports
    numba (the compiled step; numba itself imports scipy, for its version check and the BLAS of its
    ``np.linalg``) but none of sympy, torch, SB3 and matplotlib."""
    make = (
        "import gymnasium as gym, numpy as np, etc_gym\n"
        "for env_id in (*etc_gym.ENV_IDS, *etc_gym.TRAIN_ENV_IDS):\n"
        "    env = gym.make(env_id); env.reset(seed=0); env.step(1)\n"
        "    vec = gym.make_vec(env_id, num_envs=3, vectorization_mode='vector_entry_point')\n"
        "    vec.reset(seed=0); vec.step(np.ones(3, dtype=int))\n"
    )
    cold = _python(make + REPORT, tmp_path)
    assert "sympy" in _imported(cold)
    warm = _python(make + REPORT, tmp_path)
    assert sorted(_imported(warm)) == ["numba", "scipy"]
    assert sorted(p.name.split("-")[0] for p in (tmp_path / "snapshots").iterdir()) == sorted(BUILTIN_PLANTS)


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty analysis cache (on disk and in memory)."""
    monkeypatch.setenv("ETC_GYM_CACHE", str(tmp_path / "cache"))
    clear_memory_cache()
    yield tmp_path / "cache"
    clear_memory_cache()


def _step_bytes(plant, steps=40):
    """Observations and rewards of a few batched steps and single-env steps."""
    from etc_gym.envs.config import EnvConfig
    from etc_gym.envs.core import EventTriggeredCore
    from etc_gym.envs.etc_env import EventTriggeredEnv

    core = EventTriggeredCore(plant, EnvConfig())
    batch = core.initial_batch(np.repeat(plant.initial_set("reference")[:1], 4, axis=0))
    env = EventTriggeredEnv(plant)
    env.reset(seed=0, options={"initial_set": "reference", "index": 0})
    rng = np.random.default_rng(0)
    out = []
    for _ in range(steps):
        actions = rng.integers(0, 2, 4)
        step = core.step(batch, actions)
        out += [step.observation.tobytes(), step.reward.tobytes(), env.step(int(actions[0]))[0].tobytes()]
    return out


@pytest.mark.parametrize("name", ["example1", "mip"])
def test_a_plant_from_its_snapshot_is_the_plant_from_its_equations(name, fresh_cache):
    parts = BUILTIN_PLANTS[name]
    built = builtin_plant(name, parts.spec, parts.task)
    assert not isinstance(built.spec, SnapshotSpec)  # nothing cached yet: from the equations
    clear_memory_cache()
    loaded = builtin_plant(name, parts.spec, parts.task)
    assert isinstance(loaded.spec, SnapshotSpec) and loaded.spec.__dict__["_built"] is None  # no sympy spec
    assert loaded.kernels.scalar_source().lines == built.kernels.scalar_source().lines
    assert loaded.fingerprint == built.fingerprint and loaded.state_labels == built.state_labels
    for key in cache.ARRAY_KEYS:
        assert getattr(loaded.analysis, key).tobytes() == getattr(built.analysis, key).tobytes(), key
    assert _step_bytes(loaded) == _step_bytes(built)
    assert loaded.spec.yw_domain == built.spec.yw_domain and loaded.spec.parameters == built.spec.parameters
    # the symbolic parts are built on first use, from the plant's own equations
    assert str(loaded.analysis.manifold(3 if name == "mip" else None)) == str(
        built.analysis.manifold(3 if name == "mip" else None)
    )
    assert loaded.spec.built().fingerprint() == built.spec.fingerprint()
    assert [str(e) for e in loaded.spec.vector_field] == [str(e) for e in built.spec.vector_field]


def _snapshot_file(name: str) -> Path:
    return snapshot_path(cache.trusted_folder("snapshots"), name)


def _poison(path: Path, edit, checksum: bool = True) -> None:
    """Rewrite the snapshot at ``path`` with ``edit(content)`` applied (and a valid checksum)."""
    content = json.loads(path.read_text())
    stored = content.pop("checksum")
    edit(content)
    content["checksum"] = cache.content_checksum(content) if checksum else stored
    path.write_text(json.dumps(content))


def _inject(content):
    content["kernels"]["lines"][1:1] = ["    __import__('os').system('touch /tmp/etc_gym_poisoned')"]


@pytest.mark.parametrize(
    "edit",
    [
        _inject,
        lambda c: c.update(analysis_sha256="0" * 64),  # bound to another analysis file
        lambda c: c.update(fingerprint="0" * 16),  # another spec's: its analysis file is not there
        lambda c: c["kernels"]["names"].append("os.system"),
        None,  # the checksum no longer matches the content: the same change without a new checksum
    ],
    ids=["code", "other-analysis", "other-fingerprint", "other-function", "checksum"],
)
def test_a_snapshot_that_fails_its_checks_is_not_used_and_is_rewritten(edit, fresh_cache):
    parts = BUILTIN_PLANTS["example1"]
    builtin_plant("example1", parts.spec, parts.task)
    path = _snapshot_file("example1")
    good = path.read_text()
    _poison(path, edit or _inject, checksum=edit is not None)
    clear_memory_cache()
    plant = builtin_plant("example1", parts.spec, parts.task)
    assert not isinstance(plant.spec, SnapshotSpec)  # built from its equations instead
    assert not Path("/tmp/etc_gym_poisoned").exists()
    assert json.loads(path.read_text())["checksum"] == json.loads(good)["checksum"]  # rewritten


def test_a_snapshot_reached_through_a_symbolic_link_is_not_read(fresh_cache, tmp_path):
    parts = BUILTIN_PLANTS["example2"]
    builtin_plant("example2", parts.spec, parts.task)
    path = _snapshot_file("example2")
    elsewhere = tmp_path / "elsewhere.json"
    shutil.move(path, elsewhere)
    path.symlink_to(elsewhere)
    assert cache.read_owned_text(path) is None
    clear_memory_cache()
    assert not isinstance(builtin_plant("example2", parts.spec, parts.task).spec, SnapshotSpec)
    assert not path.is_symlink()  # replaced by a file (the link's target untouched)


def test_kernel_source_may_hold_arithmetic_only():
    names = {"numpy.sin"}
    ok = ["def _f(x0, u0):", "    _c0 = _numpy_sin(x0)", "    return (_c0*u0 + (-1.0)*abs(x0), float('inf'))"]
    check_kernel_source(ok, names)
    bad = {
        "attribute": ["def _f(x0):", "    return (x0.real,)"],
        "unknown name": ["def _f(x0):", "    return (open(x0),)"],
        "import": ["import os", "def _f(x0):", "    return (x0,)"],
        "loop": ["def _f(x0):", "    for i in x0:", "        x0 = i", "    return (x0,)"],
        "decorator": ["@_g", "def _f(x0):", "    return (x0,)", "def _g(x0):", "    return x0"],
        "default": ["def _f(x0=_numpy_sin):", "    return (x0,)"],
        "keyword": ["def _f(x0):", "    return (abs(x0, key=1),)"],
        "string": ["def _f(x0):", "    return ('rm -rf',)"],
        "lambda": ["def _f(x0):", "    return ((lambda: 1)(),)"],
        "power": ["def _f(x0):", "    return (x0**2,)"],
    }
    for what, lines in bad.items():
        with pytest.raises(ValueError):
            check_kernel_source(lines, names)
            pytest.fail(what)
    with pytest.raises(ValueError, match="not a numpy ufunc"):
        check_kernel_source(ok, {"numpy.load"})


def test_a_cache_folder_others_can_write_is_refused_with_a_warning(fresh_cache):
    fresh_cache.mkdir(mode=0o700)
    os.chmod(fresh_cache, 0o777)
    with pytest.raises(cache.UntrustedCacheError, match="writable by others"):
        cache.trusted_folder("snapshots")
    parts = BUILTIN_PLANTS["example1"]
    with pytest.warns(cache.CacheWarning, match="not used: cache folder .* writable by others"):
        plant = builtin_plant("example1", parts.spec, parts.task)
    assert plant.n == 2 and not (fresh_cache / "snapshots").exists()  # works, without cached code
    os.chmod(fresh_cache, 0o700)
    (fresh_cache / "jit").mkdir(mode=0o700)
    os.chmod(fresh_cache / "jit", 0o775)
    with pytest.raises(cache.UntrustedCacheError, match="writable by others"):
        cache.trusted_folder("jit")


def test_a_symbolic_link_for_a_code_folder_is_refused(fresh_cache, tmp_path):
    fresh_cache.mkdir(mode=0o700)
    (tmp_path / "theirs").mkdir(mode=0o700)
    (fresh_cache / "jit").symlink_to(tmp_path / "theirs")
    with pytest.raises(cache.UntrustedCacheError, match="symbolic link"):
        cache.trusted_folder("jit")


def test_builtin_plants_do_not_warn_about_their_documented_expansion(fresh_cache):
    """The MIP is not polynomial: its Taylor expansion is documented, so get_plant does not warn
    (at its own order or another); a user plant's does (tests/test_center_manifold_checks.py)."""
    from etc_gym.plants.registry import PlantRegistry

    registry = PlantRegistry(BUILTIN_PLANTS)  # builds its plants afresh
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        registry.get("mip")
        registry.get("mip", manifold_order=4)
    assert not [w for w in caught if issubclass(w.category, NonPolynomialWarning)]


def test_help_lists_every_command_and_neither_help_nor_version_imports_torch(tmp_path):
    from etc_gym import __version__
    from etc_gym.cli import SUBCOMMANDS

    code = "from etc_gym.cli import main\nassert main(['--help']) == 0\nassert main(['--version']) == 0\n" + REPORT
    out = _python(code, tmp_path)
    assert _imported(out) == []
    text = out.stdout
    for name in SUBCOMMANDS:
        assert f"\n  {name} " in text, name
    assert f"etc-gym {__version__}\n" in text


def test_commands_run_torch_on_one_thread_unless_told_otherwise(tmp_path, monkeypatch):
    from etc_gym.cli import _one_torch_thread

    code = (
        "from etc_gym.cli import main\nmain(['--no-such-option'])\n"
        "import torch, os\nprint(torch.get_num_threads(), os.environ['OMP_NUM_THREADS'])"
    )
    environ = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], env=environ, capture_output=True, text=True, timeout=300)
    assert out.stdout.split()[-2:] == ["1", "1"], out.stderr[-2000:]  # more than 1 here without it (2 cores)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    _one_torch_thread()
    assert os.environ["OMP_NUM_THREADS"] == "2"  # the user's choice is kept


def test_the_checkout_without_an_editable_install_says_what_to_do(tmp_path):
    """Run inside a checkout, its etc_gym/ hides an installed etc-gym; without the editable
    install's mapping its agents/ and baselines/ are not part of it: a clear ImportError."""
    package = Path(__file__).resolve().parent.parent / "etc_gym"
    copy = tmp_path / "checkout" / "etc_gym"
    copy.mkdir(parents=True)
    for name in ("__init__.py", "_version.py"):
        shutil.copy(package / name, copy / name)
    # -S: no site-packages (no editable install's finder), the checkout first on the path
    out = subprocess.run(
        [sys.executable, "-S", "-c", "import etc_gym"], cwd=copy.parent, capture_output=True, text=True, timeout=60
    )
    assert out.returncode != 0
    assert "ImportError: etc_gym was imported from the source checkout" in out.stderr
    assert "pip install -e" in out.stderr and "Run from another folder" in out.stderr


JIT_STEP = (
    "import numpy as np\nfrom etc_gym.envs import EventTriggeredVectorEnv\n"
    "env = EventTriggeredVectorEnv('example1', num_envs=4)\nenv.reset(seed=0)\n"
    "print(env.step(np.array([1, 0, 1, 1]))[0].tobytes().hex())\n"
    "stats = env.core.loops.step_rows.stats\nprint(sum(stats.cache_hits.values()), sum(stats.cache_misses.values()))"
)


@pytest.mark.slow
def test_a_second_process_loads_the_compiled_step_from_numbas_cache_and_rewrites_an_altered_module(tmp_path):
    """The generated module is kept in <cache>/jit and numba caches its machine code beside it: the
    first process compiles, the second loads.  A module file whose text is not the generated one is
    rewritten before use (and never run): the same step, whose machine code numba finds again (it
    keys its cache on the file's content)."""
    pytest.importorskip("numba")
    runs = []
    for _ in range(2):
        runs.append(_python(JIT_STEP, tmp_path).stdout.split())
    (cold_obs, cold_hits, cold_misses), (warm_obs, warm_hits, warm_misses) = runs
    assert (int(cold_hits), int(warm_misses)) == (0, 0) and int(cold_misses) > 0 and int(warm_hits) > 0
    assert warm_obs == cold_obs
    modules = sorted((tmp_path / "jit").glob("etc_gym_jit_*.py"))
    assert modules and all(m.stat().st_mode & 0o022 == 0 for m in [tmp_path / "jit", *modules])
    for module in modules:
        module.write_text(module.read_text() + "\nraise SystemExit('an altered module ran')\n")
    altered_obs, _, _ = _python(JIT_STEP, tmp_path).stdout.split()
    assert altered_obs == cold_obs
    assert not any("altered" in m.read_text() for m in modules)


def test_the_jit_compiles_in_memory_where_the_cache_folder_is_refused(fresh_cache):
    """A refused folder (others can write it): a warning, and the generated module runs from memory
    with numba's disk cache off."""
    import etc_gym.plants.cache as cache_module
    from etc_gym.envs.jit_module import run_module

    fresh_cache.mkdir(mode=0o700)
    os.chmod(fresh_cache, 0o777)
    try:
        cache_module._REFUSED.clear()  # warn again in this process
        with pytest.warns(cache.CacheWarning, match="writable by others"):
            namespace, on_disk = run_module("def _answer():\n    return 42\n")
    finally:
        os.chmod(fresh_cache, 0o700)
    assert not on_disk and namespace["_answer"]() == 42 and not (fresh_cache / "jit").exists()


@pytest.mark.slow
def test_a_process_loads_one_plant_module_that_another_process_compiled_beside_others(tmp_path):
    """The named tuples of the step are the importable classes of etc_gym.envs.step: a cache entry
    written by a process that compiled several plants' modules (here: a plant and two settings of
    one scenario, one module) is loaded by a process that imports only one of them."""
    mismatched = (
        "import sys, numpy as np\nfrom etc_gym.envs.core import EventTriggeredCore\nfrom etc_gym.envs.config import EnvConfig\n"
        "from etc_gym.plants import get_plant\np = get_plant('mip')\n"
        "for f in [float(v) for v in sys.argv[1:]]:\n"
        "    cfg = EnvConfig.from_kwargs({'scenario': 'mismatched', 'mismatch': {k: f for k in p.spec.parameters}})\n"
        "    core = EventTriggeredCore(p, cfg)\n"
        "    b = core.initial_batch(p.initial_set('paper'))\n"
        "    core.step(b, np.ones(1, dtype=np.int64))\n"
        "print(sum(core.loops.step_rows.stats.cache_hits.values()))"
    )

    def run(*factors: str) -> int:
        environ = {**os.environ, "ETC_GYM_CACHE": str(tmp_path)}
        out = subprocess.run(
            [sys.executable, "-c", mismatched, *factors], env=environ, capture_output=True, text=True, timeout=600
        )
        assert out.returncode == 0, out.stderr[-3000:]
        return int(out.stdout.split()[-1])

    assert run("1.05", "1.1") == 0  # two mismatched models: two modules, compiled
    assert run("1.1") > 0  # one of them alone, loaded from numba's cache
