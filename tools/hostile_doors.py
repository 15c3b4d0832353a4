"""The table of hostile input at every door: each attempt of ``tests/hostile_doors.py`` in a subprocess.

    python tools/hostile_doors.py                          # the installed etc-gym (this checkout)
    python tools/hostile_doors.py --source ../main-389bfdb # another checkout, staged as its wheel
    python tools/hostile_doors.py --details                # one line per attempt as well

Each attempt runs in its own empty folder and process, at most two at a time (``--jobs``), with a
timeout (``--timeout``, 120 s).  Its outcome, in this order of precedence:

* code executed: the payload ran (the file ``PWNED`` appeared in its folder);
* hang: the timeout expired;
* traceback: an exception escaped (the command line or the library raised something other than
  its refusal);
* data lost: another run's or the user's file was replaced or destroyed (the attempt returns
  ``"data-lost: ..."``);
* silent-wrong: the input was accepted, or refused after the harm was done (a file overwritten
  through a link, a folder written while another writer held it, a second run accepted);
* clean: refused with a one-line error before any harm, or handled correctly.

The catalogue uses only interfaces that exist on both sides of the change, so the same command
gives the "before" column (``--source`` a checkout of the code before) and the "after" column.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
COLUMNS = ("clean", "traceback", "hang", "silent-wrong", "data lost", "code executed")

RUNNER = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from hostile_doors import by_name
print("OUTCOME", by_name({name!r}).run(Path.cwd()), flush=True)
"""


def stage(source: Path, into: Path) -> Path:
    """``source`` installed as its wheel lays it out (``pip install --target``), for PYTHONPATH."""
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(into),
            str(source),
        ],
        check=True,
    )
    return into


def run_attempt(name: str, folder: Path, timeout: float, pythonpath: str | None) -> tuple[str, str]:
    """``(outcome class, detail)`` of one attempt run in ``folder``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "ETC_GYM_CACHE": str(folder / "cache")}
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    proc = subprocess.Popen(
        [sys.executable, "-c", RUNNER.format(tests=str(TESTS), name=name)],
        cwd=folder,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # the whole group is ended at a timeout
    )
    try:
        out, err = proc.communicate(timeout=timeout)
        timed_out = False
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        out, err = proc.communicate()
        timed_out = True
    if (folder / "PWNED").exists():
        return "code executed", "the payload ran"
    if timed_out:
        return "hang", f"no answer within {timeout:g} s"
    lines = [line for line in out.splitlines() if line.startswith("OUTCOME ")]
    if proc.returncode != 0 or not lines:
        last = (err.strip().splitlines() or ["(no output)"])[-1]
        return "traceback", last[:160]
    outcome = lines[-1][len("OUTCOME ") :]
    if outcome == "clean":
        return "clean", ""
    if outcome.startswith("data-lost"):
        return "data lost", outcome.removeprefix("data-lost: ")[:160]
    return "silent-wrong", outcome.removeprefix("silent-wrong: ")[:160]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=None, help="a checkout to try (default: the installed etc-gym)")
    parser.add_argument("--jobs", type=int, default=2, help="attempts at a time (default 2)")
    parser.add_argument(
        "--timeout", type=float, default=120.0, help="seconds before an attempt is a hang (default 120)"
    )
    parser.add_argument("--details", action="store_true", help="also one line per attempt")
    parser.add_argument(
        "--only",
        action="append",
        default=None,
        help="only the attempts whose 'door: name' contains this text (repeatable: any of them)",
    )
    args = parser.parse_args(argv)
    sys.path.insert(0, str(TESTS))
    from hostile_doors import ATTEMPTS

    attempts = [a for a in ATTEMPTS if args.only is None or any(t in f"{a.door}: {a.name}" for t in args.only)]
    with tempfile.TemporaryDirectory(prefix="hostile-doors-") as scratch:
        pythonpath = None
        if args.source is not None:
            pythonpath = str(stage(args.source.resolve(), Path(scratch) / "stage"))
        folders = []
        for i, _ in enumerate(attempts):
            folder = Path(scratch) / f"attempt{i:03d}"
            folder.mkdir()
            folders.append(folder)
        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            results = list(
                pool.map(
                    lambda pair: run_attempt(f"{pair[0].door}:{pair[0].name}", pair[1], args.timeout, pythonpath),
                    zip(attempts, folders),
                )
            )
        elapsed = time.perf_counter() - start
    source = args.source or "the installed etc-gym"
    print(f"hostile input at every door: {source}, {len(attempts)} attempts in {elapsed:.0f} s\n")
    doors = list(dict.fromkeys(a.door for a in attempts))
    counts = {door: Counter() for door in doors}
    for a, (outcome, _) in zip(attempts, results):
        counts[a.door][outcome] += 1
    header = ["door", "tried", *COLUMNS]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    total: Counter = Counter()
    for door in doors:
        total.update(counts[door])
        row = [door, str(sum(counts[door].values())), *(str(counts[door][c]) for c in COLUMNS)]
        print("| " + " | ".join(row) + " |")
    print("| **all** | " + " | ".join([str(sum(total.values())), *(str(total[c]) for c in COLUMNS)]) + " |")
    if args.details:
        print()
        for a, (outcome, detail) in zip(attempts, results):
            print(f"{outcome:13s}  {a.door}: {a.name}" + (f"  -- {detail}" if detail else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
