#!/bin/sh
# Re-resolves requirements.lock from pyproject.toml (every dependency, the test and GigE extras, the build
# backend), with the hashes of every file, for every platform and Python >= 3.11. Run it after changing a
# dependency range in pyproject.toml, then run the suite and commit both files together.
# Usage: sh scripts/lock.sh [--upgrade]     (--upgrade takes the newest releases the ranges allow)
set -eu
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
tools=$(mktemp -d)
trap 'rm -rf "$tools"' EXIT
"$PY" -m venv "$tools/venv"
# uv resolves for every platform and Python at once (a universal lock), which pip-compile cannot
"$tools/venv/bin/python" -m pip install --quiet 'uv==0.13.15'
"$tools/venv/bin/uv" pip compile pyproject.toml scripts/build-requirements.in \
    --extra test --extra gige --generate-hashes --universal --python-version 3.11 \
    --no-header --annotation-style line ${1:+"$1"} -o requirements.lock
echo "lock: requirements.lock written; run the suite (sh scripts/setup.sh && .venv/bin/python -m pytest -q -n 2 --dist loadfile)"
