"""``scripts/venv.sh``, the one environment of the README's two commands and of ``scripts/test.sh``: the active
virtual environment, or ``./.venv`` made once; ``--dev`` and ``--upgrade`` (CI's newest releases). The interpreters
here are stand-ins that log their calls: a real install would download torch."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# A python that logs its arguments; as ``python3 -m venv --clear .venv`` it makes a ./.venv of the same kind.
FAKE_PYTHON = """#!/bin/sh
echo "$0 $@" >> "$LOG"
if [ "$1 $2" = "-m venv" ]; then
    mkdir -p .venv/bin
    cp "$0" .venv/bin/python
    printf 'VIRTUAL_ENV="$PWD/.venv"; export VIRTUAL_ENV; PATH="$VIRTUAL_ENV/bin:$PATH"; export PATH\\n' \\
        > .venv/bin/activate
fi
"""


def _checkout(tmp_path: Path) -> Path:
    """A checkout with the real scripts/ (venv.sh is all the scripts need of it)."""
    checkout = tmp_path / "checkout"
    shutil.copytree(REPO / "scripts", checkout / "scripts")
    return checkout


def _fake(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(FAKE_PYTHON)
    path.chmod(0o755)
    return path


def _run(checkout: Path, tmp_path: Path, script: str, *args: str, env: dict[str, str]) -> list[str]:
    proc = subprocess.run(["bash", str(checkout / "scripts" / script), *args], env=env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    log = tmp_path / "calls.txt"
    calls = log.read_text().splitlines() if log.exists() else []
    log.unlink(missing_ok=True)
    return calls


def test_without_an_active_environment_both_commands_share_one_dot_venv_made_once(tmp_path):
    checkout = _checkout(tmp_path)
    system = _fake(tmp_path / "system" / "python3")
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    env.update(LOG=str(tmp_path / "calls.txt"), PATH=f"{system.parent}{os.pathsep}/usr/bin{os.pathsep}/bin")
    venv_python = checkout / ".venv" / "bin" / "python"

    first = _run(checkout, tmp_path, "venv.sh", "python", "-m", "egomotion", "demo", env=env)  # the Quick start's
    assert first == [f"{system} -m venv --clear .venv", f"{venv_python} -m pip install -q -e .",
                     f"{venv_python} -m egomotion demo"]
    tests = _run(checkout, tmp_path, "test.sh", "-x", env=env)  # the suite: the same ./.venv, not a second one
    assert tests == [".venv/bin/python -m pip --version", f"{venv_python} -m pip install -q -e .[dev]",
                     f"{venv_python} -m pytest -q -x"]


def test_an_active_environment_is_used_and_upgrade_asks_for_the_newest_releases(tmp_path):
    checkout = _checkout(tmp_path)
    active = _fake(tmp_path / "active" / "bin" / "python")
    env = {**os.environ, "VIRTUAL_ENV": str(active.parent.parent), "LOG": str(tmp_path / "calls.txt"),
           "PATH": f"{active.parent}{os.pathsep}{os.environ['PATH']}"}
    calls = _run(checkout, tmp_path, "venv.sh", "--dev", "--upgrade", "python", "-m", "pip", "list", env=env)
    assert calls == [f"{active} -m pip install -q --upgrade --upgrade-strategy eager -e .[dev]",
                     f"{active} -m pip list"]
    assert not (checkout / ".venv").exists()
