#!/usr/bin/env bash
# The README's test command: the test tools added to the project's one environment (scripts/venv.sh: the active
# virtual environment, or ./.venv), then the whole suite there; arguments go to pytest.
set -euo pipefail
exec bash "$(dirname "$0")/venv.sh" --dev python -m pytest -q "$@"
