"""Start-up costs of etc-gym, each measured in new processes.

Prints, in one run on the same machine:

* ``import etc_gym``: its cumulative import time by ``python -X importtime`` (goal: under 0.3 s),
  and which of sympy, scipy, torch, Stable-Baselines3 and numba it imported;
* ``etc-gym --help``: the wall time of the console script (goal: under 0.5 s);
* the first step of a new process on the default path: ``import etc_gym``, ``gymnasium.make_vec``
  of the paper's id at N = 1024 (the native vector env) and its first ``reset`` and ``step``,
  *cold* (an empty cache folder: the analysis, the plant's snapshot and the JIT's compilation are
  all done) and *warm* (a second process on the same cache: everything is read back), and the
  single env's first step (``gymnasium.make``).

Each figure is the best of ``--rounds`` new processes (load from other processes only slows a
round down); every cold round has a new cache folder.  It measures whatever etc-gym the running
interpreter imports: run it with another installation's interpreter to measure that one (the
console script is taken from the interpreter's folder).  ``python benchmarks/startup.py`` (about
a minute).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HEAVY = ("sympy", "scipy", "torch", "stable_baselines3", "numba")

FIRST_STEP = """
import time
t0 = time.perf_counter()
import json, sys
import gymnasium as gym, numpy as np
import etc_gym
t1 = time.perf_counter()
env_id, n_envs = sys.argv[1], int(sys.argv[2])
if n_envs == 1:
    env = gym.make(env_id)
else:
    env = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point")
t2 = time.perf_counter()
env.reset(seed=0)
env.step(1 if n_envs == 1 else np.ones(n_envs, dtype=np.int64))
t3 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "make": t2 - t1, "first step": t3 - t2,
                  "modules": [m for m in %r if m in sys.modules]}))
""" % (HEAVY,)


def _run(args: list[str], env: dict[str, str]) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    out = subprocess.run(args, env=env, capture_output=True, text=True, timeout=900)
    elapsed = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed:\n{out.stderr[-3000:]}")
    return elapsed, out


def import_time(rounds: int, env: dict[str, str]) -> tuple[float, list[str]]:
    """Best cumulative ``-X importtime`` of ``etc_gym`` (seconds) and the heavy modules it imported."""
    best, modules = float("inf"), []
    code = f"import sys, etc_gym; print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    for _ in range(rounds):
        _, out = _run([sys.executable, "-X", "importtime", "-c", code], env)
        line = next(li for li in reversed(out.stderr.splitlines()) if li.rstrip().endswith("| etc_gym"))
        best = min(best, int(line.split("|")[1]) / 1e6)
        modules = [m for m in out.stdout.strip().split(",") if m]
    return best, modules


def help_time(rounds: int, env: dict[str, str]) -> float:
    script = Path(sys.executable).parent / "etc-gym"
    return min(_run([str(script), "--help"], env)[0] for _ in range(rounds))


def first_steps(env_id: str, n_envs: int, rounds: int, env: dict[str, str]) -> dict[str, dict]:
    """Best cold and warm first-step figures of ``env_id`` (each a new process; a new cache per cold round)."""
    best: dict[str, dict] = {}
    for _ in range(rounds):
        with tempfile.TemporaryDirectory(prefix="etc_gym_startup_") as folder:
            environ = {**env, "ETC_GYM_CACHE": folder}
            for kind in ("cold", "warm"):
                wall, out = _run([sys.executable, "-c", FIRST_STEP, env_id, str(n_envs)], environ)
                figures = {**json.loads(out.stdout), "process": wall}
                if kind not in best or figures["process"] < best[kind]["process"]:
                    best[kind] = figures
    return best


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3, help="new processes per figure, best kept (default 3)")
    parser.add_argument("--plants", default="example1,mip", help="plants whose first step is measured")
    parser.add_argument("--sizes", default="1024,1", help="N of the first step (1: the single env)")
    args = parser.parse_args(argv)
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    load = os.getloadavg()
    import etc_gym

    print(
        f"etc-gym {etc_gym.__version__} start-up ({etc_gym.__file__}); python {sys.version.split()[0]}, "
        f"{os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at start; best of "
        f"{args.rounds} new processes"
    )
    seconds, modules = import_time(args.rounds, env)
    print(
        f"\nimport etc_gym (-X importtime, cumulative): {seconds:.3f} s (goal < 0.3 s); imported: {modules or 'none of'} {HEAVY}"
    )
    print(f"etc-gym --help (wall time of the console script): {help_time(args.rounds, env):.3f} s (goal < 0.5 s)")
    ids = {plant: env_id for env_id, plant in etc_gym.PLANT_OF_ID.items()}
    print(f"\n{'plant':<10}{'N':>6}  {'cache':<6}{'import':>8}{'make':>8}{'1st step':>10}{'process':>9}  imported")
    for n_envs in (int(s) for s in args.sizes.split(",") if s):
        for plant in (p for p in args.plants.split(",") if p):
            for kind, f in first_steps(ids[plant], n_envs, args.rounds, env).items():
                print(
                    f"{plant:<10}{n_envs:>6}  {kind:<6}{f['import']:>8.3f}{f['make']:>8.3f}"
                    f"{f['first step']:>10.3f}{f['process']:>9.3f}  {','.join(f['modules']) or '-'}"
                )
    load = os.getloadavg()
    print(
        f"\nload average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the end (seconds; 'process': the whole new process)"
    )


if __name__ == "__main__":
    main()
