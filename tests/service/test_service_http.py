"""The HTTP edge of the service against a real ``python -m service`` on loopback: huge declared
bodies and stalled ones refused at once, request ids and access-log lines, the metrics' method label, what
``/readyz`` tells anonymous callers, and named principals surviving a key rotation."""
from __future__ import annotations

import re
import socket

import httpx
import pytest

from service_harness import FAST, OTHER_KEY, USER_KEY, ServiceProcess, auth, wait_for

ALICE_OLD, ALICE_NEW = "alice-key-old-0123456789", "alice-key-new-0123456789"


def _raw(server: ServiceProcess, head: str, body: bytes = b"", wait_s: float = 10.0) -> str:
    """Send raw request bytes and return what the server answers until it closes the connection (each read
    waits at most ``wait_s``)."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=wait_s) as conn:
        conn.sendall(head.replace("\n", "\r\n").encode() + b"\r\n" + body)
        answer = b""
        while chunk := conn.recv(4096):
            answer += chunk
        return answer.decode(errors="replace")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ServiceProcess(tmp_path_factory.mktemp("service"), env={
            "EGOMOTION_API_KEYS": f"{USER_KEY},{OTHER_KEY},alice:{ALICE_OLD},alice:{ALICE_NEW}",
            "EGOMOTION_REQUEST_READ_TIMEOUT_S": "1"}) as service:
        yield service


def test_a_huge_declared_body_is_refused_at_once(server) -> None:
    head = (f"POST /v1/jobs HTTP/1.1\nHost: x\nAuthorization: Bearer {USER_KEY}\n"
            f"Content-Type: multipart/form-data; boundary=b\nContent-Length: {10**11}\n")
    answer = _raw(server, head, b"--b\r\n", wait_s=5)  # nothing more is sent: an answer must not wait for it
    assert answer.startswith("HTTP/1.1 413") and "upload-too-large" in answer, answer[:300]
    assert re.search(r"(?im)^connection: close", answer)


def test_a_stalled_body_times_out(server) -> None:
    head = (f"POST /v1/jobs HTTP/1.1\nHost: x\nAuthorization: Bearer {USER_KEY}\n"
            f"Content-Type: application/json\nContent-Length: 1000\n")
    answer = _raw(server, head, b'{"path": ', wait_s=10)
    assert answer.startswith("HTTP/1.1 408") and "request_read_timeout_s" in answer, answer[:300]


def test_requests_carry_ids_into_the_access_log(server) -> None:
    given = "probe-request-0001"
    answer = httpx.get(f"{server.url}/v1/jobs", headers={**auth(USER_KEY), "X-Request-ID": given})
    assert answer.headers["x-request-id"] == given
    made = httpx.get(f"{server.url}/v1/jobs", headers={**auth(USER_KEY), "X-Request-ID": "bad id\twith tab"})
    assert re.fullmatch(r"[0-9a-f]{32}", made.headers["x-request-id"])
    wait_for(lambda: f"request_id={given}] GET /v1/jobs 200" in server.log_tail(10**6), 10, what="access log")
    assert "bad id" not in server.log_tail(10**6)


def test_metrics_method_label_takes_only_real_methods(server) -> None:
    httpx.request("FOO", f"{server.url}/v1/jobs", headers=auth(USER_KEY))
    text = httpx.get(f"{server.url}/metrics", headers=auth(USER_KEY)).text
    assert 'method="FOO"' not in text and 'method="other"' in text and 'method="GET"' in text


def test_readiness_reasons_only_for_key_holders(server) -> None:
    results = server.state_dir / "jobs"
    moved = server.state_dir / "jobs.moved"
    results.rename(moved)
    results.write_text("not a folder")  # the results_dir check fails
    try:
        anonymous = httpx.get(f"{server.url}/readyz")
        keyed = httpx.get(f"{server.url}/readyz", headers=auth(USER_KEY))
    finally:
        results.unlink()
        moved.rename(results)
    assert anonymous.status_code == keyed.status_code == 503
    assert keyed.json()["checks"]["results_dir"]["reason"] == "results folder is not writable"
    assert "not writable" not in anonymous.text and "API key" in anonymous.json()["checks"]["results_dir"]["reason"]


def test_named_principal_keeps_its_jobs_when_its_key_is_rotated(server) -> None:
    job = httpx.post(f"{server.url}/v1/jobs", headers=auth(ALICE_OLD),
                     json={"path": "kitti", "sequence": "06", "options": {**FAST, "max_frames": 3}}).json()
    assert httpx.get(f"{server.url}/v1/jobs/{job['id']}", headers=auth(ALICE_NEW)).status_code == 200
    assert httpx.get(f"{server.url}/v1/jobs/{job['id']}", headers=auth(USER_KEY)).status_code == 404
    server.stop()  # rotation as documented: the old key leaves the configuration
    server.env["EGOMOTION_API_KEYS"] = f"{USER_KEY},alice:{ALICE_NEW}"
    server.start()
    assert httpx.get(f"{server.url}/v1/jobs/{job['id']}", headers=auth(ALICE_OLD)).status_code == 401
    mine = httpx.get(f"{server.url}/v1/jobs", headers=auth(ALICE_NEW)).json()
    assert [j["id"] for j in mine["items"]] == [job["id"]]
