"""``egomotion serve --data-root ROOT`` against outside tools: its OpenAPI document says what it serves, and
schemathesis' own command (coverage and fuzzing phases) finds no server error."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from service_harness import SAMPLE_DATA_ROOT, USER_KEY, ServiceProcess, auth, free_port

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
EXAMPLES = 12  # per operation and phase: bounded, so the whole run stays well under a minute on 2 cores
MAX_TIME_S = 25


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    """``egomotion serve --data-root ROOT``, as a user starts it (with its embedded router and stream worker)."""
    env = {"EGOMOTION_DATA_ROOT": "", "EGOMOTION_MAX_UPLOAD_BYTES": str(2 * 1024 * 1024)}
    with ServiceProcess(tmp_path_factory.mktemp("serve"), env=env, command=[
            "-m", "egomotion", "serve", "--data-root", str(SAMPLE_DATA_ROOT),
            "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"]) as service:
        yield service


def test_a_path_longer_than_the_file_system_takes_is_a_4xx_naming_it(serve) -> None:
    """Before: a 300-character path answered 500 (``OSError: File name too long`` while checking it)."""
    with serve.client() as client:
        for path in ("a" * 300, "kitti/" + "b" * 300, "x/" * 150):
            answer = client.post("/v1/jobs", json={"path": path, "sequence": "06"})
            assert 400 <= answer.status_code < 500, (path[:20], answer.status_code, answer.text)
            assert answer.json()["field"] == "path", answer.json()
        assert "File name too long" in client.post("/v1/jobs", json={"path": "a" * 300, "sequence": "06"}).text


def test_every_error_answer_is_documented_as_the_problem_served(serve) -> None:
    """Before: 401 (on 12 operations) and FastAPI's 422 were documented as ``application/json``."""
    schema = httpx.get(f"{serve.url}/openapi.json", timeout=10).json()
    assert schema["components"]["schemas"]["Problem"]["properties"]["field"]
    errors = 0
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            for status, response in operation["responses"].items():
                if status.startswith("4") and not (path == "/readyz"):
                    errors += 1
                    assert list(response.get("content", {})) == ["application/problem+json"], (method, path, status)
    assert errors >= 30
    served = httpx.get(f"{serve.url}/v1/jobs", timeout=10)  # no key
    assert served.status_code == 401 and served.headers["content-type"] == "application/problem+json"


def test_schemathesis_coverage_and_fuzzing_find_no_server_error(serve, tmp_path: Path) -> None:
    run = subprocess.run(
        [str(SCHEMATHESIS), "--no-color", "run", f"{serve.url}/openapi.json", "--phases", "coverage,fuzzing",
         "--checks", "not_a_server_error", "--header", f"Authorization: {auth(USER_KEY)['Authorization']}",
         "--max-examples", str(EXAMPLES), "--max-time", str(MAX_TIME_S), "--request-timeout", "20",
         "--seed", "1", "--workers", "1", "--continue-on-failure"],
        capture_output=True, text=True, timeout=MAX_TIME_S + 60, cwd=tmp_path)  # its cache folder goes there
    report = run.stdout[-6000:] + run.stderr[-2000:]
    assert run.returncode == 0, report
    counts = re.search(r"(\d+) generated, (\d+) passed", run.stdout)
    assert counts and int(counts.group(1)) >= 100 and counts.group(1) == counts.group(2), report
    assert "server error" not in serve.log_tail(200000).lower()
