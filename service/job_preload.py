"""What is done ahead of a job so that the job does not pay for it (``service.job_process``).

Two steps. :func:`preload` runs once, in the forkserver every job process is forked from: whatever it imports and
initialises is there, already done, in every job. Only single-threaded work belongs there: the forkserver must
stay a clean parent to fork from (no OpenCV or torch thread pools, which a forked child would inherit broken).
:func:`warm_process` runs in each standby job process, before its job arrives: what only a process of its own can
warm (its thread pools, its allocator's free memory, the front end's first calls).
"""
from __future__ import annotations

import importlib
import logging
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from egomotion.settings.service import ServiceSettings

log = logging.getLogger(__name__)
WARM_FRAMES = 3  # frames of the bundled sample a standby estimates: its first pair pays the cold start

# Every module a classical path job imports, found by listing ``sys.modules`` in a job process before and after
# a job (the front ends, the data reader's header check, the plots, the RANSAC generator, the thread limits).
MODULES = (
    "service.runner", "service.executor", "service.frames", "service.models", "egomotion.protocol.jobs",
    "egomotion.logs", "egomotion.pipeline", "egomotion.odometry", "egomotion.estimator_options",
    "egomotion.estimator", "egomotion.frontends", "egomotion.frontends.classical", "egomotion.data.kitti",
    "egomotion.protocol.codecs", "egomotion.evaluation.odometry", "egomotion.evaluation.plots",
    "numpy.random", "threadpoolctl", "PIL.Image",
)


def preload() -> None:
    """Import :data:`MODULES` and register PIL's format plugins (a job's first PNG write would otherwise do it).
    The trajectory plot is OpenCV drawing: it has no first-use set-up to do here."""
    for name in MODULES:
        importlib.import_module(name)
    from PIL import Image

    Image.init()


def warm_process(settings: "ServiceSettings") -> None:
    """Estimate a few frames of the bundled sample with the Estimator of a job with default options, as a job's
    first frames would (in a standby job process, before it has a job). Best effort: a failure only leaves the
    process cold."""
    try:
        from egomotion.data.kitti import open_kitti_sequence
        from egomotion.data.sample import SAMPLE_SEQUENCE, sample_root
        from egomotion.odometry import estimate_sequence

        from egomotion.protocol.jobs import JobOptions
        from .runner import build_estimator

        sequence = open_kitti_sequence(sample_root(), SAMPLE_SEQUENCE, ground_truth=False).truncated(WARM_FRAMES)
        estimate_sequence(sequence, build_estimator(JobOptions(), settings), keep_maps=lambda _position: True)
    except Exception:  # noqa: BLE001 - the job itself reports any real problem
        log.debug("job process warm-up failed", exc_info=True)


preload()  # the forkserver preloads modules by importing them: importing this module is the warm-up
