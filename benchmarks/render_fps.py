"""Frames per second of ``render_mode="rgb_array"`` for every plant, and one PNG frame per plant.

    python benchmarks/render_fps.py [--frames 90] [--png-dir docs]

Each plant runs under the paper's rule (``sigma_sf``; MIP: an update every 10th check instant)
through ``gymnasium.make(id, render_mode="rgb_array")``; after a 2 s warm-up a frame is drawn
every 1/30 s of simulated time, as a video recorder at ``render_fps`` would.  Reported: frames
per second of ``env.render()`` alone (wall clock, and per CPU-second for a shared machine) and the
frame shapes.  With ``--png-dir`` the
last frame of each plant is saved as ``render_<plant>.png`` (the README's pictures).
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
from matplotlib.image import imsave

import etc_gym
from etc_gym.baselines import make_rule

PNG_NAMES = {"example1": "render_example1.png", "example2": "render_example2.png", "mip": "render_mip.png"}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=90, help="frames timed per plant")
    parser.add_argument("--png-dir", default=None, help="save one frame per plant here")
    args = parser.parse_args(argv)
    for env_id, plant in etc_gym.PLANT_OF_ID.items():
        env = gym.make(f"etc_gym:{env_id}", render_mode="rgb_array")
        u = env.unwrapped
        rule = make_rule("sigma_sf", u.plant) if plant != "mip" else None
        state = {"obs": env.reset(seed=0)[0], "k": 0}

        def advance(n_steps: int, env=env, rule=rule, state=state) -> None:
            for _ in range(n_steps):
                k = state["k"]
                action = int(rule.predict(state["obs"])[0]) if rule is not None else int(k % 10 == 9)
                state["obs"], _, terminated, truncated, _ = env.step(action)
                state["k"] = k + 1
                if terminated or truncated:
                    state["obs"], _ = env.reset()

        advance(int(round(2.0 / u.dt)))
        env.render()  # first frame: figure, fonts, layout
        per_frame = max(1, int(round(1.0 / (env.metadata["render_fps"] * u.dt))))
        shapes, spent, cpu = set(), 0.0, 0.0
        for _ in range(args.frames):
            advance(per_frame)
            t0, c0 = time.perf_counter(), time.process_time()
            frame = env.render()
            spent += time.perf_counter() - t0
            cpu += time.process_time() - c0
            shapes.add(frame.shape)
        print(
            f"{env_id:<40} {args.frames / spent:7.1f} frames/s wall ({1e3 * spent / args.frames:5.1f} ms/frame), "
            f"{args.frames / cpu:7.1f} per CPU-second, shapes {sorted(shapes)}"
        )
        if args.png_dir:
            os.makedirs(args.png_dir, exist_ok=True)
            path = os.path.join(args.png_dir, PNG_NAMES.get(plant, f"render_{plant}.png"))
            imsave(path, frame)
            print(f"  saved {path}")
        env.close()


if __name__ == "__main__":
    main()
