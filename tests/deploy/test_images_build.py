"""scripts/build-images.sh for real: the CPU image built with buildah on a local Debian base, `egomotion demo`
and the image's HEALTHCHECK run inside it, nothing left behind.

It takes tens of minutes on a 2-core machine (docs/deployment.md, "Building and running the images"), so it runs
only where asked: EGOMOTION_BUILD_IMAGES=1, as root, with podman, buildah and mmdebstrap installed; elsewhere it is
skipped with the reason. The option check at the end needs none of that.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "build-images.sh"
TAG = "localhost/egomotion:cpu-build-test"
TOOLS = ("podman", "buildah", "mmdebstrap")
BUILD_LIMIT_S = 6000  # the script's own step limits add up to 100 min
TORCH_PIN = next(d.split("==", 1)[1] for d in tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
    "dependencies"] if d.startswith("torch=="))


def build_skip_reason() -> str | None:
    """Why the real build cannot run here, or None."""
    if os.environ.get("EGOMOTION_BUILD_IMAGES") != "1":
        return "set EGOMOTION_BUILD_IMAGES=1 to build and run the CPU image (tens of minutes: docs/deployment.md)"
    missing = [tool for tool in TOOLS if shutil.which(tool) is None]
    if missing:
        return f"{', '.join(missing)} not installed (Debian: apt-get install podman buildah mmdebstrap)"
    if os.geteuid() != 0:
        return "needs root (mmdebstrap's root mode, buildah's rootful storage)"
    return None


needs_build = pytest.mark.skipif(build_skip_reason() is not None, reason=build_skip_reason() or "")


def script_env(**extra: str) -> dict[str, str]:
    return {**{k: v for k, v in os.environ.items() if k != "CONTAINERS_CONF"}, **extra}


def buildah(*args: str) -> subprocess.CompletedProcess:
    conf = Path("/var/tmp/egomotion-images/containers.conf")
    env = {**os.environ, **({"CONTAINERS_CONF": str(conf)} if conf.is_file() else {})}
    return subprocess.run(["buildah", *args], capture_output=True, text=True, timeout=120, env=env)


def check_containers() -> list[str]:
    """The script's working containers still present (named egomotion-check-PID-STEP)."""
    listing = buildah("containers", "--format", "{{.ContainerName}}")
    assert listing.returncode == 0, listing.stderr
    return [name for name in listing.stdout.split() if name.startswith("egomotion-check-")]


@pytest.mark.slow
@needs_build
@pytest.mark.timeout(BUILD_LIMIT_S + 120)
def test_script_builds_the_cpu_image_and_runs_demo_and_healthcheck_in_it():
    before = check_containers()
    proc = subprocess.run(["bash", str(SCRIPT), "--tag", TAG, "--remove-image"], capture_output=True, text=True,
                          timeout=BUILD_LIMIT_S, env=script_env())
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output[-6000:]
    # torch in the image is the pinned CPU build; the demo ran the bundled sample and wrote its files
    assert re.search(rf"python 3\.11\.\d+ torch {re.escape(TORCH_PIN)}\+cpu cuda None\n", output), output[-6000:]
    assert "user 10001:10001" in output, "the checks ran as the image's non-root user"
    assert "KITTI odometry 06" in output and "metrics.json: t_rel_percent" in output
    # the HEALTHCHECK failed with nothing serving, then passed against the default command; the worker check too
    assert "with nothing serving, egomotion-healthcheck http says: unhealthy: " in output, output[-3000:]
    assert "with egomotion serve running, egomotion-healthcheck http says: healthy (try " in output, output[-3000:]
    assert "egomotion-healthcheck worker (its embedded worker) says: healthy\n" in output, output[-3000:]
    assert "build-images: OK in" in output
    assert check_containers() == before, "the script's working containers are gone"
    assert buildah("inspect", "--type", "image", TAG).returncode != 0, "--remove-image removed the image"


@pytest.mark.slow
@needs_build
@pytest.mark.timeout(1800)
def test_script_fails_clearly_on_a_bad_torch_wheel_folder(tmp_path):
    """A wheel folder without the CPU torch wheel stops the script before building, saying so."""
    proc = subprocess.run(["bash", str(SCRIPT), "--tag", TAG], capture_output=True, text=True, timeout=1500,
                          env=script_env(EGOMOTION_TORCH_WHEELS=str(tmp_path)))
    assert proc.returncode == 1
    assert f"FAILED: EGOMOTION_TORCH_WHEELS={tmp_path} holds no torch-{TORCH_PIN}+cpu" in proc.stderr, proc.stderr
    assert "== build" not in proc.stdout


def test_script_rejects_an_unknown_option():
    proc = subprocess.run(["bash", str(SCRIPT), "--keep"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    assert "unknown option --keep" in proc.stderr and "--remove-image" in proc.stderr
