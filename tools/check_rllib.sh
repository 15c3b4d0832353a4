#!/usr/bin/env bash
# The RLlib recipe of docs/training.md, run: Ray RLlib in an environment of its own (RLlib pins
# Gymnasium exactly, ray[rllib]==2.61.0 -> gymnasium==1.2.2, so it cannot share the environment of
# etc-gym's SB3 / RL Zoo tools on Gymnasium 1.4), with etc-gym installed beside it from this checkout.
#
#   bash tools/check_rllib.sh [venv folder, default .rllib-venv]
#
# Checks: pip's resolver keeps RLlib's Gymnasium pin and accepts etc-gym beside it (pip check);
# Gymnasium's environment checker passes on every event-level id under that Gymnasium; RLlib's PPO
# trains one iteration on etc_gym:etc_gym/CenterManifoldExample1-Events-v0 (tools/rllib_events.py).
# Measured on the shared 2-core machine: the install a few minutes (torch's CPU wheel, ray), the checks
# about a minute.  Needs only the package registry (no other network).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="${1:-$root/.rllib-venv}"
python3 -m venv "$venv"
. "$venv/bin/activate"
python -m pip install --quiet --upgrade pip
pip install --quiet torch==2.13.0
pip install --quiet "ray[rllib]==2.61.0"
pip install --quiet -e "$root"
pip check
export OMP_NUM_THREADS=1
python - <<'PY'
import warnings

import gymnasium as gym
from gymnasium.utils.env_checker import check_env

import etc_gym
from etc_gym.envs.registration import BUILTIN_IDS

assert gym.__version__ == "1.2.2", f"RLlib 2.61 pins gymnasium 1.2.2, found {gym.__version__}"
for env_id in BUILTIN_IDS["events"]:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make(env_id, horizon=2.0).unwrapped)
print(f"etc-gym {etc_gym.__version__} on gymnasium {gym.__version__}: check_env passes on {len(BUILTIN_IDS['events'])} event-level ids")
PY
python "$root/tools/rllib_events.py" --iterations 1
