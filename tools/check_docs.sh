#!/usr/bin/env bash
# Build the documentation site with warnings as errors into docs/_build/html, then open it in
# headless Chromium (tests/test_docs_site.py) and keep its screenshots in docs/_build/screenshots.
# Needs the docs extra (pip install -e ".[docs]") and Debian's chromium and chromium-driver.
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
start=$(date +%s)
python -m sphinx -W --keep-going -b html docs docs/_build/html 2>&1 | tail -n 1
built=$(date +%s)
ETC_GYM_DOCS_SCREENSHOTS=docs/_build/screenshots python -m pytest -q -s -p no:cacheprovider tests/test_docs_site.py
echo "docs build $((built - start)) s, browser check $(($(date +%s) - built)) s"
