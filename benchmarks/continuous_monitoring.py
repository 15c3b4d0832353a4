"""CPU time per event of continuous monitoring (``simulate_exact``): the fast solver and the reference.

    python benchmarks/continuous_monitoring.py                  # Example 1 (10 starts, 25 s), MIP
    python benchmarks/continuous_monitoring.py --mip-fast 10 --mip-ref 1 --ex1 6   # shorter

Cases: Example 1, sigma_sf with the exact manifold, the paper's ten starts; the MIP, sigma_sf at
the paper's sigma = 1e-4 from the paper's start (2, 2, pi/2): ``--mip-ref`` seconds with the
``solve_ivp`` reference (about 1 ms per event: keep it short), ``--mip-fast`` seconds (default
the paper's 50 s) with the fast solver.  CPU is ``time.process_time`` around ``simulate_exact``
(code generation for the plant included, done once per plant and process: the first call);
events are the updates after ``t_0``.  For the cases both solvers run, the largest difference of
the event times is printed too.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from etc_gym.baselines import make_rule
from etc_gym.evaluation.continuous import simulate_exact
from etc_gym.plants import get_plant


def _run(rule, plant, starts, horizon, solver):
    events, records = 0, []
    cpu = time.process_time()
    for x0 in starts:
        rec = simulate_exact(rule, plant, x0, horizon, solver=solver, max_events=2_000_000)
        events += len(rec.event_times) - 1
        records.append(rec)
    return time.process_time() - cpu, events, records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ex1", type=float, default=25.0, help="Example 1 horizon [s] (both solvers)")
    parser.add_argument("--mip-ref", type=float, default=2.0, help="MIP horizon of the reference [s]")
    parser.add_argument("--mip-fast", type=float, default=50.0, help="MIP horizon of the fast solver [s]")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    ex1, mip = get_plant("example1"), get_plant("mip")
    cases = [
        (
            "Example 1, 10 paper starts",
            ex1,
            make_rule("sigma_sf", ex1),
            ex1.initial_set("paper"),
            {"solve_ivp": args.ex1, "fast": args.ex1},
        ),
        (
            "MIP, paper start",
            mip,
            make_rule("sigma_sf", mip),
            mip.initial_set("paper")[:1],
            {"solve_ivp": args.mip_ref, "fast": args.mip_ref},
        ),
    ]
    if args.mip_fast != args.mip_ref:
        cases.append(
            ("MIP, paper start", mip, make_rule("sigma_sf", mip), mip.initial_set("paper")[:1], {"fast": args.mip_fast})
        )
    print("| case | horizon | solver | events | CPU [s] | CPU per event [ms] | max event-time diff [s] |")
    print("|---|---|---|---|---|---|---|")
    for label, plant, rule, starts, horizons in cases:
        done = {}
        for solver, horizon in horizons.items():
            cpu, events, records = _run(rule, plant, starts, horizon, solver)
            done[solver] = records
            diff = "-"
            if solver == "fast" and "solve_ivp" in done:
                diff = f"{max(float(np.max(np.abs(a.event_times - b.event_times))) for a, b in zip(done['solve_ivp'], records)):.2g}"
            print(
                f"| {label} | {horizon:g} s | {solver} | {events} | {cpu:.2f} | {1e3 * cpu / max(events, 1):.3f} | {diff} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
