"""Train a PPO trigger for one plant and compare it with the paper's triggering rules.

    python train.py                                   # Example 1: a few minutes of training, then the comparison
    python train.py --plant example2 --timesteps 500000 --seed 1 --update-cost 0.005
    python train.py --resume                          # continue runs/example1_seed0 from its checkpoint
    python train.py evaluate --model runs/example1_seed0/best_trigger.zip
    python train.py reproduce                         # the paper's experiments
    python train.py sweep --help                      # grids over plants, seeds, costs

The same commands are installed as the console script ``etc-gym`` (``etc-gym train``, ...);
both run :func:`etc_gym.cli.main`.
"""

import sys

from etc_gym.cli import main

if __name__ == "__main__":
    sys.exit(main(prog="train.py"))
