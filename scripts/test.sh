#!/usr/bin/env bash
# Install everything the test suite needs (Debian packages for headless rendering, the package with its dev
# extra: the test dependencies, ruff, mypy), lint, and run the whole suite (arguments go to pytest: e.g.
# `bash scripts/test.sh -m "not slow"` is the fast lane). Used by the README and by .ci/run; see docs/development.md.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/system-packages.sh
python3 -m pip install -q --disable-pip-version-check -e '.[dev]'
python3 -m ruff check mapcal envs tests scripts
export MUJOCO_GL="${MUJOCO_GL:-egl}"
# the segmenter's numba kernels compiled once into their cache, not by every process the suite starts
python3 scripts/warm_kernels.py
# two workers (the machines have 2 cores), each taking whole test files (--dist loadfile): a file's loopback
# addresses and module fixtures stay in one process; the slowest files first (tests/conftest.py SLOWEST_FIRST)
exec python3 -m pytest -n 2 --dist loadfile --no-loadscope-reorder "$@"
