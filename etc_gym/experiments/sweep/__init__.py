"""Sweeps over plants, seeds, update costs (PPO) and thresholds sigma (analytic rules).

A sweep is a list of :class:`Trial` s (built by :func:`expand_grid`). Every trial runs through
one function, :func:`run_trial`, whichever backend runs it:

* ``local`` (default): worker processes of a :class:`~concurrent.futures.ProcessPoolExecutor`,
  one per core;
* ``ray``: Ray Tune trials (a function trainable that calls :func:`run_trial`) on a running Ray
  cluster (``address``) or on a Ray instance started on this machine.

Each trial writes its own record ``<out>/trials/<trial_id>.json`` atomically. A trial that raises
is recorded with ``status = "failed"`` and its error; the others go on. Running the same sweep
again skips every trial whose record says ``status = "ok"`` (failed trials are run again).
:func:`merge_records` turns the records into one table (mean and standard deviation over
seeds), written as CSV and JSON and printed; :func:`plot_pareto` draws updates against cost per
plant, learned and analytic.

Command line: ``python train.py sweep ...`` or ``etc-gym sweep ...`` (see
``docs/sweeps.md``).
"""

from etc_gym.experiments.sweep.backends import SweepResult, run_trials
from etc_gym.experiments.sweep.cli import add_sweep_arguments, main, run_sweep
from etc_gym.experiments.sweep.grid import KINDS, Trial, expand_grid
from etc_gym.experiments.sweep.report import format_table, merge_records, plot_pareto, write_table
from etc_gym.experiments.sweep.trials import (
    METRICS,
    RecordWarning,
    load_records,
    record_path,
    record_problem,
    run_trial,
    write_record,
)

__all__ = [
    "KINDS",
    "METRICS",
    "Trial",
    "SweepResult",
    "expand_grid",
    "run_trial",
    "run_trials",
    "record_path",
    "write_record",
    "load_records",
    "RecordWarning",
    "record_problem",
    "merge_records",
    "format_table",
    "write_table",
    "plot_pareto",
    "add_sweep_arguments",
    "run_sweep",
    "main",
]
