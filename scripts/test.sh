#!/usr/bin/env bash
# The README's test command: install everything and run the whole suite. In an active virtual environment
# ($VIRTUAL_ENV) it installs into that one; otherwise it makes (once) and uses ./.venv.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${VIRTUAL_ENV:-}" ]; then
    [ -x .venv/bin/python ] || python3 -m venv .venv
    . .venv/bin/activate
fi
python -m pip install -q -e ".[dev]"
python -m pytest -q "$@"
