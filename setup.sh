#!/usr/bin/env bash
# Creates .venv (once) and installs eatraj with the locked, hash-checked versions of its
# dependencies (requirements.lock; regenerate it with `.venv/bin/python tools/lock.py`).
# The lock pins torch to the 2.13.0 CPU build, so no CUDA build is pulled.
set -euo pipefail
cd "$(dirname "$0")"
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --require-hashes --no-deps -r requirements.lock
.venv/bin/python -m pip install --quiet --no-deps --no-build-isolation -e .
# The RICCATI subproblem solver ahead of time (about 40 s); without it plans compile it at first use.
.venv/bin/python -m planner.riccati_build > /dev/null || true
if ! .venv/bin/python -m pip check > /dev/null; then
  .venv/bin/python -m pip check >&2 || true
  echo "setup.sh: requirements.lock does not satisfy pyproject.toml; run .venv/bin/python tools/lock.py" >&2
  exit 1
fi
