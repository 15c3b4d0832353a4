"""Analysis time of each built-in plant per center-manifold order, cold and warm, in fresh processes.

    python benchmarks/analysis_time.py                 # orders 2 4 6 8, prints a Markdown table
    python benchmarks/analysis_time.py --orders 2 4 --plants mip

*cold*: a fresh interpreter with an empty cache directory (``ETC_GYM_CACHE`` set to a new
temporary directory): :func:`etc_gym.plants.analysis.analyze` does the whole analysis.
*warm*: a second fresh interpreter on the same directory: the analysis is read from disk.
*make*: in that warm interpreter, ``gymnasium.make(id)`` plus ``reset`` for the plant's id at its
default order (imports of the env modules included), and the same again in-process.
Times exclude the interpreter start; ``import`` is numpy + sympy + etc_gym.plants.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

_CHILD = r"""
import json, sys, time, warnings
warnings.simplefilter("ignore")
t0 = time.perf_counter()
from etc_gym.plants import BUILTIN_PLANTS, analyze
t1 = time.perf_counter()
name, order, make = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1"
spec, _task = BUILTIN_PLANTS[name]()
t2 = time.perf_counter()
analyze(spec, order)
t3 = time.perf_counter()
out = {"import": t1 - t0, "spec": t2 - t1, "analyze": t3 - t2}
if make:
    import gymnasium as gym
    import etc_gym
    env_id = {v: k for k, v in etc_gym.PLANT_OF_ID.items()}[name]
    t4 = time.perf_counter()
    gym.make(env_id).reset(seed=0)
    t5 = time.perf_counter()
    gym.make(env_id).reset(seed=0)
    t6 = time.perf_counter()
    out.update(make_first=t5 - t4, make_again=t6 - t5, total_first=t5 - t0)
print(json.dumps(out))
"""


def _run(name: str, order: int, cache: str, make: bool) -> dict:
    env = {**os.environ, "ETC_GYM_CACHE": cache}
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, name, str(order), "1" if make else "0"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", nargs="+", default=["example1", "example2", "mip"])
    parser.add_argument("--orders", nargs="+", type=int, default=[2, 4, 6, 8])
    args = parser.parse_args(argv)
    rows = []
    for name in args.plants:
        for order in args.orders:
            with tempfile.TemporaryDirectory() as cache:
                cold = _run(name, order, cache, make=False)
                warm = _run(name, order, cache, make=False)
            rows.append((name, order, cold["analyze"], warm["analyze"]))
            print(
                f"{name} order {order}: cold {cold['analyze']:.3f} s, warm {warm['analyze'] * 1000:.1f} ms", flush=True
            )
    print("\n| plant | order | cold analysis [s] | warm (disk cache) [ms] |\n|---|---|---|---|")
    for name, order, cold, warm in rows:
        print(f"| {name} | {order} | {cold:.2f} | {warm * 1000:.1f} |")
    print("\n| plant | import [s] | make+reset, fresh process, warm cache [s] | again, same process [ms] | total [s] |")
    print("|---|---|---|---|---|")
    for name in args.plants:
        with tempfile.TemporaryDirectory() as cache:
            _run(name, 2, cache, make=True)  # fill the cache at the default order
            m = _run(name, 2, cache, make=True)
        print(
            f"| {name} | {m['import']:.2f} | {m['make_first']:.2f} | {m['make_again'] * 1000:.1f} | {m['total_first']:.2f} |"
        )


if __name__ == "__main__":
    main()
