"""The dashboard's new-job form asks for adaptation jobs, in a real headless Chromium (Playwright): an adapt-estimate
job with the classical front end is refused beside the front end, with the learned one it adapts the model,
estimates with it, and its page says what the adaptation did; an adapt job puts its model into the models folder
under the name given (a name taken is refused beside the field)."""
from __future__ import annotations

import os
import re
import shutil
from contextlib import contextmanager

import pytest

from inputs_support import make_clip
from service_harness import USER_KEY, ServiceProcess, open_signed_in_page, wait_job

CHROMIUM = os.environ.get("EGOMOTION_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
if CHROMIUM is None:
    pytest.skip("no Chromium here (Debian: apt-get install chromium; .ci/run installs it)", allow_module_level=True)
TIMEOUT_MS = 120_000


@contextmanager
def _new_job_form(server, playwright):
    """A signed-in Chromium page on the new-job form (the browser closed afterwards)."""
    browser = playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
    try:
        _, page = open_signed_in_page(browser, server.url, USER_KEY, TIMEOUT_MS)
        page.goto(f"{server.url}/ui/jobs/new")
        yield page
    finally:
        browser.close()


def _submit_and_wait(page, server) -> tuple[dict, str]:
    """Submit the form, follow it to the job's page, wait for the job to end; the job and the page's adaptation line."""
    page.click("[data-submit]")
    page.wait_for_url(re.compile(rf"{re.escape(server.url)}/ui/jobs/[0-9a-f]{{32}}$"))
    with server.client(USER_KEY) as api:
        job = wait_job(api, page.url.rsplit("/", 1)[-1], timeout=300)
    page.reload()
    return job, page.inner_text('[data-field="adaptation"]')


@pytest.mark.slow  # the pseudo-labels and two photometric evaluations of the shipped model before the run
def test_the_form_submits_an_adapt_estimate_job_and_the_job_page_shows_the_adaptation(tmp_path, sample_root):
    make_clip(sample_root, tmp_path / "data" / "clip", 4)
    with ServiceProcess(tmp_path / "state", env={"EGOMOTION_DATA_ROOT": str(tmp_path / "data")}) as server, \
            sync_api.sync_playwright() as playwright:
        with _new_job_form(server, playwright) as page:
            page.select_option("#task", "adapt-estimate")
            page.fill("#adapt_minutes", "0.02")
            page.fill("#max_frames", "3")
            page.click("[data-submit]")  # still the classical front end: refused, and said where
            page.wait_for_selector("#frontend-error:not([hidden])")
            assert "options.frontend must be learned" in page.inner_text("#frontend-error")
            page.select_option("#frontend", "learned")
            job, shown = _submit_and_wait(page, server)
            page.screenshot(path=str(tmp_path / "adapted-job.png"), full_page=True)
    assert job["state"] == "succeeded" and job["options"]["task"] == "adapt-estimate", job
    adaptation = job["results"]["adaptation"]
    assert adaptation["model_id"] != adaptation["initial_model_id"] and adaptation["steps"] >= 1
    assert adaptation["model_id"] in shown and "then estimated with it" in shown
    assert job["frames_total"] == 2


@pytest.mark.slow  # a real (short) training of a small model
def test_the_form_submits_an_adapt_job_whose_model_goes_into_the_models_folder(tmp_path, sample_root):
    import torch

    from egomotion.models import NetworkConfig, Networks, save_checkpoint

    make_clip(sample_root, tmp_path / "data" / "clip", 4)
    models = tmp_path / "models"
    models.mkdir()
    torch.manual_seed(0)
    save_checkpoint(models / "tiny.ckpt", Networks.build(NetworkConfig(image_channels=1, input_size=(112, 32),
                                                                       disparity_input="stereo")))
    env = {"EGOMOTION_DATA_ROOT": str(tmp_path / "data"), "EGOMOTION_MODELS_DIR": str(models)}
    with ServiceProcess(tmp_path / "state", env=env) as server, sync_api.sync_playwright() as playwright:
        with _new_job_form(server, playwright) as page:
            page.select_option("#task", "adapt")
            page.fill("#adapt_minutes", "0.02")
            page.fill("#checkpoint", "tiny.ckpt")
            page.fill("#model_name", "tiny.ckpt")  # taken: refused, and said beside the name
            page.click("[data-submit]")
            page.wait_for_selector("#model_name-error:not([hidden])")
            refused = page.inner_text("#model_name-error")
            page.fill("#model_name", "ours-clip.ckpt")
            job, shown = _submit_and_wait(page, server)
    assert "tiny.ckpt" in refused
    assert job["state"] == "succeeded" and job["options"]["task"] == "adapt", job
    assert job["options"]["model_name"] == "ours-clip.ckpt" and (models / "ours-clip.ckpt").is_file()
    assert job["results"]["adaptation"]["model_id"] in shown and "then estimated" not in shown
