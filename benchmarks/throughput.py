"""Throughput of the etc-gym environments, side by side with Gymnasium's CartPole.

Prints, in one run on the same machine:

* single-env steps per second for every plant (``gymnasium.make``, random actions) beside
  ``gymnasium.make("CartPole-v1")``, with the target Example 1 >= 0.9x;
* batched env-steps per second of :class:`~etc_gym.envs.vector_env.EventTriggeredVectorEnv` at
  N = 1024 and 8192 (``--sizes``) beside Gymnasium's ``CartPoleVectorEnv`` at the same N (targets:
  Example 1 at N = 1024 >= 1.0x; MIP >= 0.5x), the compiled step on one thread and (``x2``,
  ``ETC_GYM_JIT_THREADS=2``) on two; the targets are judged on one thread, as CartPole runs;
* the shielded configuration (:class:`etc_gym.baselines.certified.Shield` around random actions)
  and the disturbed and noisy scenarios (``scenario="disturbed"`` / ``"noisy"``) as the cost of
  one step relative to the plain step, for the single env and at N = 1024 (target: at most 2x);
  settled (after
  :data:`SETTLED_AFTER` steps) and, shielded, in the episodes' approach to the origin as well
  (:data:`APPROACH_WINDOW`), where the shield's cost is highest;
* a profile (cProfile, by own time) of the single env and of N = 1024: where the time goes;
* PPO training frames per second on the batched env against ``DummyVecEnv`` (``--ppo``) and the
  memory per environment (``--memory``).

Every figure is measured in alternating rounds (ours, the reference, ours, ...) and the best round
is reported, so that load from other processes (which only ever slows a round down) hits both
sides alike; the ratios are the figures to compare.  ``python benchmarks/throughput.py`` (about
2.5 minutes on an idle 2-core machine; ``--quick``: about 1.5 minutes).  Start-up costs (import,
``--help``, the first step cold and warm): ``benchmarks/startup.py``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import platform
import pstats
import sys
import time
import tracemalloc
from collections.abc import Callable
from contextlib import contextmanager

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
    """Best of each measure over ``rounds`` alternating rounds."""
    samples: dict[str, list[float]] = {name: [] for name in measures}
    for _ in range(rounds):
        for name, measure in measures.items():
            samples[name].append(measure())
    return {name: max(values) for name, values in samples.items()}


@contextmanager
def _threads(threads: int):
    """``ETC_GYM_JIT_THREADS`` set while environments are built (the core reads it then)."""
    old = os.environ.get("ETC_GYM_JIT_THREADS")
    os.environ["ETC_GYM_JIT_THREADS"] = str(threads)
    try:
        yield
    finally:
        if old is None:
            del os.environ["ETC_GYM_JIT_THREADS"]
        else:
            os.environ["ETC_GYM_JIT_THREADS"] = old


def _variants() -> list[tuple[str, int]]:
    """The batched step's variants measured here: one thread (the default) and two."""
    return [("serial", 1), ("x2", 2)] if (os.cpu_count() or 1) >= 2 else [("serial", 1)]


class RandomPolicy:
    """Random actions with the SB3 ``predict`` signature (what the shield wraps here), drawn ahead
    like the plain runs' actions, so the shielded figure measures the shield, not the draws."""

    def __init__(self, seed: int = 0) -> None:
        self.table = np.random.default_rng(seed).integers(0, 2, size=1 << 16)
        self.position = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        k = obs.shape[0] if obs.ndim == 2 else 1
        start = self.position % (self.table.size - k)
        self.position = start + k
        actions = self.table[start : start + k]
        return (actions if obs.ndim == 2 else int(actions[0])), state


def _shield_for(env, plant_name: str):
    from etc_gym.baselines.shield import Shield
    from etc_gym.plants import get_plant

    core = env.unwrapped.core
    return Shield(RandomPolicy(), get_plant(plant_name), rho=0.0, config=core.config)


def single_env_runner(env_id: str, shielded: str | None = None, **kwargs) -> Callable[[int], int]:
    """Steps of ``gymnasium.make(env_id)`` with random actions (or a shield's actions around them)."""
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 2, size=4096).tolist()
    shield = _shield_for(env, shielded) if shielded else None
    current = [obs]

    def run(k: int) -> int:
        step, reset = env.step, env.reset
        if shield is None:
            for i in range(k):
                _, _, terminated, truncated, _ = step(actions[i & 4095])
                if terminated or truncated:
                    reset()
            return k
        obs = current[0]
        for _ in range(k):
            action, _ = shield.predict(obs)
            obs, _, terminated, truncated, _ = step(int(action))
            if terminated or truncated:
                obs, _ = reset()
        current[0] = obs
        return k

    run.shield = shield  # type: ignore[attr-defined]
    return run


def vector_runner(env, n_envs: int, shielded: str | None = None) -> Callable[[int], int]:
    obs, _ = env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 2, size=(64, n_envs))
    shield = _shield_for(env, shielded) if shielded else None
    current = [obs]

    def run(k: int) -> int:
        step = env.step
        if shield is None:
            for i in range(k):
                step(actions[i & 63])
            return k * n_envs
        obs = current[0]
        for _ in range(k):
            obs = step(shield.predict(obs)[0])[0]
        current[0] = obs
        return k * n_envs

    run.shield = shield  # type: ignore[attr-defined]
    return run


def cartpole_vector(n_envs: int):
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    return CartPoleVectorEnv(num_envs=n_envs)


def _verdict(ratio: float, target: float, goal: float | None = None) -> str:
    met = "MET" if ratio >= target else "NOT MET"
    return f"{ratio:.3f} (target {target}{f', goal {goal}' if goal else ''}) -> {met}"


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
        print(f"target: single env example1 vs CartPole-v1: {_verdict(rates['example1'] / ref, 0.9)}")


def bench_batched(plants: list[str], sizes: list[int], seconds: float, rounds: int) -> None:
    print("\n== Batched environments, env-steps/s (NEXT_STEP autoreset, random actions) ==")
    variants = _variants()
    print(
        f"{'plant':<10}{'path':<8}{'N':>6}{'env-steps/s':>14}{'ns/env-step':>13}{'CartPoleVec':>14}"
        f"{'ns/env-step':>13}{'ratio':>8}"
    )
    verdicts = []
    for n_envs in sizes:
        measures = {"cartpole": vector_runner(cartpole_vector(n_envs), n_envs)}
        for plant in plants:
            for path, threads in variants:
                with _threads(threads):
                    measures[f"{plant}/{path}"] = vector_runner(EventTriggeredVectorEnv(plant, num_envs=n_envs), n_envs)
        rates = _alternate({name: (lambda r=r: _rate(r, seconds)) for name, r in measures.items()}, rounds)
        ref = rates["cartpole"]
        for plant in plants:
            for path, threads in variants:
                rate = rates[f"{plant}/{path}"]
                print(
                    f"{plant:<10}{path:<8}{n_envs:>6}{rate:>14,.0f}{1e9 / rate:>13.1f}{ref:>14,.0f}"
                    f"{1e9 / ref:>13.1f}{rate / ref:>8.3f}"
                )
                if n_envs == 1024 and plant in ("example1", "mip") and threads == 1:
                    target = 1.0 if plant == "example1" else 0.5
                    verdicts.append(f"target: {plant} at N=1024 vs CartPoleVectorEnv: {_verdict(rate / ref, target)}")
    for line in verdicts:
        print(line)
    if any(threads > 1 for _, threads in variants):
        print("(x2 runs on two threads against CartPoleVectorEnv's one: shown, not judged against the targets)")


SETTLED_AFTER = {"single": 8000, "batched": 6000}
"""Steps each configuration runs before its settled figures are timed (at most a third of the
plant's episode).  Every episode starts far from the origin (the MIP: the first ~8 s, about 4000
check periods, approach the manifold); there a fifth of the held checks can keep no certificate,
and the shield then predicts the update as well (for its count of unavoidable breaches), so its
cost depends on the phase of the episodes.  A batch stays in phase (shielded episodes rarely fail,
and all start together), so the figures are taken in two windows of the first episode: settled
(after these steps, :data:`SETTLED_STEPS` per round, the rounds one after another) and the
approach (:data:`APPROACH_WINDOW`)."""
SETTLED_STEPS = {"single": 3000, "batched": 800}
"""Timed steps per round of the settled figures (fewer where the rounds would leave the episode)."""
APPROACH_WINDOW = {"single": (500, 3500), "batched": (200, 600)}
"""``(untimed, timed)`` steps after ``reset(seed=0)`` of the approach-phase figures (a fresh
environment per round, so every round and configuration times the same steps)."""


def _settled_window(plant: str, group: str, rounds: int) -> tuple[int, int]:
    """``(start, steps)``: the settled figures time ``rounds`` windows of ``steps`` steps from ``start``,
    all inside the first episode."""
    from etc_gym.plants import get_plant

    task = get_plant(plant).task
    horizon = int(round(task.horizon / task.dt))
    start = min(SETTLED_AFTER[group], horizon // 3)
    return start, min(SETTLED_STEPS[group], (horizon - start) // (rounds + 1))


def _timed(run, steps: int) -> float:
    """Steps per second of the batch over ``run(steps)``."""
    t0 = time.perf_counter()
    run(steps)
    return steps / (time.perf_counter() - t0)


def _configuration_runner(plant: str, kind: str, kwargs: dict, shield: str | None, n_envs: int):
    """A fresh runner of one configuration (it counts env-steps; the figures count batch steps)."""
    if kind == "single":
        return single_env_runner(PLANT_IDS[plant], plant if shield else None, **kwargs)
    env = EventTriggeredVectorEnv(plant, num_envs=n_envs, **kwargs)
    return vector_runner(env, n_envs, plant if shield else None)


def _held_checks_breaking(run) -> str:
    """The share of the shield's held checks where holding breaks the certificate (each costs one
    more one-step prediction: the update, for the count of unavoidable breaches)."""
    c = run.shield.counters
    return f"  {c['forced'] / max(1, c['checks'] - c['policy_updates']):.0%} of held checks"


def bench_configurations(plants: list[str], n_envs: int, rounds: int) -> None:
    print(
        f"\n== Shield and scenarios: cost of one step relative to the plain step (random actions; single env "
        f"and N = {n_envs}; settled: {rounds} rounds of up to {SETTLED_STEPS['single']} / {SETTLED_STEPS['batched']} "
        f"steps after up to {SETTLED_AFTER['single']} / {SETTLED_AFTER['batched']} (inside the first episode); "
        f"approach: steps {'-'.join(map(str, _window('single')))} / {'-'.join(map(str, _window('batched')))} "
        "after the reset; target <= 2x) =="
    )
    print(f"{'plant':<10}{'env':<14}{'configuration':<20}{'us/step':>11}{'x plain':>9}  shield: holding breaks V at")
    configurations = [("plain", {}, None), ("shielded", {}, "shield"), ("disturbed", {"scenario": "disturbed"}, None)]
    configurations.append(("noisy", {"scenario": "noisy"}, None))
    kinds = ["single", f"N={n_envs}"]
    worst: dict[str, float] = {}
    for plant in plants:
        for kind in kinds:
            group = "single" if kind == "single" else "batched"
            start, steps = _settled_window(plant, group, rounds)
            runs = {}
            for name, kwargs, shield in configurations:
                run = _configuration_runner(plant, kind, kwargs, shield, n_envs)
                run(start)
                if run.shield is not None:
                    run.shield.reset_counters()
                runs[name] = run
            settled: dict[str, list[float]] = {name: [] for name in runs}
            for _ in range(rounds):  # alternating, each configuration's windows one after another
                for name, run in runs.items():
                    settled[name].append(_timed(run, steps))
            untimed, timed = APPROACH_WINDOW[group]
            approach: dict[str, list[float]] = {"plain": [], "shielded": []}
            shielded_runs = []
            for _ in range(rounds):
                for name, kwargs, shield in configurations[:2]:
                    run = _configuration_runner(plant, kind, kwargs, shield, n_envs)
                    run(untimed)
                    if run.shield is not None:
                        run.shield.reset_counters()
                        shielded_runs.append(run)
                    approach[name].append(_timed(run, timed))
            rows = [(name, max(v), max(settled["plain"]), runs[name]) for name, v in settled.items()]
            rows += [
                (f"{name}, approach", max(v), max(approach["plain"]), shielded_runs[-1]) for name, v in approach.items()
            ]
            for name, rate, plain, run in rows:
                cost = plain / rate
                share = _held_checks_breaking(run) if name.startswith("shielded") else ""
                print(f"{plant:<10}{kind:<14}{name:<20}{1e6 / rate:>11.1f}{cost:>9.2f}{share}")
                if not name.startswith("plain"):
                    key = f"{name} ({kind})"
                    worst[key] = max(worst.get(key, 0.0), cost)
    for key, cost in worst.items():
        print(
            f"target: {key} costs <= 2x the plain step: worst over plants {cost:.2f}x -> {'MET' if cost <= 2 else 'NOT MET'}"
        )


def _window(group: str) -> tuple[int, int]:
    untimed, timed = APPROACH_WINDOW[group]
    return untimed, untimed + timed


def _profile(label: str, run: Callable[[int], int], k: int, top: int) -> None:
    run(2)
    profiler = cProfile.Profile()
    profiler.enable()
    run(k)
    profiler.disable()
    stream = io.StringIO()
    stats = pstats.Stats(profiler, stream=stream)
    total = stats.total_tt  # type: ignore[attr-defined]
    print(f"\n-- {label}: {k} steps, {1e6 * total / k:.1f} us/step under the profiler; own time by function --")
    rows = sorted(stats.stats.items(), key=lambda item: item[1][2], reverse=True)  # type: ignore[attr-defined]
    for (filename, line, func), (_, calls, tottime, _cum, _) in rows[:top]:
        where = filename.split("site-packages/")[-1].split("etc_gym/")[-1] if "/" in filename else filename
        print(
            f"{100 * tottime / total:6.1f}%  {1e6 * tottime / k:8.2f} us/step  {calls / k:5.1f} calls  {func} ({where}:{line})"
        )


def bench_profile(seconds: float) -> None:
    print("\n== Profile: where the time goes (cProfile; the profiler itself adds a cost per Python call) ==")
    _profile("single env, Example 1 (gymnasium.make)", single_env_runner(PLANT_IDS["example1"]), 20000, 14)
    _profile("single env, MIP (gymnasium.make)", single_env_runner(PLANT_IDS["mip"]), 10000, 14)
    example1 = vector_runner(EventTriggeredVectorEnv("example1", num_envs=1024), 1024)
    mip = vector_runner(EventTriggeredVectorEnv("mip", num_envs=1024), 1024)
    _profile("batched, Example 1, N = 1024", example1, 300, 14)
    _profile("batched, MIP, N = 1024", mip, 100, 14)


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
    parser.add_argument("--quick", action="store_true", help="short measurements (about 1.5 minutes in all)")
    parser.add_argument("--seconds", type=float, default=None, help="seconds per measurement (default 0.4, quick 0.15)")
    parser.add_argument(
        "--rounds", type=int, default=None, help="alternating rounds per figure, best kept (default 3, quick 2)"
    )
    parser.add_argument("--sizes", default="1024,8192", help="batch sizes N")
    parser.add_argument("--plants", default="example1,example2,mip", help="plants to measure")
    parser.add_argument("--skip-profile", action="store_true", help="leave out the profile breakdown")
    parser.add_argument("--ppo", action="store_true", help="add the PPO comparison (about 2 minutes)")
    parser.add_argument("--ppo-steps", type=int, default=None, help="PPO frames per run (default 16384, quick 8192)")
    parser.add_argument("--ppo-envs", type=int, default=64, help="parallel envs for PPO")
    parser.add_argument("--memory", action="store_true", help="add the memory per environment")
    parser.add_argument("--skip-ppo", action="store_true", help=argparse.SUPPRESS)  # the default now (older commands)
    args = parser.parse_args(argv)
    seconds = args.seconds or (0.15 if args.quick else 0.4)
    rounds = args.rounds or (2 if args.quick else 3)
    ppo_steps = args.ppo_steps or (8192 if args.quick else 16384)
    plants = [p for p in args.plants.split(",") if p]
    unknown = set(plants) - set(PLANT_IDS)
    if unknown:
        parser.error(f"unknown plant(s) {sorted(unknown)}; known: {sorted(PLANT_IDS)}")
    sizes = [int(s) for s in args.sizes.split(",") if s]
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(
        f"etc-gym {etc_gym.__version__} throughput; python {platform.python_version()}, numpy {np.__version__}, "
        f"gymnasium {gym.__version__}, {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} "
        f"{load[2]:.2f} at start (other processes share the machine: compare the ratios)"
    )
    print("command: " + " ".join([os.path.basename(sys.executable), *sys.argv]))
    for plant in plants:  # build (and cache) every plant before timing
        EventTriggeredVectorEnv(plant, num_envs=1)
    t0 = time.perf_counter()
    bench_single(plants, seconds, rounds)
    bench_batched(plants, sizes, seconds, rounds)
    bench_configurations([p for p in ("example1", "mip") if p in plants], 1024, rounds)
    if not args.skip_profile:
        bench_profile(seconds)
    if args.ppo:
        bench_ppo(ppo_steps, args.ppo_envs, 1 if args.quick else 2)
    if args.memory:
        bench_memory(max(sizes))
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"\nload average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the end; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
