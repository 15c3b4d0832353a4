"""Robustness of the analytic triggers under the named scenarios, on every plant.

For each plant and trigger (the paper's rule at its sigma, the greedy certified rule at rho 0,
dynamic triggering on the paper's threshold, time-triggered control at the paper's rule's mean
inter-event time), the named scenarios of :mod:`etc_gym.envs.scenario` (nominal, disturbed, noisy,
mismatched where the plant has parameters, delayed, lossy) from the plant's reference starts at
its check period and horizon, with the same seed (the same disturbance realisation for every
trigger): updates, D, J, the empirical ultimate bound (means [95 % bootstrap interval] over the
starts; ``xR``: ratio to nominal), avoidable / unavoidable breaches and failures, as a Markdown
table.  Learned triggers (nominal- and robust-trained PPO) are not in it yet.

    python benchmarks/robustness.py --plants example1 example2 mip
"""

from __future__ import annotations

import argparse
import time
import warnings

from etc_gym.baselines import make_rule
from etc_gym.envs.scenario import NAMED_SCENARIOS
from etc_gym.evaluation import evaluate
from etc_gym.evaluation.scenarios import evaluate_scenarios, format_scenario_table
from etc_gym.plants import get_plant


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plants", nargs="+", default=["example1", "example2", "mip"])
    parser.add_argument("--seed", type=int, default=0, help="seed of the scenarios' draws and the bootstrap")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)
    print("| trigger | scenario | updates | D | J | ultimate bound | avoidable / unavoidable | failures |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.plants:
        start = time.perf_counter()
        plant = get_plant(name)
        scenarios = [s for s in NAMED_SCENARIOS if s != "mismatched" or plant.spec.parameters]
        paper = make_rule("sigma_sf", plant)
        mean_iet = evaluate(paper, "reference", reference=False, deviation=False).aggregate["inter_event_mean"]
        triggers = {
            "sigma_sf (paper)": paper,
            "greedy_certified": make_rule("greedy_certified", plant, rho=0.0),
            "dynamic_sigma_sf (0.01, 1)": make_rule("dynamic_sigma_sf", plant, lam=0.01, theta=1.0),
            f"time_triggered @ {mean_iet * 1e3:.3g} ms": make_rule("time_triggered", plant, period=mean_iet),
        }
        for label, trigger in triggers.items():
            rows = evaluate_scenarios(trigger, scenarios, "reference", seed=args.seed)
            for line in format_scenario_table(f"{name}: {label}", rows):
                print(line, flush=True)
        print(f"<!-- {name}: {time.perf_counter() - start:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
