"""The dashboard end to end in a real headless Chromium (Debian's ``chromium``, driven by Playwright for Python).

One browser session does what a user does: a wrong key is refused, signing in, submitting the bundled sample
through the form, watching its progress reach the end on the jobs list without a reload, the job page (t_rel
equal to ``metrics.json``, a drawn trajectory, the frame viewer moved by keyboard to a frame with another
overlay), cancelling and deleting a job after confirming, a CSRF attempt refused, signing out. With
``EGOMOTION_SCREENSHOTS=DIR`` it also saves the screenshots of ``docs/images`` there.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import time
from pathlib import Path

import pytest

from service_harness import FAST, USER_KEY, ServiceProcess, open_signed_in_page, sample_entries, wait_job, zip_bytes

CHROMIUM = os.environ.get("EGOMOTION_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
if CHROMIUM is None:
    pytest.skip("no Chromium here (Debian: apt-get install chromium; .ci/run installs it)", allow_module_level=True)

SCREENSHOTS = os.environ.get("EGOMOTION_SCREENSHOTS")
DESKTOP, PHONE = {"width": 1280, "height": 800}, {"width": 390, "height": 844}
TIMEOUT_MS = 60_000
SLOW = {"size": "native", "hypotheses": 10000}  # the most allowed, at native: still running when the test cancels it


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ServiceProcess(tmp_path_factory.mktemp("dashboard-browser")) as service:
        yield service


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as playwright:
        try:
            chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        except Exception as exc:  # a broken install: say so rather than fail every test
            pytest.skip(f"Chromium at {CHROMIUM} does not start: {exc}")
        yield chromium
        chromium.close()


def _shot(page, name: str) -> None:
    if SCREENSHOTS:
        Path(SCREENSHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SCREENSHOTS) / name), full_page=False)


def _until(page, script: str, timeout_s: float = TIMEOUT_MS / 1000) -> None:
    """Poll ``script`` (a JavaScript function) until it returns something truthy. Not Playwright's own
    wait-for-function: its in-page polling evaluates strings, which the dashboard's Content-Security-Policy
    (rightly) forbids."""
    deadline = time.monotonic() + timeout_s
    while not page.evaluate(script):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {script}")
        time.sleep(0.1)


def _metrics(server, job_id: str) -> dict:
    with server.client(USER_KEY) as api:
        return api.get(f"/v1/jobs/{job_id}/metrics").json()


def _image_digest(page, selector: str) -> str:
    """SHA-256 of the bytes behind an ``<img>`` as the page fetched them (with its cookie)."""
    data = page.evaluate("""async (sel) => {
        const response = await fetch(document.querySelector(sel).src, {credentials: "same-origin"});
        return Array.from(new Uint8Array(await response.arrayBuffer()));
    }""", selector)
    return hashlib.sha256(bytes(data)).hexdigest()


def test_dashboard_end_to_end(server, browser) -> None:
    context = browser.new_context(viewport=DESKTOP)
    context.set_default_timeout(TIMEOUT_MS)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.on("response", lambda r: errors.append(f"{r.status} {r.request.method} {r.url}") if r.status >= 500 else None)
    expected = re.compile(r"status of (401|403|415|422) ")  # the refusals this test provokes on purpose
    page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" and not expected.search(msg.text)
            else None)

    # nothing without signing in; a wrong key is refused with a message
    page.goto(f"{server.url}/ui/jobs")
    assert page.url.startswith(f"{server.url}/ui/login")
    page.fill('input[name="api_key"]', "not-a-key")
    page.click('button[type="submit"]')
    assert "Unknown API key" in page.locator('[role="alert"]').inner_text()
    assert not [c for c in context.cookies() if c["name"] == "egomotion_session"]
    page.fill('input[name="api_key"]', USER_KEY)
    page.click('button[type="submit"]')
    page.wait_for_url(f"{server.url}/ui/jobs")
    session = next(c for c in context.cookies() if c["name"] == "egomotion_session")
    assert session["httpOnly"] and session["sameSite"] == "Strict" and session["expires"] > 0
    assert page.evaluate("document.cookie") == ""  # HttpOnly: scripts cannot read it

    # a wrong option is answered by the API's validation, next to its field
    page.goto(f"{server.url}/ui/jobs/new")
    page.check("#source-path")
    page.select_option("#server-sequence", "kitti|06")
    page.fill("#size", "huge")
    page.click("[data-submit]")
    size_error = page.locator('[data-error-for="options.size"]')
    size_error.wait_for(state="visible")
    assert size_error.inner_text() == 'size: WIDTHxHEIGHT like 448x128, or native (not "huge")'  # no pattern
    assert page.get_attribute("#size", "aria-invalid") == "true"
    assert page.locator("[data-status]").inner_text() == "Not submitted: correct the field marked above."

    # a slow job runs first (one job at a time), so the sample waits in the queue: its whole progress is seen
    with server.client(USER_KEY) as api:
        blocker = api.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": SLOW}).json()
        wait_job(api, blocker["id"], timeout=60, states=("running",))

    # submit the bundled sample through the form
    page.fill("#size", FAST["size"])
    page.click("[data-submit]")
    page.wait_for_url(re.compile(r".*/ui/jobs/[0-9a-f]{32}$"))
    job_id = page.url.rsplit("/", 1)[1]
    assert job_id != blocker["id"]

    # its job page, opened while it is queued, fills in as it goes (checked at the end, never reloaded)
    job_tab = context.new_page()
    job_tab.goto(f"{server.url}/ui/jobs/{job_id}")
    assert job_tab.locator('[data-metric="t_rel"]').inner_text() == "—"

    # the jobs list, opened while the sample is queued, follows it to the end without a reload
    page.goto(f"{server.url}/ui/jobs")
    row = page.locator(f'tr[data-job-id="{job_id}"]')
    assert row.locator('[data-field="state"]').inner_text() == "queued"
    page.evaluate("""(id) => {
        window.__not_reloaded = true;
        window.__seen = [];
        const row = document.querySelector(`tr[data-job-id="${id}"]`);
        new MutationObserver(() => window.__seen.push(row.querySelector('[data-field="frames"]').textContent))
            .observe(row, {subtree: true, childList: true, characterData: true});
    }""", job_id)

    # meanwhile, in a second tab: cancel the slow job (after saying no once), then delete it
    tab = context.new_page()
    tab.goto(f"{server.url}/ui/jobs/{blocker['id']}")
    cancel = tab.locator('[data-action="cancel"]')
    tab.once("dialog", lambda dialog: dialog.dismiss())
    cancel.click()
    with server.client(USER_KEY) as api:
        assert not api.get(f"/v1/jobs/{blocker['id']}").json()["cancel_requested"]
    tab.once("dialog", lambda dialog: dialog.accept())
    cancel.click()
    tab.locator('[data-field="state"]').filter(has_text="cancelled").wait_for()
    with server.client(USER_KEY) as api:
        assert wait_job(api, blocker["id"], timeout=60)["state"] == "cancelled"
    delete = tab.locator('[data-action="delete"]')
    delete.wait_for(state="visible")
    _until(tab, "() => [...document.images].every((i) => i.complete)")  # not deleting files mid-download
    tab.once("dialog", lambda dialog: dialog.accept())
    delete.click()
    tab.wait_for_url(f"{server.url}/ui/jobs")
    with server.client(USER_KEY) as api:
        assert api.get(f"/v1/jobs/{blocker['id']}").status_code == 404
    tab.close()

    row.locator('[data-field="state"]').filter(has_text="succeeded").wait_for()
    assert page.evaluate("window.__not_reloaded") is True
    progress = row.locator('[data-field="progress"]')
    total = int(progress.get_attribute("max"))
    assert total == 50 and page.evaluate("(el) => el.value", progress.element_handle()) == total
    assert row.locator('[data-field="frames"]').inner_text() == f"{total} / {total}"
    seen = page.evaluate("window.__seen")
    assert len(set(seen)) >= 3 and f"{total} / {total}" in seen, seen  # it moved, live
    _until(page, f"() => document.querySelector('tr[data-job-id=\"{job_id}\"] [data-field=\"t_rel\"]')"
                 ".textContent !== '—'")
    assert row.locator('[data-field="t_rel"]').inner_text() == f"{_metrics(server, job_id)['t_rel_percent']:.3f}"

    _until(job_tab, "() => document.querySelector('[data-plot=\"trajectory\"]').dataset.points > 0")
    assert job_tab.locator('[data-field="state"]').first.inner_text() == "succeeded"
    assert job_tab.locator('[data-metric="t_rel"]').inner_text() == f"{_metrics(server, job_id)['t_rel_percent']:.3f}"
    assert job_tab.get_attribute("[data-frame-slider]", "max") == str(total - 1)
    assert job_tab.locator('[data-action="delete"]').is_visible() and not job_tab.locator('[data-action="cancel"]').is_visible()
    job_tab.close()

    # the job page: t_rel as in metrics.json, a drawn trajectory, the frame viewer
    metrics = _metrics(server, job_id)
    page.goto(f"{server.url}/ui/jobs/{job_id}")
    shown = page.locator('[data-metric="t_rel"]').inner_text()
    assert shown == f"{metrics['t_rel_percent']:.3f}"
    assert page.locator('[data-metric="ate"]').inner_text() == f"{metrics['ate_rmse_m']:.3f}"
    trajectory = page.locator('[data-plot="trajectory"]')
    _until(page, "() => document.querySelector('[data-plot=\"trajectory\"]').dataset.points > 0")
    assert int(trajectory.get_attribute("data-points")) == total + 1
    assert int(trajectory.get_attribute("data-gt-points")) == total + 1
    drawn = page.evaluate("""() => {
        const c = document.querySelector('[data-plot="trajectory"] canvas');
        const px = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let coloured = 0;
        for (let i = 0; i < px.length; i += 4) if (px[i + 3] > 0 && !(px[i] > 240 && px[i+1] > 240 && px[i+2] > 240)) coloured++;
        return coloured;
    }""")
    assert drawn > 200  # lines, not an empty canvas
    # the axes show the path's shape: 06 drives straight on, so x is stretched, and nothing is cut off
    with server.client(USER_KEY) as api:
        path = [(float(p[3]), float(p[11])) for text in (api.get(f"/v1/jobs/{job_id}/poses").text,
                                                          api.get(f"/v1/jobs/{job_id}/ground-truth").text)
                for p in (line.split() for line in text.splitlines())]
    x_lo, x_hi = map(float, trajectory.get_attribute("data-x-range").split(","))
    xs, zs = [p[0] for p in path], [p[1] for p in path]
    assert x_lo < min(xs) and max(xs) < x_hi
    assert (max(xs) - min(xs)) / (x_hi - x_lo) > 0.05, (x_lo, x_hi)  # equal axes left it under 1 %
    assert max(zs) - min(zs) > 10 * (max(xs) - min(xs))  # the drive is straight: a stretch was needed
    assert float(trajectory.get_attribute("data-stretch")) > 1
    assert "stretched" in page.locator("[data-scale-note]").inner_text()
    box = trajectory.locator(".u-over").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.move(box["x"] + box["width"] / 2 + 1, box["y"] + box["height"] / 2)
    readout = page.locator('[data-readout="trajectory"]').inner_text()
    assert re.match(r"frame \d+: estimate x -?\d+\.\d\d, z -?\d+\.\d\d m", readout), readout  # hover says where
    assert page.locator('[data-plot="trajectory"] .hover-marker').is_visible()
    span = lambda: (lambda lo, hi: hi - lo)(*map(float, trajectory.get_attribute("data-x-range").split(",")))  # noqa: E731
    full = span()
    page.mouse.move(box["x"] + box["width"] * 0.4, box["y"] + box["height"] * 0.4)  # drag a box: zoom in
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.6, box["y"] + box["height"] * 0.6, steps=5)
    page.mouse.up()
    assert span() < full / 2
    page.click("[data-reset-zoom]")
    assert abs(span() - full) < 1e-9
    for plot in ("inlier_ratio", "speed", "yaw_rate", "timings"):
        assert int(page.get_attribute(f'[data-plot="{plot}"]', "data-points")) == total

    viewer = page.locator("[data-frame-viewer]")
    _until(page, "() => document.querySelector('[data-frame-viewer]').dataset.frame === '0'")
    _until(page, "() => { const i = document.querySelector('[data-overlay]'); return i.complete && i.naturalWidth > 0; }")
    assert page.locator("[data-frame-label]").inner_text() == f"frame 0 (1 of {total})"
    first = _image_digest(page, "[data-overlay]")
    first_depth = _image_digest(page, "[data-depth]")
    _shot(page, "dashboard_job.png")
    viewer.focus()
    for _ in range(10):
        page.keyboard.press("ArrowRight")
    assert page.input_value("[data-frame-slider]") == "10"  # the slider moves at once
    _until(page, "() => document.querySelector('[data-frame-viewer]').dataset.frame === '10'")
    assert page.locator("[data-frame-label]").inner_text() == f"frame 10 (11 of {total})"
    for slot, path in (("overlay", "/inliers/10.png"), ("depth", "/depth/10.png")):  # shown with their label
        assert page.evaluate(f"() => {{ const i = document.querySelector('[data-{slot}]'); "
                             f"return i.src.endsWith('{path}') && i.complete && i.naturalWidth > 0; }}"), slot
    assert _image_digest(page, "[data-overlay]") != first and _image_digest(page, "[data-depth]") != first_depth
    assert "inlier ratio" in page.locator("[data-frame-numbers]").inner_text()
    _until(page, "() => document.querySelector('[data-frame-loading]').hidden")
    page.keyboard.press("ArrowLeft")
    _until(page, "() => document.querySelector('[data-frame-viewer]').dataset.frame === '9'")
    viewer.scroll_into_view_if_needed()
    _shot(page, "dashboard_frame_viewer.png")
    # phone width: the pages fit (no sideways scrolling of the page; a wide table scrolls in its own box)
    page.set_viewport_size(PHONE)
    for path in (f"/ui/jobs/{job_id}", "/ui/jobs", "/ui/jobs/new"):
        page.goto(f"{server.url}{path}")
        if path.endswith(job_id):
            _until(page, "() => document.querySelector('[data-plot=\"trajectory\"]').dataset.points > 0")
        assert page.evaluate("document.documentElement.scrollWidth") <= PHONE["width"], path
        _shot(page, {"/ui/jobs": "dashboard_jobs_phone.png", "/ui/jobs/new": "dashboard_new_job_phone.png"}
              .get(path, "dashboard_job_phone.png"))
    page.set_viewport_size(DESKTOP)
    page.goto(f"{server.url}/ui/jobs")
    _shot(page, "dashboard_jobs.png")

    # a CSRF attempt: a state-changing request from the page without the token is refused
    status = page.evaluate("""async (id) => (await fetch(`/v1/jobs/${id}?purge=true`, {method: "DELETE"})).status""",
                           job_id)
    assert status == 403
    with server.client(USER_KEY) as api:
        assert api.get(f"/v1/jobs/{job_id}").status_code == 200

    # an upload through the form: a file that is no archive is refused next to the field, a real one is a job
    page.goto(f"{server.url}/ui/jobs/new")
    page.check("#source-upload")
    page.set_input_files("#archive", files=[{"name": "notes.txt", "mimeType": "text/plain", "buffer": b"not an archive"}])
    page.fill("#size", FAST["size"])
    page.click("[data-submit]")
    archive_error = page.locator('[data-error-for="archive"]')
    archive_error.wait_for(state="visible")
    assert "zip" in archive_error.inner_text() and page.get_attribute("#archive", "aria-invalid") == "true"
    page.set_input_files("#archive", files=[{"name": "06.zip", "mimeType": "application/zip",
                                             "buffer": zip_bytes(sample_entries(frames=4))}])
    page.click("[data-submit]")
    page.wait_for_url(re.compile(r".*/ui/jobs/[0-9a-f]{32}$"))
    with server.client(USER_KEY) as api:
        uploaded = api.get(f"/v1/jobs/{page.url.rsplit('/', 1)[1]}").json()
    assert uploaded["source"] == "upload" and uploaded["frames_total"] == 3 and uploaded["options"]["size"] == FAST["size"]

    # sign out: the pages and the API refuse the browser from then on
    page.click("header .signout button")
    page.wait_for_url(f"{server.url}/ui/login?signed_out=true")
    page.goto(f"{server.url}/ui/jobs/{job_id}")
    assert page.url.startswith(f"{server.url}/ui/login")
    assert page.evaluate("async (id) => (await fetch(`/v1/jobs/${id}`)).status", job_id) == 401
    context.add_cookies([session])  # the old cookie, replayed: the server has forgotten it
    page.goto(f"{server.url}/ui/jobs")
    assert page.url.startswith(f"{server.url}/ui/login")
    assert not errors, f"{errors}\n{server.log_tail()}"
    context.close()


def _signed_in(browser, server):
    return open_signed_in_page(browser, server.url, USER_KEY, TIMEOUT_MS, viewport=DESKTOP)


def test_frame_viewer_loads_one_frame_at_a_time(server, browser) -> None:
    """A burst of key presses loads the first frame and the last, not every frame between (no request is
    aborted); the labels change with the images, and a loading sign shows meanwhile."""
    with server.client(USER_KEY) as api:
        job = api.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": FAST}).json()
        wait_job(api, job["id"], timeout=240)
    context, page = _signed_in(browser, server)
    page.goto(f"{server.url}/ui/jobs/{job['id']}")
    _until(page, "() => { const i = document.querySelector('[data-overlay]'); return i.complete && i.naturalWidth > 0 "
                 "&& document.querySelector('[data-frame-viewer]').dataset.frame === '0'; }")
    requested, failed, in_flight = [], [], {"inliers": 0, "depth": 0, "most": 0}
    kind = lambda r: (m := re.search(r"/(inliers|depth)/\d+\.png$", r.url)) and m.group(1)  # noqa: E731

    def started(request) -> None:
        if kind(request):
            requested.append(request.url)
            in_flight[kind(request)] += 1
            in_flight["most"] = max(in_flight["most"], in_flight["inliers"], in_flight["depth"])

    def ended(request) -> None:
        if kind(request):
            in_flight[kind(request)] -= 1

    page.on("request", started)
    page.on("requestfinished", ended)
    page.on("requestfailed", lambda r: (failed.append(r.url), ended(r)))
    page.evaluate("""() => {  // at every change of the label: the frame it names and the frame of each image
        window.__shown = [];
        const label = document.querySelector('[data-frame-label]');
        const frameOf = (sel) => { const i = document.querySelector(sel);
                                   return i.complete && i.naturalWidth > 0 ? i.src.match(/(\\d+)\\.png$/)[1] : null; };
        new MutationObserver(() => window.__shown.push([label.textContent.match(/^frame (\\d+)/)[1],
                                                        frameOf('[data-overlay]'), frameOf('[data-depth]')]))
            .observe(label, {childList: true, characterData: true, subtree: true});
    }""")
    page.locator("[data-frame-viewer]").focus()
    for _ in range(30):
        page.keyboard.press("ArrowRight")
    assert page.input_value("[data-frame-slider]") == "30"
    sign = page.evaluate("() => { const s = document.querySelector('[data-frame-loading]'); "
                         "return s && !s.hidden ? s.textContent : null; }")  # what the slider asks for is on its way
    _until(page, "() => { const i = document.querySelector('[data-overlay]'); return i.complete && i.naturalWidth > 0 "
                 "&& i.src.endsWith('/inliers/30.png') "
                 "&& document.querySelector('[data-frame-viewer]').dataset.frame === '30'; }")
    shown = page.evaluate("window.__shown")
    assert shown and shown[-1] == ["30", "30", "30"], shown
    assert all(label == overlay == depth for label, overlay, depth in shown), shown  # never a label ahead
    overlays = [u for u in requested if "/inliers/" in u]
    assert in_flight["most"] == 1, requested  # one frame at a time: a press meanwhile only moves the frame wanted
    assert len(overlays) < 15 and overlays[-1].endswith("/inliers/30.png"), overlays  # was one per key press
    assert len(requested) == 2 * len(overlays) and not failed, (requested, failed)  # none started, then aborted
    assert sign is not None and sign.startswith("loading frame")
    _until(page, "() => document.querySelector('[data-frame-loading]').hidden")
    context.close()


def test_running_job_page_follows_progress(server, browser) -> None:
    """While a job runs, its page shows the trajectory estimated so far, and the viewer offers the frames done
    (its count follows the progress line)."""
    context, page = _signed_in(browser, server)
    with server.client(USER_KEY) as api:
        job = api.post("/v1/jobs", json={"path": "kitti", "sequence": "06",
                                         "options": {"size": "448x128", "max_frames": 31}}).json()
    page.goto(f"{server.url}/ui/jobs/{job['id']}")
    page.evaluate("""() => {  // at every change of the progress line: progress, viewer count, trajectory points
        window.__seen = [];
        const frames = document.querySelector('[data-field="frames"]');
        const slider = document.querySelector('[data-frame-slider]');
        new MutationObserver(() => window.__seen.push([
            document.getElementById('job').dataset.state, Number(frames.textContent.split(' / ')[0]),
            slider.disabled ? 0 : Number(slider.max) + 1,
            Number(document.querySelector('[data-plot="trajectory"]').dataset.points || 0)]))
            .observe(frames, {childList: true, characterData: true, subtree: true});
    }""")
    page.locator('[data-field="state"]').filter(has_text="succeeded").first.wait_for(timeout=240_000)
    _until(page, "() => document.querySelector('[data-frame-slider]').max === '29'")
    seen = page.evaluate("window.__seen")
    running = [row for row in seen if row[0] == "running" and 0 < row[1] < 30]
    assert len(running) >= 3, seen
    for _state, done, count, points in running:
        assert count == done, seen  # the frames saved so far, as many as the progress line says
        assert points == done + 1, seen  # the path so far: frame 0 and one position per pair
    with server.client(USER_KEY) as api:
        final = [line.split() for line in api.get(f"/v1/jobs/{job['id']}/poses").text.splitlines()]
    # the finished job's last refresh draws the whole path; the slider can be set a moment before the plot is
    _until(page, "() => document.querySelector('[data-plot=\"trajectory\"]').dataset.points === '31'")
    assert int(page.get_attribute('[data-plot="trajectory"]', "data-points")) == len(final) == 31
    context.close()


def test_new_job_form_options_fit(server, browser) -> None:
    """The front-end drop-down's option texts fit its box (desktop and phone width)."""
    context, page = _signed_in(browser, server)
    for viewport in (DESKTOP, PHONE):
        page.set_viewport_size(viewport)
        page.goto(f"{server.url}/ui/jobs/new")
        room, widest = page.evaluate("""() => {
            const select = document.getElementById('frontend');
            const style = getComputedStyle(select);
            const ctx = document.createElement('canvas').getContext('2d');
            ctx.font = `${style.fontWeight} ${style.fontSize} ${style.fontFamily}`;
            const room = select.clientWidth - parseFloat(style.paddingLeft) - parseFloat(style.paddingRight) - 20;
            return [room, Math.max(...[...select.options].map((o) => ctx.measureText(o.text).width))];
        }""")  # 20 px: the drop-down's arrow
        assert widest <= room, (viewport, widest, room)
    context.close()
