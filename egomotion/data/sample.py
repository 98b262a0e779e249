"""The KITTI sample that ships in the package: what ``egomotion demo`` and the service's warm-up run on."""
from __future__ import annotations

from pathlib import Path

SAMPLE_SEQUENCE = "06"


def sample_root() -> Path:
    """The bundled KITTI odometry root (sequence 06, frames 0-50)."""
    return Path(__file__).resolve().parent.parent / "sample" / "kitti"
