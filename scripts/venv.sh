#!/usr/bin/env bash
# The project's one environment, shared by the README's commands: the active virtual environment ($VIRTUAL_ENV) if
# there is one, otherwise ./.venv (made once, then reused). Installs the project into it, then runs COMMAND there.
#   bash scripts/venv.sh [--dev] [--upgrade] [COMMAND ...]
#     --dev      also the test tools (the dev extra), as scripts/test.sh does
#     --upgrade  the newest releases the bounds in pyproject.toml allow, dependencies' dependencies too (CI)
# PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu picks torch's CPU wheel where PyPI's would be CUDA's.
set -euo pipefail
cd "$(dirname "$0")/.."
extras=""
upgrade=()
while [ $# -gt 0 ]; do
    case "$1" in
        --dev) extras="[dev]"; shift ;;
        --upgrade) upgrade=(--upgrade --upgrade-strategy eager); shift ;;
        --) shift; break ;;
        *) break ;;
    esac
done
if [ -z "${VIRTUAL_ENV:-}" ]; then
    if ! .venv/bin/python -m pip --version >/dev/null 2>&1; then  # none yet, or a half-made one
        python3 -m venv --clear .venv || {
            echo "scripts/venv.sh: python3 -m venv failed: install your system's venv module (Debian: apt-get install" \
                 "python3-venv), or activate a virtual environment and run this again" >&2
            exit 1
        }
    fi
    . .venv/bin/activate
fi
python -m pip install -q ${upgrade[@]+"${upgrade[@]}"} -e ".${extras}"
[ $# -eq 0 ] || exec "$@"
