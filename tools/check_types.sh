#!/usr/bin/env bash
# Structure rules (tools/check_structure.py: no import cycle, no private name imported across modules,
# every import from the defining module), layer contract (import-linter) and type check (mypy) on a
# staged install of etc-gym.
#
# The repository keeps agents/ and baselines/ at the top level while the wheel installs them as
# etc_gym.agents and etc_gym.baselines; import-linter and mypy read packages from the file system, so they run
# on the package tree exactly as the wheel lays it out (pip install --target into a temp folder).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
echo "== check_structure (no cycles, no private or re-exported imports)"
python "$root/tools/check_structure.py"
stage="$(mktemp -d)"
trap 'rm -rf "$stage"' EXIT
rm -rf "$root/build"  # setuptools keeps files of earlier builds there (removed modules included)
pip install --quiet --no-deps --no-build-isolation --target "$stage" "$root" 2>/dev/null
cd "$stage"
echo "== lint-imports (layers import only downward)"
PYTHONPATH="$stage" lint-imports --no-cache "$root/pyproject.toml"
echo "== mypy"
mypy --config-file "$root/pyproject.toml" --cache-dir "$stage/.mypy_cache" -p etc_gym
