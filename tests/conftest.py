"""Shared test fixtures: where the real data lives, and what happens without it.

Tests that take the ``shared_data`` fixture (directly or through another fixture) need the shared data set
(``../shared/data`` beside the clone, or ``$EGOMOTION_SHARED_DATA``). Without it they are skipped with one reason,
printed once at the end of the run; in CI (``$CI`` set) a missing data set fails them instead, so that CI never
passes by skipping.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("EGOMOTION_SHARED_DATA", REPO.parent / "shared" / "data"))
SAMPLE_ROOT = REPO / "egomotion" / "sample" / "kitti"
SHARED_DATA_MISSING = (
    f"the shared data set is not at {SHARED_DATA}: to run these tests too, set "
    "EGOMOTION_SHARED_DATA=/path/to/shared/data (or put shared/data beside the clone) and run bash scripts/test.sh")


def in_ci() -> bool:
    """Whether this run is CI's (``$CI`` set to anything but empty, 0 or false), where nothing may skip for data."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def shared_data_skipped() -> bool:
    """Whether the tests that need the shared data set are skipped: it is missing and this is not CI."""
    return not SHARED_DATA.is_dir() and not in_ci()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip, before any fixture runs, every test whose fixtures include ``shared_data`` when the data is missing."""
    if not shared_data_skipped():
        return
    skip = pytest.mark.skip(reason=SHARED_DATA_MISSING)
    for item in items:
        if "shared_data" in getattr(item, "fixturenames", ()):
            item.add_marker(skip)


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    """One line saying how many tests the missing shared data skipped, and how to run them."""
    if not shared_data_skipped():
        return
    skipped = [r for r in terminalreporter.stats.get("skipped", []) if SHARED_DATA_MISSING in str(r.longrepr)]
    if skipped:
        terminalreporter.write_line(f"{len(skipped)} tests skipped: {SHARED_DATA_MISSING}", yellow=True)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (KITTI extracts, references, Middlebury); CI has it beside the clone."""
    if not SHARED_DATA.is_dir():  # reached only in CI: elsewhere these tests were skipped at collection
        pytest.fail(f"shared data not found at {SHARED_DATA} (CI is set, so its tests fail rather than skip): "
                    "put shared/data beside the clone or set EGOMOTION_SHARED_DATA")
    return SHARED_DATA


@pytest.fixture(scope="session")
def sample_root() -> Path:
    """The bundled KITTI sample (sequence 06, frames 0-50)."""
    return SAMPLE_ROOT


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module: on a shared, oversubscribed CPU two threads wait on each other
    (measured 10x slower here); restores the previous count afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
