"""Throughput of the etc-gym environments, side by side with Gymnasium's CartPole.

Prints, in one run on the same machine:

* single-env steps per second for every plant (``gymnasium.make``, random actions) beside
  ``gymnasium.make("CartPole-v1")``;
* batched env-steps per second of :class:`~etc_gym.envs.vector_env.EventTriggeredVectorEnv` for
  N = 1, 64, 1024, 8192 beside Gymnasium's ``CartPoleVectorEnv`` at the same N, and the cost per
  env-step (the curve should fall up to N = 1024 and stay flat beyond);
* PPO training frames per second on the batched env (SB3 adapter) against ``DummyVecEnv`` of
  single envs, with identical hyperparameters and one torch thread;
* memory per environment.

Every figure is measured in alternating rounds (ours, the reference, ours, ...) and the median is
reported, so that load from other processes hits both sides alike; the ratios are the figures to
compare.  Run ``python benchmarks/throughput.py`` (about 3 minutes) or ``--quick`` (about 40 s).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
import tracemalloc
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import etc_gym
from etc_gym.envs.vector_env import EventTriggeredVectorEnv

PLANT_IDS = {plant: env_id for env_id, plant in etc_gym.PLANT_OF_ID.items()}


def _rate(run: Callable[[int], int], seconds: float) -> float:
    """Items per second of ``run(k)`` (which does ``k`` iterations and returns the items done)."""
    run(2)  # warm up
    k, elapsed, done = 4, 0.0, 0
    while elapsed < seconds:
        t0 = time.perf_counter()
        done = run(k)
        elapsed = time.perf_counter() - t0
        if elapsed < seconds:
            k *= 2
    return done / elapsed


def _alternate(measures: dict[str, Callable[[], float]], rounds: int) -> dict[str, float]:
    """Median of each measure over ``rounds`` alternating rounds."""
    samples: dict[str, list[float]] = {name: [] for name in measures}
    for _ in range(rounds):
        for name, measure in measures.items():
            samples[name].append(measure())
    return {name: statistics.median(values) for name, values in samples.items()}


def single_env_runner(env_id: str, **kwargs) -> Callable[[int], int]:
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 2, size=4096).tolist()

    def run(k: int) -> int:
        step, reset = env.step, env.reset
        for i in range(k):
            _, _, terminated, truncated, _ = step(actions[i & 4095])
            if terminated or truncated:
                reset()
        return k

    return run


def vector_runner(env, n_envs: int) -> Callable[[int], int]:
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 2, size=(64, n_envs))

    def run(k: int) -> int:
        step = env.step
        for i in range(k):
            step(actions[i & 63])
        return k * n_envs

    return run


def cartpole_vector(n_envs: int):
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    return CartPoleVectorEnv(num_envs=n_envs)


def bench_single(plants: list[str], seconds: float, rounds: int) -> None:
    print("\n== Single environment (gymnasium.make, random actions), steps/s ==")
    measures = {"CartPole-v1": single_env_runner("CartPole-v1")}
    for plant in plants:
        measures[plant] = single_env_runner(PLANT_IDS[plant])
    rates = _alternate({name: (lambda r=r: _rate(r, seconds)) for name, r in measures.items()}, rounds)
    ref = rates["CartPole-v1"]
    print(f"{'env':<14}{'steps/s':>12}{'vs CartPole':>14}{'us/step':>10}")
    for name, rate in rates.items():
        print(f"{name:<14}{rate:>12,.0f}{rate / ref:>14.3f}{1e6 / rate:>10.1f}")
    if "example1" in rates:
        ratio = rates["example1"] / ref
        print(f"target: Example 1 >= 1/10 of CartPole-v1: ratio {ratio:.3f} -> {'MET' if ratio >= 0.1 else 'NOT MET'}")


def bench_batched(plants: list[str], sizes: list[int], seconds: float, rounds: int) -> None:
    print("\n== Batched environments, env-steps/s (NEXT_STEP autoreset, random actions) ==")
    print(
        f"{'plant':<10}{'N':>6}{'env-steps/s':>14}{'ns/env-step':>13}{'CartPoleVec':>14}{'ns/env-step':>13}{'ratio':>8}"
    )
    target_ratio = None
    for n_envs in sizes:
        measures = {"cartpole": vector_runner(cartpole_vector(n_envs), n_envs)}
        for plant in plants:
            measures[plant] = vector_runner(EventTriggeredVectorEnv(plant, num_envs=n_envs), n_envs)
        rates = _alternate({name: (lambda r=r: _rate(r, seconds)) for name, r in measures.items()}, rounds)
        ref = rates["cartpole"]
        for plant in plants:
            rate = rates[plant]
            print(
                f"{plant:<10}{n_envs:>6}{rate:>14,.0f}{1e9 / rate:>13.1f}{ref:>14,.0f}{1e9 / ref:>13.1f}"
                f"{rate / ref:>8.3f}"
            )
            if plant == "example1" and n_envs == 1024:
                target_ratio = rate / ref
    if target_ratio is not None:
        print(
            f"target: Example 1 at N=1024 >= 1/4 of CartPoleVectorEnv: ratio {target_ratio:.3f} -> "
            f"{'MET' if target_ratio >= 0.25 else 'NOT MET'}"
        )


def bench_ppo(total_steps: int, n_envs: int, rounds: int) -> None:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from etc_gym.envs.sb3_adapter import make_sb3_vec_env

    torch.set_num_threads(1)
    hyper = dict(n_steps=64, batch_size=1024, n_epochs=4, learning_rate=3e-4, gamma=0.99, device="cpu", seed=0)
    print(
        f"\n== PPO training (SB3 MlpPolicy, {n_envs} envs, {hyper['n_steps']} steps/env per rollout, batch "
        f"{hyper['batch_size']}, {hyper['n_epochs']} epochs, 1 torch thread), frames/s =="
    )
    env_id = PLANT_IDS["example1"]

    def batched() -> float:
        venv = VecMonitor(make_sb3_vec_env("example1", n_envs, seed=0))
        return _learn_fps(PPO("MlpPolicy", venv, verbose=0, **hyper), total_steps)

    def dummy() -> float:
        venv = VecMonitor(DummyVecEnv([lambda: gym.make(env_id) for _ in range(n_envs)]))
        venv.seed(0)
        return _learn_fps(PPO("MlpPolicy", venv, verbose=0, **hyper), total_steps)

    rates = _alternate({"batched (SB3 adapter)": batched, "DummyVecEnv of single envs": dummy}, rounds)
    ref = rates["DummyVecEnv of single envs"]
    for name, rate in rates.items():
        print(f"{name:<30}{rate:>10,.0f} fps{rate / ref:>8.2f}x")
    ratio = rates["batched (SB3 adapter)"] / ref
    print(f"target: PPO on the batched env >= 2x DummyVecEnv: {ratio:.2f}x -> {'MET' if ratio >= 2 else 'NOT MET'}")


def _learn_fps(model, total_steps: int) -> float:
    t0 = time.perf_counter()
    model.learn(total_steps)
    return model.num_timesteps / (time.perf_counter() - t0)


def bench_memory(n_envs: int) -> None:
    print(f"\n== Memory per environment (N = {n_envs}, tracemalloc) ==")
    from stable_baselines3.common.vec_env import DummyVecEnv

    def measure(make: Callable[[], object], step: Callable[[object], None]) -> tuple[float, float]:
        tracemalloc.start()
        obj = make()
        step(obj)
        held, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        step(obj)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return held / n_envs, (peak - held) / n_envs

    actions = np.random.default_rng(0).integers(0, 2, size=n_envs)

    def ours() -> object:
        env = EventTriggeredVectorEnv("example1", num_envs=n_envs)
        env.reset(seed=0)
        return env

    def cart() -> object:
        env = cartpole_vector(n_envs)
        env.reset(seed=0)
        return env

    n_single = min(n_envs, 256)

    def singles() -> object:
        venv = DummyVecEnv([lambda: gym.make(PLANT_IDS["example1"]) for _ in range(n_single)])
        venv.reset()
        return venv

    def step_singles(venv) -> None:
        venv.step(actions[:n_single])

    rows = [
        ("EventTriggeredVectorEnv example1", *measure(ours, lambda e: e.step(actions))),
        ("CartPoleVectorEnv", *measure(cart, lambda e: e.step(actions))),
    ]
    held, peak = measure(singles, step_singles)
    rows.append((f"DummyVecEnv of {n_single} single envs", held * n_envs / n_single, peak * n_envs / n_single))
    print(f"{'env':<36}{'held B/env':>12}{'step peak B/env':>17}")
    for name, held, peak in rows:
        print(f"{name:<36}{held:>12,.0f}{peak:>17,.0f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="short measurements (about 40 s in all)")
    parser.add_argument("--seconds", type=float, default=None, help="seconds per measurement (default 0.5, quick 0.2)")
    parser.add_argument("--rounds", type=int, default=None, help="alternating rounds per figure (default 3, quick 1)")
    parser.add_argument("--sizes", default="1,64,1024,8192", help="batch sizes N")
    parser.add_argument("--plants", default="example1,example2,mip", help="plants to measure")
    parser.add_argument("--ppo-steps", type=int, default=None, help="PPO frames per run (default 16384, quick 8192)")
    parser.add_argument("--ppo-envs", type=int, default=64, help="parallel envs for PPO")
    parser.add_argument("--skip-ppo", action="store_true", help="leave out the PPO comparison")
    args = parser.parse_args(argv)
    seconds = args.seconds or (0.2 if args.quick else 0.5)
    rounds = args.rounds or (1 if args.quick else 3)
    ppo_steps = args.ppo_steps or (8192 if args.quick else 16384)
    plants = [p for p in args.plants.split(",") if p]
    unknown = set(plants) - set(PLANT_IDS)
    if unknown:
        parser.error(f"unknown plant(s) {sorted(unknown)}; known: {sorted(PLANT_IDS)}")
    sizes = [int(s) for s in args.sizes.split(",") if s]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"etc-gym throughput; python {platform.python_version()}, numpy {np.__version__}, gymnasium "
        f"{gym.__version__}, {os.cpu_count()} cores, load average {load:.1f} at start "
        "(other processes share the machine: compare the ratios)"
    )
    print("command: " + " ".join([os.path.basename(sys.executable), *sys.argv]))
    for plant in plants:  # build (and cache) every plant before timing
        EventTriggeredVectorEnv(plant, num_envs=1)
    bench_single(plants, seconds, rounds)
    bench_batched(plants, sizes, seconds, rounds)
    if not args.skip_ppo:
        bench_ppo(ppo_steps, args.ppo_envs, 1 if args.quick else 2)
    bench_memory(max(sizes))


if __name__ == "__main__":
    main()
