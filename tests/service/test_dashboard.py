"""The web dashboard over real HTTP (a ``python -m service`` process): sign-in, sessions, CSRF, ownership, the
pages' hooks and the offline assets. The browser end-to-end run is in ``tests/service/test_dashboard_browser.py``."""
from __future__ import annotations

import json
import re

import httpx
import numpy as np
import pytest

from service_harness import ADMIN_KEY, FAST, OTHER_KEY, USER_KEY, ServiceProcess, auth, hidden_field, sign_in, wait_job


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ServiceProcess(tmp_path_factory.mktemp("dashboard"), env={"EGOMOTION_SESSION_TTL_S": "600"}) as service:
        yield service


@pytest.fixture(scope="module")
def finished_job(server) -> dict:
    """A succeeded job of USER_KEY on the bundled sample (with ground truth, so with metrics)."""
    with server.client(USER_KEY) as client:
        job = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": {**FAST}}).json()
        return wait_job(client, job["id"], timeout=240)


def test_nothing_is_visible_signed_out(server, finished_job) -> None:
    job_id = finished_job["id"]
    with httpx.Client(base_url=server.url, timeout=30) as anonymous:
        assert anonymous.get("/", follow_redirects=False).headers["location"] == "/ui/jobs"
        for path in ("/ui/jobs", f"/ui/jobs/{job_id}", "/ui/jobs/new", "/ui/live", f"/ui/jobs/{job_id}/frames",
                     f"/ui/jobs/{job_id}/depth/0.png", "/ui/live/vehicles", f"/ui/jobs/events?ids={job_id}"):
            answer = anonymous.get(path, follow_redirects=False)
            assert answer.status_code == 303 and answer.headers["location"].startswith("/ui/login?next="), path
            assert job_id not in answer.text
        for path in (f"/v1/jobs/{job_id}", f"/v1/jobs/{job_id}/inliers/0.png", f"/v1/jobs/{job_id}/ground-truth"):
            assert anonymous.get(path).status_code == 401, path
        login = anonymous.get("/ui/login")
        assert login.status_code == 200 and 'name="api_key"' in login.text and job_id not in login.text


def test_sign_in_cookie_and_wrong_key(server) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as client:
        form = client.get("/ui/login")
        token = hidden_field(form.text, "csrf_token")
        wrong = client.post("/ui/login", data={"api_key": "not-a-key", "csrf_token": token})
        assert wrong.status_code == 401 and "Unknown API key" in wrong.text
        assert "egomotion_session" not in client.cookies
        forged = httpx.post(f"{server.url}/ui/login", data={"api_key": USER_KEY, "csrf_token": "made-up"})
        assert forged.status_code == 403 and "egomotion_session" not in forged.headers.get("set-cookie", "")
        answer = client.post("/ui/login", data={"api_key": USER_KEY, "csrf_token": hidden_field(wrong.text, "csrf_token"),
                                                "next": "https://evil.example/"}, follow_redirects=False)
        assert answer.status_code == 303 and answer.headers["location"] == "/ui/jobs"  # never off-site
        cookie = next(c for c in answer.headers.get_list("set-cookie") if c.startswith("egomotion_session="))
        attributes = {part.strip().split("=")[0].lower(): part.strip() for part in cookie.split(";")}
        assert "httponly" in attributes and attributes["samesite"].lower() == "samesite=strict"
        assert attributes["max-age"] == "Max-Age=600" and "expires" in attributes and attributes["path"] == "Path=/"
        assert USER_KEY not in cookie


def test_csrf_is_required_for_every_state_change(server, finished_job) -> None:
    job_id = finished_job["id"]
    with sign_in(server.url, USER_KEY) as browser:
        assert browser.get(f"/v1/jobs/{job_id}").status_code == 200  # reads need no token
        body = {"path": "kitti", "sequence": "06", "options": {**FAST, "max_frames": 3}}
        for headers in ({}, {"X-CSRF-Token": "wrong"}):
            refused = browser.post("/v1/jobs", json=body, headers=headers)
            assert refused.status_code == 403 and refused.json()["field"] == "X-CSRF-Token", refused.text
            purge = browser.delete(f"/v1/jobs/{job_id}", params={"purge": "true"}, headers=headers)
            assert purge.status_code == 403 and purge.json()["field"] == "X-CSRF-Token"
        assert browser.get(f"/v1/jobs/{job_id}").json()["state"] == "succeeded"  # nothing happened
        logout = browser.post("/ui/logout", data={"csrf_token": "wrong"})
        assert logout.status_code == 403
        assert browser.get("/ui/jobs", follow_redirects=False).status_code == 200  # still signed in
        accepted = browser.post("/v1/jobs", json=body, headers={"X-CSRF-Token": browser.csrf})
        assert accepted.status_code == 202, accepted.text
        cookie = browser.cookies["egomotion_session"]
        out = browser.post("/ui/logout", data={"csrf_token": browser.csrf}, follow_redirects=False)
        assert out.status_code == 303 and out.headers["location"] == "/ui/login?signed_out=true"
    # the server forgot the session: the same cookie, replayed, opens nothing
    with httpx.Client(base_url=server.url, cookies={"egomotion_session": cookie}, timeout=30) as replay:
        assert replay.get("/ui/jobs", follow_redirects=False).status_code == 303
        gone = replay.get(f"/v1/jobs/{job_id}")
        assert gone.status_code == 401 and gone.json()["type"].endswith("session-expired")
    with server.client(USER_KEY) as client:
        wait_job(client, accepted.json()["id"], timeout=120)


def test_ownership_is_the_apis(server, finished_job) -> None:
    job_id = finished_job["id"]
    with sign_in(server.url, OTHER_KEY) as other, sign_in(server.url, ADMIN_KEY) as admin:
        assert other.get(f"/ui/jobs/{job_id}").status_code == 404
        assert job_id not in other.get("/ui/jobs").text
        assert other.get(f"/ui/jobs/{job_id}/frames").status_code == 404
        assert other.get(f"/v1/jobs/{job_id}/inliers/0.png").status_code == 404
        assert other.delete(f"/v1/jobs/{job_id}", params={"purge": "true"},
                            headers={"X-CSRF-Token": other.csrf}).status_code == 404
        assert job_id in admin.get("/ui/jobs").text and admin.get(f"/ui/jobs/{job_id}").status_code == 200


def test_job_page_hooks_match_the_result_files(server, finished_job) -> None:
    job_id = finished_job["id"]
    with server.client(USER_KEY) as api:
        metrics = api.get(f"/v1/jobs/{job_id}/metrics").json()
        truth = api.get(f"/v1/jobs/{job_id}/ground-truth")
    assert truth.status_code == 200 and len(truth.text.splitlines()) == finished_job["frames_total"] + 1
    first = np.array(truth.text.splitlines()[0].split(), dtype=float).reshape(3, 4)
    np.testing.assert_allclose(first, np.eye(4)[:3], atol=1e-12)  # rebased to the identity, as the metrics are
    with sign_in(server.url, USER_KEY) as browser:
        page = browser.get(f"/ui/jobs/{job_id}")
        assert page.status_code == 200
        assert "script-src 'self'" in page.headers["content-security-policy"]
        cells = dict(re.findall(r'data-metric="(\w+)" data-key="(\w+)"', page.text))
        assert {"t_rel", "r_rel", "ate", "rpe", "rpe_rot", "path_length_ratio", "frames_per_second"} <= set(cells)
        for hook, key in cells.items():
            decimals, raw, shown = re.search(rf'data-metric="{hook}" data-key="{key}" data-decimals="(\d+)"\s+'
                                             rf'data-value="([^"]*)">([^<]*)<', page.text).groups()
            assert json.loads(raw.replace("&#34;", '"')) == metrics.get(key)
            expected = "n/a" if metrics.get(key) is None else f"{metrics[key]:.{int(decimals)}f}"
            assert shown == expected, hook
        assert metrics["t_rel_percent"] is not None
        for hook in ('data-plot="trajectory"', "data-frame-viewer", 'data-plot="inlier_ratio"'):
            assert hook in page.text
        frames = browser.get(f"/ui/jobs/{job_id}/frames").json()["frames"]
        assert len(frames) == finished_job["frames_total"]
        depth = browser.get(f"/ui/jobs/{job_id}/depth/{frames[3]}.png")
        assert depth.status_code == 200 and depth.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert browser.get(f"/ui/jobs/{job_id}/depth/99999.png").status_code == 404
        listing = browser.get("/ui/jobs", params={"state": "succeeded"}).text
        assert f"{metrics['t_rel_percent']:.3f}" in listing and job_id in listing
        assert job_id not in browser.get("/ui/jobs", params={"state": "failed"}).text
        assert browser.get("/ui/jobs", params={"state": "bogus"}).status_code == 422


def _top_view(kitti_text: str) -> list[list[float]]:
    return [[round(float(p[3]), 4), round(float(p[11]), 4)] for p in (line.split() for line in kitti_text.splitlines())]


def test_job_snapshot_is_the_result_files(server, finished_job) -> None:
    """The motions a job logged as it ran (what its page draws while it runs) are the rows of its motion.csv, and
    their chained poses its poses.txt; the ground truth's top view is that of /v1/jobs/{id}/ground-truth."""
    job_id = finished_job["id"]
    with server.client(USER_KEY) as api:
        rows = api.get(f"/v1/jobs/{job_id}/motion", params={"format": "json"}).json()
        poses = api.get(f"/v1/jobs/{job_id}/poses").text
        truth = api.get(f"/v1/jobs/{job_id}/ground-truth").text
    with sign_in(server.url, USER_KEY) as browser:
        snapshot = browser.get(f"/ui/jobs/{job_id}/frames", params={"truth": "true"}).json()
        tail = browser.get(f"/ui/jobs/{job_id}/frames", params={"since": 40, "motions": "true"}).json()
        bare = browser.get(f"/ui/jobs/{job_id}/frames", params={"motions": "false"}).json()
    total = finished_job["frames_total"]
    assert snapshot["frames_done"] == snapshot["frames_total"] == total and len(snapshot["frames"]) == total
    assert snapshot["since"] == 0 and len(snapshot["motion"]) == total and len(snapshot["positions"]) == total + 1
    for logged, row in zip(snapshot["motion"], rows):
        assert len(logged.pop("pose")) == 12
        assert set(logged) == set(row)
        timings, csv_timings = logged.pop("timings_ms"), row.pop("timings_ms")
        assert logged == pytest.approx(row, abs=1e-5)  # motion.csv rounds to 5-7 decimals
        # motion.csv has a column for every stage of the run: 0 where a pair had no such stage
        assert {k: csv_timings.get(k, 0.0) for k in timings} == pytest.approx(timings, abs=1e-3)
        assert all(v == 0.0 for k, v in csv_timings.items() if k not in timings)
    np.testing.assert_allclose(snapshot["positions"], _top_view(poses), atol=2e-4)
    assert snapshot["ground_truth"] == _top_view(truth)
    assert tail["since"] == 40 and len(tail["motion"]) == total - 40 and tail["positions"] == snapshot["positions"][40:]
    assert "ground_truth" not in tail and "motion" not in bare and bare["frames"] == snapshot["frames"]


def test_new_job_form_offers_only_what_can_run(tmp_path) -> None:
    """A monocular clip and a link out of the data root are listed as unable to run, saying why (and the API
    indeed refuses them); a stereo sequence is offered and chosen."""
    import shutil

    from service_harness import SAMPLE_DATA_ROOT

    root = tmp_path / "data"
    shutil.copytree(SAMPLE_DATA_ROOT / "kitti", root / "stereo")
    mono = root / "mono" / "sequences" / "07"
    (mono / "image_0").mkdir(parents=True)
    shutil.copy(root / "stereo" / "sequences" / "06" / "calib.txt", mono / "calib.txt")
    for name in ("000000.png", "000001.png", "000002.png"):
        shutil.copy(root / "stereo" / "sequences" / "06" / "image_0" / name, mono / "image_0" / name)
    (root / "linked").symlink_to(SAMPLE_DATA_ROOT / "kitti", target_is_directory=True)
    with ServiceProcess(tmp_path / "state", env={"EGOMOTION_DATA_ROOT": str(root)}) as service:
        with sign_in(service.url, USER_KEY) as browser:
            page = browser.get("/ui/jobs/new").text
        options = dict(re.findall(r'<option value="([^"|]+\|[^"]+)"([^>]*)>', page))
        assert set(options) == {"linked|06", "mono|07", "stereo|06"}, options
        assert "disabled" in options["mono|07"] and "monocular: image_0 without image_1" in options["mono|07"]
        assert "disabled" in options["linked|06"] and "outside the data root" in options["linked|06"]
        assert "selected" in options["stereo|06"] and "disabled" not in options["stereo|06"]
        assert "mono / 07 cannot run: monocular" in page
        with service.client(USER_KEY) as api:
            for path, sequence in (("mono", "07"), ("linked", "06")):
                refused = api.post("/v1/jobs", json={"path": path, "sequence": sequence, "options": FAST})
                assert 400 <= refused.status_code < 500, refused.text


def test_events_of_several_jobs_in_one_stream(server, finished_job) -> None:
    with server.client(USER_KEY) as api:
        queued = api.post("/v1/jobs", json={"path": "kitti", "sequence": "06",
                                            "options": {**FAST, "max_frames": 4}}).json()
    with sign_in(server.url, USER_KEY) as browser, \
            browser.stream("GET", "/ui/jobs/events", params={"ids": f"{finished_job['id']},{queued['id']},nope"}) as sse:
        assert sse.headers["content-type"].startswith("text/event-stream")
        text = "".join(sse.iter_text())  # the stream ends once both are final
    done = [json.loads(line[6:]) for block in text.split("\n\n") if "event: done" in block
            for line in block.splitlines() if line.startswith("data: ")]
    assert sorted(e["id"] for e in done) == sorted([finished_job["id"], queued["id"]])
    assert all(e["state"] == "succeeded" for e in done)


def test_docs_and_assets_are_served_offline(server) -> None:
    docs = httpx.get(f"{server.url}/docs")
    assert docs.status_code == 200
    sources = re.findall(r'(?:src|href)="([^"]+)"', docs.text) + re.findall(r"url: '([^']+)'", docs.text)
    assert sources and all(s.startswith("/") for s in sources), sources  # nothing from a CDN
    for path in [s for s in sources if s.startswith("/ui/static/")] + ["/ui/static/vendor/uplot/uPlot.iife.min.js",
                                                                      "/ui/static/vendor/uplot/LICENSE",
                                                                      "/ui/static/vendor/swagger-ui/LICENSE"]:
        assert httpx.get(f"{server.url}{path}").status_code == 200, path
    assert httpx.get(f"{server.url}/openapi.json").status_code == 200
    assert "/ui/jobs" not in httpx.get(f"{server.url}/openapi.json").json()["paths"]


def test_live_panel_without_zenoh_says_so(server) -> None:
    with sign_in(server.url, USER_KEY) as browser:
        assert browser.get("/ui/live/vehicles").json() == {"available": False, "vehicles": []}
        assert "data-live-unavailable" in browser.get("/ui/live").text


def test_motion_prior_option_reaches_the_estimator(server) -> None:
    with server.client(USER_KEY) as api:
        job = api.post("/v1/jobs", json={"path": "kitti", "sequence": "06",
                                         "options": {**FAST, "max_frames": 4, "motion_prior": False}}).json()
        assert job["options"]["motion_prior"] is False
        wait_job(api, job["id"], timeout=120)
        config = api.get(f"/v1/jobs/{job['id']}/metrics").json()["config"]
    assert config["motion_prior"] is False  # the estimator's own record of what it ran with
    bad = httpx.post(f"{server.url}/v1/jobs", headers=auth(USER_KEY),
                     json={"path": "kitti", "sequence": "06", "options": {"motion_prior": "sometimes"}})
    assert bad.status_code == 422 and bad.json()["field"] == "options.motion_prior"


def test_jobs_list_pages(server, finished_job) -> None:
    with server.client(USER_KEY) as api:
        everyone = [j["id"] for j in api.get("/v1/jobs", params={"limit": 100}).json()["items"]]
    assert len(everyone) >= 3  # this module's jobs so far
    with sign_in(server.url, USER_KEY) as browser:
        seen: list[str] = []
        page = browser.get("/ui/jobs", params={"limit": 2})
        while True:
            ids = re.findall(r'<tr data-job-id="([0-9a-f]{32})"', page.text)
            assert 1 <= len(ids) <= 2
            seen += ids
            following = re.search(r'<a href="([^"]+)" rel="next">', page.text)
            if following is None:
                break
            page = browser.get(following.group(1).replace("&amp;", "&"))
        assert seen == everyone  # every job once, newest first, page after page
        assert f"of {len(everyone)}" in page.text and 'rel="prev"' in page.text


def test_sessions_end_with_their_key_and_their_expiry(tmp_path) -> None:
    """On a real SQLite database: a session whose key left the configuration, or whose time is up, opens nothing."""
    import time

    from service.security import KeyRing, key_digest
    from service.sessions import SessionRecord, SessionStore, current_session
    from service.store import JobStore

    store = JobStore(f"sqlite:///{tmp_path / 'jobs.sqlite3'}")
    try:
        sessions = SessionStore(store.engine, ttl_s=1.0)
        token, record = sessions.create(key_digest(USER_KEY))
        assert record.token_digest != token and USER_KEY not in record.owner  # neither token nor key stored
        with_key, admin_now, without_key = KeyRing({USER_KEY: False}), KeyRing({USER_KEY: True}), KeyRing({OTHER_KEY: False})
        assert current_session(token, sessions, with_key).principal.admin is False
        assert current_session(token, sessions, admin_now).principal.admin is True  # the configuration decides
        assert current_session(token, sessions, without_key) is None
        assert current_session(token + "x", sessions, with_key) is None
        time.sleep(1.1)
        assert current_session(token, sessions, with_key) is None
        later, _ = sessions.create(key_digest(USER_KEY))  # a sign-in sweeps the expired rows, and only those
        with sessions._session() as db:
            assert [r.token_digest for r in db.query(SessionRecord)] == [sessions.get(later).token_digest]
    finally:
        store.close()
