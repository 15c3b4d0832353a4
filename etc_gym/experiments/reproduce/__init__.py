"""Re-run every experiment of the paper and print, figure by figure, the paper's value beside ours.

    python train.py reproduce                    # full run (a few minutes on 2 cores); or: etc-gym reproduce
    python train.py reproduce --quick            # seconds: short horizons, fewer starts (for tests)
    python train.py reproduce --out results/paper --workers 2

Experiments (continuous monitoring, :mod:`etc_gym.evaluation.continuous`, as the paper simulates):

* **Example 1** (figure ``Cumulative_Example1``): ``sigma_sf`` with the exact manifold,
  ``sigma = 1/16``, the ten starts ``0.1 (cos, sin)(2 pi k / 10)``, 25 s; inter-event statistics
  before and after 15 s; time-triggered control at period MIETs (updates, largest state
  difference); the same rule at check instants of the plant's ``dt`` for comparison.
* **Example 2** (figure ``Example_2_sim``): ``sigma = 0.03`` with ``h^a_1``, ``h^a_2``, ``h^a_3``
  (series orders 2, 4, 6) on the sets P1 and P2 (ten starts each around the paper's samples
  ``(0.04, 0.01, 0.01)`` and ``(0.4, 0.1, 0.1)``), 20 s; time-triggered at MIETs.
* **MIP** (figures ``Chap5_sim4``, ``Chap5_sim6``): from ``(x, y, theta) = (2, 2, pi/2)``
  upright, with the paper's ``sigma = 1e-4`` and with the computed bound; time-triggered at
  MIETs.  The horizon is shorter than the paper's (``MIP_HORIZON``): the rule fires every few
  tenths of a millisecond, and continuous monitoring costs about 2 ms of CPU per event.

Writes to ``--out`` (default ``reproduction/``): ``reproduction.json`` (every number, with the
settings), ``reproduction.csv`` (the comparison table), ``runs/*.json`` (per-run metrics) and the
figures as PNG.  ``docs/paper_notes.md`` explains each difference from the paper.
"""

from etc_gym.experiments.reproduce.jobs import Job, run_job
from etc_gym.experiments.reproduce.paper import EX2_ORDERS, MIP_HORIZON
from etc_gym.experiments.reproduce.run import add_arguments, main, reproduce

__all__ = ["EX2_ORDERS", "Job", "MIP_HORIZON", "add_arguments", "main", "reproduce", "run_job"]
