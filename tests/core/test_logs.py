"""Structured logging: JSON lines with job / vehicle / request / worker ids, plain lines, levels."""
from __future__ import annotations

import asyncio
import io
import json
import logging
import subprocess
import sys

import pytest

from egomotion.logs import configure_logging, current_context, log_context, parse_level


@pytest.fixture
def capture():
    """Route logging to a buffer; restore the root logger afterwards."""
    root = logging.getLogger()
    saved_handlers, saved_level = root.handlers[:], root.level
    buffer = io.StringIO()

    def setup(level: str = "INFO", json_format: bool = True) -> io.StringIO:
        buffer.seek(0)
        buffer.truncate()
        configure_logging(level, json_format, stream=buffer)
        return buffer

    yield setup
    root.handlers[:] = saved_handlers
    root.setLevel(saved_level)


def lines(buffer: io.StringIO) -> list[dict]:
    return [json.loads(line) for line in buffer.getvalue().splitlines() if line.strip()]


def test_json_lines_carry_ids_and_extras(capture):
    buffer = capture("INFO", json_format=True)
    log = logging.getLogger("egomotion.test")
    log.info("frame %d done", 7, extra={"job_id": "j1", "vehicle_id": "car-3", "frames": 12})
    (entry,) = lines(buffer)
    assert entry["message"] == "frame 7 done"
    assert entry["level"] == "INFO" and entry["logger"] == "egomotion.test"
    assert entry["job_id"] == "j1" and entry["vehicle_id"] == "car-3"
    assert entry["frames"] == 12  # any extra= key becomes a field
    assert entry["time"].endswith("Z") and "T" in entry["time"]
    assert "request_id" not in entry  # absent ids are left out, not null


def test_log_context_attaches_ids_to_every_record_inside(capture):
    buffer = capture()
    log = logging.getLogger("egomotion.test")
    with log_context(request_id="r-1"):
        log.info("outer")
        with log_context(job_id="j-9", vehicle_id=None):
            log.info("inner")
            assert current_context() == {"request_id": "r-1", "job_id": "j-9"}
        log.info("after inner", extra={"request_id": "explicit"})
    log.info("outside")
    outer, inner, after, outside = lines(buffer)
    assert outer["request_id"] == "r-1" and "job_id" not in outer
    assert inner["request_id"] == "r-1" and inner["job_id"] == "j-9" and "vehicle_id" not in inner
    assert after["request_id"] == "explicit"  # an explicit extra= wins over the context
    assert "request_id" not in outside


def test_log_context_is_per_asyncio_task(capture):
    buffer = capture()
    log = logging.getLogger("egomotion.test")

    async def handle(request_id: str) -> None:
        with log_context(request_id=request_id):
            await asyncio.sleep(0.01)  # the two tasks interleave here
            log.info("done")

    async def both() -> None:
        await asyncio.gather(handle("a"), handle("b"))

    asyncio.run(both())
    assert sorted(e["request_id"] for e in lines(buffer)) == ["a", "b"]


def test_exception_and_unserialisable_extra(capture):
    buffer = capture()
    log = logging.getLogger("egomotion.test")
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        log.exception("failed", extra={"path": object()})
    (entry,) = lines(buffer)
    assert "RuntimeError: boom" in entry["exception"]
    assert entry["path"].startswith("<object")  # str() fallback instead of a crash


def test_plain_format_shows_ids(capture):
    buffer = capture("INFO", json_format=False)
    logging.getLogger("egomotion.worker").warning("behind", extra={"worker_id": "w1", "vehicle_id": "v2"})
    text = buffer.getvalue()
    assert "WARNING" in text and "egomotion.worker" in text
    assert "[vehicle_id=v2 worker_id=w1] behind" in text
    with pytest.raises(json.JSONDecodeError):
        json.loads(text)


def test_level_is_configurable(capture):
    buffer = capture("WARNING")
    log = logging.getLogger("egomotion.test")
    log.info("hidden")
    log.warning("shown")
    assert [e["message"] for e in lines(buffer)] == ["shown"]
    buffer = capture("debug")  # case-insensitive
    log.debug("now shown")
    assert [e["message"] for e in lines(buffer)] == ["now shown"]


def test_bad_level_is_named():
    assert parse_level("error") == logging.ERROR
    with pytest.raises(ValueError, match="'LOUD' is not one of DEBUG, INFO"):
        parse_level("LOUD")


def test_uvicorn_loggers_use_the_same_format(capture):
    uvicorn_error = logging.getLogger("uvicorn.error")
    uvicorn_error.addHandler(logging.StreamHandler(io.StringIO()))  # what uvicorn's own setup does
    uvicorn_error.propagate = False
    buffer = capture()
    uvicorn_error.info("Started server process")
    assert not uvicorn_error.handlers and uvicorn_error.propagate
    assert lines(buffer)[0]["logger"] == "uvicorn.error"


def test_configure_is_idempotent(capture):
    buffer = capture()
    configure_logging("INFO", True, stream=buffer)
    logging.getLogger("egomotion.test").info("once")
    assert len(lines(buffer)) == 1


def test_json_logging_in_a_fresh_process():
    """Warnings and records of a real interpreter come out as JSON on stderr."""
    code = ("import logging, warnings; from egomotion.logs import configure_logging, log_context;"
            "configure_logging('INFO', True);"
            "warnings.warn('old api');"
            "exec('with log_context(job_id=\"j\"):\\n logging.getLogger(\"x\").info(\"hi\")')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    entries = [json.loads(line) for line in proc.stderr.splitlines()]
    assert entries[0]["logger"] == "py.warnings" and "old api" in entries[0]["message"]
    assert entries[1] == {**entries[1], "message": "hi", "job_id": "j", "logger": "x"}
