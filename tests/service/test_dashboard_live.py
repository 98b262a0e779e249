"""The dashboard's live vehicles panel under ``egomotion serve``: a vehicle streams the bundled sample to the
embedded router and worker, and the panel shows it (trail, last inlier ratio, latency), then sees it leave."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

from clients.stream import VehicleClient
from egomotion.data.kitti import open_kitti_sequence
from egomotion.settings.streaming import StreamSettings
from service_harness import USER_KEY, ServiceProcess, free_port, sign_in, wait_for

FRAMES = 8


def _vehicle(browser, vehicle: str):
    found = [v for v in browser.get("/ui/live/vehicles").json()["vehicles"] if v["vehicle_id"] == vehicle]
    return found[0] if found else None


def test_live_vehicles_panel(tmp_path: Path, sample_root: Path) -> None:
    zenoh_port = free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    service = ServiceProcess(tmp_path / "state", command=["-m", "egomotion", "serve", "--zenoh-listen", endpoint])
    service.start()
    try:
        sequence = open_kitti_sequence(sample_root, "06").truncated(FRAMES)
        settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
        with sign_in(service.url, USER_KEY) as browser:
            assert browser.get("/ui/live/vehicles").json() == {"available": True, "vehicles": []}
            with VehicleClient("car-7", sequence.camera, settings, send_size=(448, 128)) as car:
                car.wait_for_worker(20)
                for i in range(FRAMES):
                    frame = sequence.frame(i)
                    car.request(frame.left, frame.right)  # one at a time: every frame is estimated
                seen = wait_for(lambda: (v := _vehicle(browser, "car-7")) and v["results"] >= FRAMES and v,
                                timeout=20, what="the panel to show car-7's results")
                assert seen["live"] and seen["seq"] == FRAMES - 1 and seen["status"] == "ok"
                assert 0.0 < seen["inlier_ratio"] <= 1.0 and seen["latency_ms"] > 0
                assert seen["worker_id"] and seen["age_s"] < 20
                trail = seen["trail"]
                assert len(trail) == FRAMES  # the first frame's origin, then one position per estimate
                assert trail[0] == [0.0, 0.0] and trail[-1][1] > 3.0  # it drove forward (z), metres
                _look_at_the_panel(service.url, tmp_path)
            # the vehicle's liveliness token went with it: no longer live (still listed a few seconds)
            wait_for(lambda: (v := _vehicle(browser, "car-7")) is None or not v["live"], timeout=20,
                     what="car-7's token to go")
    finally:
        service.stop()


def _look_at_the_panel(url: str, tmp_path: Path) -> None:
    """The page in Chromium, where there is one: a card for the vehicle with its trail drawn."""
    chromium = shutil.which("chromium")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        chromium = None
    if chromium is None:
        return  # the JSON above is what the page shows; tests/service/test_dashboard_browser.py says why it skips
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"{url}/ui/login")
            page.fill('input[name="api_key"]', USER_KEY)
            page.click('button[type="submit"]')
            page.goto(f"{url}/ui/live")
            card = page.locator('[data-vehicle="car-7"]')
            card.wait_for(timeout=10_000)
            assert int(card.locator("canvas").get_attribute("data-points")) == FRAMES
            assert card.locator('[data-field="inlier_ratio"]').inner_text() not in ("", "n/a")
            assert card.locator('[data-field="latency"]').inner_text().endswith(" ms")
            page.screenshot(path=str(Path(os.environ.get("EGOMOTION_SCREENSHOTS", tmp_path)) / "dashboard_live.png"))
        finally:
            browser.close()
