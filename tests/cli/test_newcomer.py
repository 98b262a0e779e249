"""What a newcomer trips on: the test script and the venv, a wrong data root or sequence,
and ``--quiet``."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from egomotion.cli import main

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "egomotion" / "sample" / "kitti"


def test_test_script_uses_the_active_virtual_environment(tmp_path: Path) -> None:
    """With $VIRTUAL_ENV set, scripts/test.sh installs into and runs that environment's python: no ./.venv."""
    bin_dir = tmp_path / "venv" / "bin"
    bin_dir.mkdir(parents=True)
    log = tmp_path / "calls.txt"
    (bin_dir / "python").write_text(f'#!/bin/sh\necho "$@" >> {log}\n')
    (bin_dir / "python").chmod(0o755)
    had_venv = (REPO / ".venv").exists()
    env = {**os.environ, "VIRTUAL_ENV": str(tmp_path / "venv"), "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    proc = subprocess.run(["bash", str(REPO / "scripts" / "test.sh"), "-k", "nothing"], env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert log.read_text().splitlines() == ["-m pip install -q -e .[dev]", "-m pytest -q -k nothing"]
    assert (REPO / ".venv").exists() == had_venv


def _run_fails(capsys, data: Path, sequence: str, out: Path) -> str:
    assert main(["run", "--data", str(data), "--sequence", sequence, "--out", str(out)]) == 2
    return capsys.readouterr().err


def test_a_wrong_data_root_and_a_missing_sequence_say_which(capsys, tmp_path: Path) -> None:
    err = _run_fails(capsys, tmp_path / "nowhere", "06", tmp_path / "out")
    assert "data root not found" in err and "nowhere" in err
    err = _run_fails(capsys, SAMPLE / "sequences", "06", tmp_path / "out")  # one level too deep
    assert "not a KITTI odometry root" in err and "no sequences/ folder" in err
    err = _run_fails(capsys, SAMPLE, "07", tmp_path / "out")
    assert "sequence '07' not found" in err and "(it has 06)" in err


def test_quiet_run_prints_no_file_list(capsys, tmp_path: Path) -> None:
    assert main(["run", "--data", str(SAMPLE), "--sequence", "06", "--max-frames", "3", "--size", "224x64",
                 "--hypotheses", "30", "--out", str(tmp_path / "out"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "wrote" not in err and (tmp_path / "out" / "poses.txt").is_file()
