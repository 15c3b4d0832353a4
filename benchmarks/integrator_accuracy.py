"""Measure the fixed-step integrator's error against solve_ivp (DOP853, rtol 1e-11) per plant.

    python benchmarks/integrator_accuracy.py [--steps 400]

For each plant, two action patterns from the paper's first initial state: an update at every
check period, and long holds (an update on about 1 step in 25).  Prints the largest error over the
episode relative to each state's scale.
"""

from __future__ import annotations

import argparse

import numpy as np

from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.integrator import solve_ivp_held


def measure(name: str, pattern: str, steps: int, substeps: int) -> tuple[float, float]:
    probe = EventTriggeredEnv(plant=name)
    env = EventTriggeredEnv(plant=name, horizon=steps * probe.dt, substeps=substeps)
    env.reset(seed=5, options={"initial_set": "paper", "index": 0})
    rng = np.random.default_rng(0)
    actions = [1] * steps if pattern == "every_step" else [int(a) for a in rng.random(steps) < 0.04]
    plant = env.plant
    x_ref = env.state
    u_ref = plant.control(x_ref[None])[0]
    errors, refs = [], []
    for action in actions:
        if action == 1:
            u_ref = plant.control(x_ref[None])[0]
        _, _, term, trunc, _ = env.step(action)
        x_ref = solve_ivp_held(plant, x_ref, u_ref, env.dt)
        errors.append(np.abs(env.state - x_ref))
        refs.append(np.abs(x_ref))
        if term or trunc:
            break
    scale = np.max(refs, axis=0) + 1e-12
    return float(np.max(np.array(errors) / scale)), float(np.max(errors))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    args = parser.parse_args()
    print(f"{'plant':10s} {'dt [s]':>8s} {'substeps':>8s} {'pattern':>11s} {'max rel err':>12s} {'max abs err':>12s}")
    for name in ("example1", "example2", "mip"):
        for substeps in (1, 2):
            for pattern in ("every_step", "mostly_hold"):
                rel, absolute = measure(name, pattern, args.steps, substeps)
                dt = EventTriggeredEnv(plant=name).dt
                print(f"{name:10s} {dt:8.4f} {substeps:8d} {pattern:>11s} {rel:12.2e} {absolute:12.2e}")


if __name__ == "__main__":
    main()
