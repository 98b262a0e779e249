"""schemathesis against the service's own OpenAPI schema: no generated request gets a server error."""
from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error

from service_harness import FAST, USER_KEY, ServiceProcess, auth, wait_job

EXAMPLES_PER_OPERATION = 25  # bounded: ~12 operations, a few seconds each on 2 cores


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    service = ServiceProcess(tmp_path_factory.mktemp("schema"),
                             env={"EGOMOTION_MAX_UPLOAD_BYTES": str(2 * 1024 * 1024)})
    service.start()
    yield service
    service.stop()


def test_no_server_error(server) -> None:
    """Every operation, positive and negative examples (and a real job's id), authenticated: never a 5xx.

    (schemathesis' pytest plugin does not load under pytest 9, so the operations are driven here directly.)"""
    with server.client() as client:  # a finished job, so the per-job operations also reach real results
        job = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06",
                                            "options": {**FAST, "max_frames": 3}}).json()
        assert wait_job(client, job["id"])["state"] == "succeeded"
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 12
    failures: list[str] = []
    calls = {"n": 0}
    for operation in operations:
        strategies = [operation.as_strategy(GenerationMode.POSITIVE), operation.as_strategy(GenerationMode.NEGATIVE)]
        if "{job_id}" in operation.path:
            strategies.append(operation.as_strategy(GenerationMode.POSITIVE, path_parameters={"job_id": job["id"]}))

        @given(case=st.one_of(strategies))
        @settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, derandomize=True, database=None,
                  phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
        def exercise(case) -> None:
            calls["n"] += 1
            case.call_and_validate(headers=auth(USER_KEY), checks=[not_a_server_error], timeout=30)

        try:
            exercise()
        except Exception as exc:  # collect every operation's failure, then report them together
            failures.append(f"{operation.label}: {str(exc)[:1500]}")
    assert not failures, "\n\n".join(failures)
    assert calls["n"] >= 5 * len(operations)  # it really sent requests


def test_server_survived_the_run(server) -> None:
    """After all generated requests the service still answers and is ready."""
    import httpx

    assert httpx.get(f"{server.url}/readyz", timeout=10).json()["ready"]
    assert "server error" not in server.log_tail(200000).lower()
