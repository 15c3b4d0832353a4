"""The whole reproduction: :func:`reproduce` and its command line (``python train.py reproduce``)."""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import time
from pathlib import Path
from typing import Any

from etc_gym.atomic import OutputFolderError, atomic_write_text, check_output_folder
from etc_gym.experiments.reproduce.figures import plot_all
from etc_gym.experiments.reproduce.jobs import run_all
from etc_gym.experiments.reproduce.paper import format_table, merge_parts, rows, settings, stage1_jobs, stage2_jobs
from etc_gym.locks import LOCK_NAME, FolderLock

__all__ = ["reproduce", "main", "add_arguments"]


MAX_WORKERS = 4096
"""Most worker processes of a reproduction (more than any one machine has cores)."""


def reproduce(
    out: str | os.PathLike = "reproduction", quick: bool = False, workers: int = 2, plots: bool = True
) -> dict[str, Any]:
    """Run every experiment; write the table, numbers and figures to ``out``; return the summary.

    :param out: output directory.
    :param quick: short horizons and fewer starts (seconds instead of minutes).
    :param workers: worker processes (1 runs in this process).
    :param plots: write the PNG figures.
    :raises etc_gym.locks.FolderLockedError: another process is writing to ``out``.
    """
    start = time.perf_counter()
    out = Path(out)
    with FolderLock(out, "reproduction"):  # one writer per folder: a second reproduction or run refuses
        return _reproduce(out, quick, workers, plots, start)


def _reproduce(out: Path, quick: bool, workers: int, plots: bool, start: float) -> dict[str, Any]:
    """:func:`reproduce` inside its folder lock."""
    s = settings(quick)
    results = run_all(stage1_jobs(s), workers, "event-triggered runs")
    merge_parts(results)
    results.update(run_all(stage2_jobs(s, results), workers, "time-triggered runs"))
    table_rows = rows(s, results)
    figures = [str(p.name) for p in plot_all(out, results)] if plots else []
    elapsed = time.perf_counter() - start
    summary = {
        "command": "python train.py reproduce" + (" --quick" if quick else ""),
        "quick": quick,
        "wall_time_s": elapsed,
        "settings": {k: v for k, v in vars(s).items()},
        "rows": [vars(row) for row in table_rows],
        "runs": {key: res.to_dict(include_events=False) for key, res in results.items()},
        "figures": figures,
    }
    atomic_write_text(out / "reproduction.json", json.dumps(summary, indent=1, default=str))
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["figure", "quantity", "paper", "ours", "note"])
    for row in table_rows:
        writer.writerow([row.figure, row.quantity, row.paper, row.ours, row.note])
    atomic_write_text(out / "reproduction.csv", buf.getvalue())
    for key, res in results.items():
        res.to_json(out / "runs" / f"{key.replace('^', '')}.json")
    summary["table"] = format_table(table_rows)
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The reproduction's options (``python train.py reproduce`` / ``etc-gym reproduce``)."""
    parser.add_argument("--out", default="reproduction", help="output directory (default: reproduction/)")
    parser.add_argument("--quick", action="store_true", help="short horizons, fewer starts (seconds)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    return parser


def main(argv: list[str] | None = None, prog: str = "etc-gym reproduce") -> int:
    """Command line: ``[--out DIR] [--quick] [--workers N] [--no-plots]``; prints the table."""
    parser = add_arguments(argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0]))
    args = parser.parse_args(argv)
    if not 1 <= args.workers <= MAX_WORKERS:
        parser.error(f"--workers must be from 1 to {MAX_WORKERS}")
    if not args.out.strip():
        parser.error(f"--out must name a folder, got {args.out!r}")
    try:
        check_output_folder(Path(args.out), written_by=LOCK_NAME)  # before minutes of computing
    except OutputFolderError as exc:
        parser.error(str(exc))
    summary = reproduce(args.out, quick=args.quick, workers=args.workers, plots=not args.no_plots)
    print(summary["table"])
    print(
        f"\nwrote {args.out}/reproduction.json, reproduction.csv, runs/, {len(summary['figures'])} figures "
        f"in {summary['wall_time_s']:.0f} s"
    )
    return 0
