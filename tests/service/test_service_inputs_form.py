"""The dashboard's new-job form on a ROS 2 bag, in a real headless Chromium (Playwright): the bag under the data
root is offered, and the form submits it without a sequence as a job that runs."""
from __future__ import annotations

import os
import re
import shutil

import pytest

from inputs_support import make_clip, write_bag
from service_harness import USER_KEY, ServiceProcess, open_signed_in_page, wait_job

CHROMIUM = os.environ.get("EGOMOTION_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
if CHROMIUM is None:
    pytest.skip("no Chromium here (Debian: apt-get install chromium; .ci/run installs it)", allow_module_level=True)
TIMEOUT_MS = 60_000


def test_the_form_submits_a_bag_without_a_sequence(tmp_path, sample_root):
    root = tmp_path / "data"
    write_bag(make_clip(sample_root, tmp_path / "clip", 4), root / "drive", "sqlite3")
    with ServiceProcess(tmp_path / "state", env={"EGOMOTION_DATA_ROOT": str(root)}) as server, \
            sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        try:
            _, page = open_signed_in_page(browser, server.url, USER_KEY, TIMEOUT_MS)
            page.goto(f"{server.url}/ui/jobs/new")
            assert page.is_checked("#source-path")  # something on the server can run: offered first
            assert page.input_value("#server-sequence") == "drive|"
            assert page.locator("#server-sequence option:checked").inner_text().strip() == "drive (ROS bag)"
            page.fill("#size", "448x128")
            page.fill("#max_frames", "3")
            page.click("[data-submit]")
            page.wait_for_url(re.compile(rf"{re.escape(server.url)}/ui/jobs/[0-9a-f]{{32}}$"))
            job_id = page.url.rsplit("/", 1)[-1]
        finally:
            browser.close()
        with server.client(USER_KEY) as api:
            job = wait_job(api, job_id)
    assert job["state"] == "succeeded" and job["input"] == "bag" and job["sequence"] == "drive", job
    assert job["frames_total"] == 2 and job["options"]["size"] == "448x128"
