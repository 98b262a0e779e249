"""Test harness of the batch service: a real ``python -m service`` process (uvicorn on loopback, SQLite file).

Not a test module; imported by ``tests/service/test_service_*.py``.
"""
from __future__ import annotations

import io
import os
import re
import signal
import socket
import subprocess
import sys
import tarfile
import time
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import httpx

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DATA_ROOT = REPO / "egomotion" / "sample"  # holds kitti/sequences/06
USER_KEY, OTHER_KEY, ADMIN_KEY = "user-key-0123456789", "other-key-0123456789", "admin-key-0123456789"
FAST = {"size": "224x64", "hypotheses": 30}  # small processing size keeps test jobs short


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


class ServiceProcess:
    """One service process; ``start`` again after ``kill`` reuses the same state folder and port."""

    def __init__(self, state_dir: Path, env: dict[str, str] | None = None, port: int | None = None,
                 command: list[str] | None = None) -> None:
        self.command = command or ["-m", "service"]  # or ["-m", "egomotion", "serve", ...]
        self.state_dir = Path(state_dir)
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {
            **os.environ,
            "EGOMOTION_API_KEYS": f"{USER_KEY},{OTHER_KEY}",
            "EGOMOTION_ADMIN_API_KEYS": ADMIN_KEY,
            "EGOMOTION_DATA_ROOT": str(SAMPLE_DATA_ROOT),
            "EGOMOTION_LOG_LEVEL": "INFO",
            "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
            **(env or {}),
        }
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    @property
    def log_path(self) -> Path:
        return self.state_dir / f"service-{self.starts}.log"

    def start(self, timeout: float = 90.0) -> "ServiceProcess":
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.starts += 1
        log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, *self.command, "--host", "127.0.0.1", "--port", str(self.port),
             "--state-dir", str(self.state_dir)],
            cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"service not ready after {timeout} s:\n{self.log_tail()}")

    def log_tail(self, chars: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return "(no log)"

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs at all."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=30)

    def stop(self) -> None:
        """SIGTERM (graceful), then SIGKILL if it does not end in time."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.kill()

    def __enter__(self) -> "ServiceProcess":
        """``with ServiceProcess(...) as service:`` starts it and stops it at the end (a module fixture's body)."""
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def client(self, key: str = USER_KEY, timeout: float = 60.0) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers=auth(key), timeout=timeout)


def wait_for(predicate, timeout: float, interval: float = 0.2, what: str = "condition"):
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def wait_job(client: httpx.Client, job_id: str, timeout: float = 120.0, states=("succeeded", "failed", "cancelled")):
    def final():
        job = client.get(f"/v1/jobs/{job_id}").json()
        return job if job["state"] in states else None

    return wait_for(final, timeout, what=f"job {job_id} to reach {states}")


# ---- the dashboard ----------------------------------------------------------------------------------------
def hidden_field(html: str, name: str) -> str:
    """The value of a hidden form field of a page."""
    return re.search(rf'name="{name}" value="([^"]+)"', html).group(1)


@contextmanager
def sign_in(url: str, key: str) -> Iterator[httpx.Client]:
    """A browser-like client signed in through the form (cookies kept), its CSRF token in ``.csrf``."""
    with httpx.Client(base_url=url, timeout=60, follow_redirects=True) as client:
        form = client.get("/ui/login")
        answer = client.post("/ui/login", data={"api_key": key, "csrf_token": hidden_field(form.text, "csrf_token"),
                                                "next": "/ui/jobs"})
        assert answer.status_code == 200 and answer.url.path == "/ui/jobs", answer.text[:300]
        client.csrf = re.search(r'name="csrf-token" content="([^"]+)"', answer.text).group(1)  # type: ignore[attr-defined]
        yield client


# ---- archives ---------------------------------------------------------------------------------------------
def open_signed_in_page(browser, url: str, key: str = USER_KEY, timeout_ms: int = 60_000, viewport=None):
    """A Playwright page of ``browser`` signed in to the dashboard at ``url`` with ``key`` (on the jobs list), and
    its context, which the caller closes."""
    context = browser.new_context(viewport=viewport) if viewport else browser.new_context()
    context.set_default_timeout(timeout_ms)
    page = context.new_page()
    page.goto(f"{url}/ui/login")
    page.fill('input[name="api_key"]', key)
    page.click('button[type="submit"]')
    page.wait_for_url(f"{url}/ui/jobs")
    return context, page


def zip_bytes(entries: dict[str, bytes], symlinks: dict[str, str] | None = None) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (0o120777 << 16)  # S_IFLNK: a symbolic link, the target as content
            archive.writestr(info, target)
    return buffer.getvalue()


def tar_bytes(entries: dict[str, bytes], symlinks: dict[str, str] | None = None,
              hardlinks: dict[str, str] | None = None) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
        for name, data in entries.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
        for kind, links in ((tarfile.SYMTYPE, symlinks or {}), (tarfile.LNKTYPE, hardlinks or {})):
            for name, target in links.items():
                info = tarfile.TarInfo(name)
                info.type, info.linkname = kind, target
                archive.addfile(info)
    return buffer.getvalue()


def sample_entries(frames: int = 3, prefix: str = "") -> dict[str, bytes]:
    """A small real KITTI-layout sequence (the bundled 06 sample's first frames) as archive entries."""
    seq = SAMPLE_DATA_ROOT / "kitti" / "sequences" / "06"
    entries = {f"{prefix}sequences/06/calib.txt": (seq / "calib.txt").read_bytes()}
    for cam in ("image_0", "image_1"):
        for i in range(frames):
            entries[f"{prefix}sequences/06/{cam}/{i:06d}.png"] = (seq / cam / f"{i:06d}.png").read_bytes()
    return entries
