"""Fixtures of the input-layer tests that read the same clip in several layouts."""
from __future__ import annotations

import pytest

from inputs_support import clip_and_run


@pytest.fixture(scope="module")
def clip_run(sample_root, tmp_path_factory):
    """The bundled sample as a small KITTI clip and the folder of its ``egomotion run`` (one per test module)."""
    return clip_and_run(sample_root, tmp_path_factory)


@pytest.fixture(scope="module")
def clip(clip_run):
    return clip_run[0]
