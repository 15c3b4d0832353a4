"""Ray RLlib's PPO on an event-level id of etc-gym, in an environment where RLlib is installed.

RLlib pins Gymnasium exactly (``ray[rllib]==2.61.0``: ``gymnasium==1.2.2``), so it lives in an
environment of its own (``tools/check_rllib.sh`` makes one; ``docs/training.md`` says how).  This
script trains a few iterations on ``etc_gym:etc_gym/CenterManifoldExample1-Events-v0`` (the
``etc_gym:`` form: RLlib's env runners import etc-gym themselves) and checks what RLlib saw:
the env's spaces, episodes that ended, a finite mean return.

    python tools/rllib_events.py --iterations 1
"""

from __future__ import annotations

import argparse
import math
import sys

ENV_ID = "etc_gym:etc_gym/CenterManifoldExample1-Events-v0"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=1, help="PPO iterations (default 1)")
    parser.add_argument("--env", default=ENV_ID, help=f"an etc-gym id (default {ENV_ID})")
    parser.add_argument("--horizon", type=float, default=5.0, help="episode length in seconds (default 5)")
    args = parser.parse_args(argv)

    import gymnasium as gym
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig

    import etc_gym

    print(f"gymnasium {gym.__version__}, ray {ray.__version__}, etc-gym {etc_gym.__version__}")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        config = (
            PPOConfig()
            .environment(args.env, env_config={"horizon": args.horizon})
            .env_runners(num_env_runners=0, num_envs_per_env_runner=1)
            .training(train_batch_size=128, minibatch_size=64, num_epochs=2)
            .debugging(seed=0)
        )
        algo = config.build_algo()
        episodes, mean = 0, math.nan
        for i in range(args.iterations):
            result = algo.train()
            runners = result["env_runners"]
            episodes += int(runners.get("num_episodes", 0))
            mean = float(runners.get("episode_return_mean", math.nan))
            print(f"iteration {i + 1}: {episodes} episodes so far, mean return {mean:.3f}")
        spaces = algo.env_runner.env.single_observation_space, algo.env_runner.env.single_action_space
        algo.stop()
    finally:
        ray.shutdown()
    expected = gym.make(args.env, horizon=args.horizon)
    assert spaces == (expected.observation_space, expected.action_space), spaces
    assert episodes >= 1 and math.isfinite(mean), (episodes, mean)
    print(f"ok: RLlib PPO ran on {args.env} ({episodes} episodes, mean return {mean:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
