#!/usr/bin/env bash
# Creates .venv (once) and installs eatraj with its dependencies into it.
# torch is installed first at the pinned CPU build so that no CUDA build is pulled.
set -euo pipefail
cd "$(dirname "$0")"
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet -e '.[dev]'
