"""HTTP SDK of the batch service (httpx), sync and async.

>>> from clients.http import EgomotionClient
>>> with EgomotionClient("http://127.0.0.1:8000") as client:          # key from EGOMOTION_API_KEY
...     job = client.submit_folder("egomotion/sample/kitti", "06", {"max_frames": 10})
...     job = client.wait(job.id)                                      # progress bar, survives restarts
...     client.download_results(job.id, "out/job")                     # the files of `egomotion run`

Every call is described once (``_ops``) and executed by either client, and so is following a job (``_waiting``:
the steps of ``wait``, which each client only carries out), so both behave the same. The wire models are the
service's own (``egomotion.protocol.jobs``); the SDK never imports the server package. Errors come back as
:class:`ApiError` carrying the server's problem document (``.problem.field`` names the field).
"""
from __future__ import annotations

import asyncio
import json
import os
import tempfile
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Generator, Iterator, Mapping

import httpx

from egomotion.protocol.jobs import (TERMINAL_STATES, Job, JobEvent, JobList, JobOptions, MotionRow,
                                     OdometryMetrics, Problem)

DEFAULT_SERVER = "http://127.0.0.1:8000"
API_KEY_ENV = "EGOMOTION_API_KEY"
SERVER_ENV = "EGOMOTION_SERVER"
_RETRYABLE = (httpx.ConnectError, httpx.ReadError, httpx.RemoteProtocolError, httpx.ReadTimeout,
              httpx.WriteError, httpx.ConnectTimeout, httpx.PoolTimeout)


class ApiError(Exception):
    """A 4xx/5xx answer; ``problem`` is the RFC 9457 document (``field`` names the offending field)."""

    def __init__(self, status: int, problem: Problem) -> None:
        where = f" [{problem.field}]" if problem.field else ""
        super().__init__(f"HTTP {status} {problem.title}{where}: {problem.detail}")
        self.status, self.problem = status, problem


class JobFailed(Exception):
    """``wait`` saw the job end failed or cancelled."""

    def __init__(self, job: Job) -> None:
        super().__init__(f"job {job.id} {job.state}" + (f": {job.error}" if job.error else ""))
        self.job = job


def _raise_for_problem(response: httpx.Response) -> None:
    if response.status_code < 400:
        return
    try:
        problem = Problem.model_validate(response.json())
    except (ValueError, json.JSONDecodeError):
        problem = Problem(title=response.reason_phrase or "error", status=response.status_code,
                          detail=response.text[:500])
    raise ApiError(response.status_code, problem)


# ---- packing a sequence ------------------------------------------------------------------------------
_STORED = {".png", ".jpg", ".jpeg", ".bag", ".mcap", ".db3"}  # already compressed, or frames: zipped as they are


def _zip(files: list[tuple[Path, str]], dest: str | Path | None, name: str) -> Path:
    """``files`` (each a file and its name in the archive) zipped at ``dest`` (default: a new temporary file named
    after ``name``); frames and recordings stored as they are, text deflated."""
    if dest is None:
        handle, dest = tempfile.mkstemp(prefix=f"egomotion-{name}-", suffix=".zip")
        os.close(handle)
    dest = Path(dest)
    with zipfile.ZipFile(dest, "w") as archive:
        for path, arcname in files:
            method = zipfile.ZIP_STORED if path.suffix.lower() in _STORED else zipfile.ZIP_DEFLATED
            archive.write(path, arcname, compress_type=method)
    return dest


def pack_sequence(root: str | Path, sequence: str, max_frames: int | None = None,
                  dest: str | Path | None = None) -> Path:
    """Zip what the service needs of ``ROOT/sequences/SEQUENCE`` (calib, times, the first ``max_frames``
    stereo frames) and ``ROOT/poses/SEQUENCE.txt`` if present. Returns the zip's path."""
    from egomotion.data.kitti import open_kitti_sequence

    root = Path(root)
    seq = open_kitti_sequence(root, sequence).truncated(max_frames)  # the reader's own file rules
    seq_dir = root / "sequences" / sequence
    files = [*seq.left_paths, *seq.right_paths, seq_dir / "calib.txt"]
    files += [p for p in (seq_dir / "times.txt", root / "poses" / f"{sequence}.txt") if p.is_file()]
    return _zip([(Path(p), Path(p).relative_to(root).as_posix()) for p in files], dest, sequence)


_EUROC_FOLDERS = ("cam0", "cam1", "state_groundtruth_estimate0")  # what a EuRoC run reads of mav0/


def _input_files(path: Path, kind: str) -> list[Path]:
    """The files of a bag, EuRoC or stereo folder input that its reader may open (a ``.bag``/``.mcap``: itself)."""
    if path.is_file():
        return [path]
    if kind == "euroc":
        mav0 = path if path.name == "mav0" else path / "mav0"
        folders = [mav0 / name for name in _EUROC_FOLDERS if (mav0 / name).is_dir()]
        return sorted(f for folder in folders for f in folder.rglob("*") if f.is_file())
    return sorted(f for f in path.rglob("*") if f.is_file() and not f.name.startswith("."))


def pack_input(path: str | Path, sequence: str | None = None, max_frames: int | None = None,
               dest: str | Path | None = None) -> tuple[Path, str | None]:
    """Zip an input ``egomotion run --data PATH`` reads without further flags, for an upload: ``(zip, sequence)``.

    A KITTI root: :func:`pack_sequence` of ``sequence`` (or the root's one sequence), which the upload names. A ROS
    bag (a ROS 2 bag folder, a ``.bag``, an ``.mcap``), a EuRoC folder (its ``mav0/cam0``, ``cam1`` and ground
    truth) or a stereo folder with its calibration file in it: its files as they are, under its own name, with
    ``sequence`` None (the server reads them as ``egomotion run`` does; ``max_frames`` is applied there). The input
    is opened here first, so that what the server would refuse is an ``InputError`` before anything is sent."""
    from egomotion.data.base import InputError
    from egomotion.data.inputs import input_kind, kitti_sequence_name, open_input

    path = Path(path)
    kind = input_kind(path)
    if kind == "kitti":
        if (path / "sequences").is_dir():
            root, name = path, kitti_sequence_name(path, sequence)
        elif sequence in (None, path.name):  # a sequence folder itself
            root, name = path.parent.parent, path.name
        else:
            raise InputError(f"{path} is the folder of sequence {path.name}, not of {sequence}")
        return pack_sequence(root, name, max_frames, dest), name
    open_input(path, sequence, ground_truth=False)  # refuses what is no input, or needs flags, in its own words
    files = [(f, (Path(path.name) / f.relative_to(path)).as_posix() if path.is_dir() else path.name)
             for f in _input_files(path, kind)]
    return _zip(files, dest, path.stem), None


# ---- the calls, described once -----------------------------------------------------------------------
@dataclass
class _Call:
    method: str
    path: str
    parse: Callable[[httpx.Response], Any]
    params: dict[str, Any] | None = None
    json: Any = None
    data: dict[str, str] | None = None
    files: dict[str, Any] | None = None
    headers: dict[str, str] = field(default_factory=dict)


def _options(options: JobOptions | Mapping[str, Any] | None) -> JobOptions:
    if options is None:
        return JobOptions()
    return options if isinstance(options, JobOptions) else JobOptions.model_validate(dict(options))


def _idem(key: str | None) -> dict[str, str]:
    return {"Idempotency-Key": key} if key else {}


def _job(r: httpx.Response) -> Job:
    return Job.model_validate(r.json())


class _ops:
    @staticmethod
    def submit_path(path: str, sequence: str | None, options, key: str | None) -> _Call:
        body = {"path": str(path), "options": _options(options).model_dump(mode="json")}
        if sequence is not None:  # a KITTI root's; none for any other input
            body["sequence"] = sequence
        return _Call("POST", "/v1/jobs", _job, json=body, headers=_idem(key))

    @staticmethod
    def submit_archive(handle, name: str, sequence: str | None, options, key: str | None) -> _Call:
        data = {"options": _options(options).model_dump_json()}
        if sequence:
            data["sequence"] = sequence
        return _Call("POST", "/v1/jobs", _job, data=data, files={"archive": (name, handle, "application/zip")},
                     headers=_idem(key))

    @staticmethod
    def get(job_id: str) -> _Call:
        return _Call("GET", f"/v1/jobs/{job_id}", _job)

    @staticmethod
    def list(state: str | None, limit: int, offset: int) -> _Call:
        params: dict[str, Any] = {"limit": limit, "offset": offset}
        if state:
            params["state"] = state
        return _Call("GET", "/v1/jobs", lambda r: JobList.model_validate(r.json()), params=params)

    @staticmethod
    def cancel(job_id: str) -> _Call:
        return _Call("DELETE", f"/v1/jobs/{job_id}", _job)

    @staticmethod
    def purge(job_id: str) -> _Call:
        return _Call("DELETE", f"/v1/jobs/{job_id}", lambda r: None, params={"purge": "true"})

    @staticmethod
    def motion(job_id: str) -> _Call:
        return _Call("GET", f"/v1/jobs/{job_id}/motion", lambda r: [MotionRow.model_validate(x) for x in r.json()],
                     params={"format": "json"})

    @staticmethod
    def metrics(job_id: str) -> _Call:
        return _Call("GET", f"/v1/jobs/{job_id}/metrics", lambda r: OdometryMetrics.model_validate(r.json()))

    @staticmethod
    def raw(path: str, params: dict[str, Any] | None = None) -> _Call:
        return _Call("GET", path, lambda r: r.content, params=params)


def result_files(job: Job) -> dict[str, tuple[str, dict[str, Any] | None]]:
    """Output file name -> (API path, query) to fetch it with: the files ``egomotion run`` writes (with
    ``--adapt-minutes``, ``adapt/model.ckpt`` and ``adapt/adapt.json`` too)."""
    base = f"/v1/jobs/{job.id}"
    sources: dict[str, tuple[str, dict[str, Any] | None]] = {}
    for name in (job.results.files if job.results else []):
        if name == "poses.txt":
            sources[name] = (f"{base}/poses", None)
        elif name in ("poses.tum", "run.mcap"):
            sources[name] = (f"{base}/{name}", None)
        elif name == "motion.csv":
            sources[name] = (f"{base}/motion", {"format": "csv"})
        elif name == "metrics.json":
            sources[name] = (f"{base}/metrics", None)
        elif name == "trajectory.png":
            sources[name] = (f"{base}/trajectory.png", None)
        elif name.startswith("inliers_") and name.endswith(".png") and name[8:-4].isdigit():
            sources[name] = (f"{base}/inliers/{int(name[8:-4])}.png", None)
        elif name in ("adapt/model.ckpt", "adapt/adapt.json"):  # an adapt-estimate job's, as run writes OUT/adapt
            sources[name] = (f"{base}/{name}", None)
    return sources


def _write_result(out: Path, name: str, data: bytes) -> Path:
    """One result file of :func:`result_files` written under ``out`` (``adapt/...`` in its own folder)."""
    path = out / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def parse_poses(text: str):
    """KITTI pose text -> ``(N, 4, 4)`` float64 array."""
    import numpy as np

    rows = [[float(v) for v in line.split()] for line in text.splitlines() if line.strip()]
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for pose, row in zip(poses, rows):
        pose[:3, :4] = np.asarray(row[-12:]).reshape(3, 4)
    return poses


def decode_depth_png(data: bytes):
    """A ``/depth/{frame}.png`` answer -> float32 metres (0 = invalid)."""
    import cv2
    import numpy as np

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.dtype != np.uint16:
        raise ValueError("not a 16-bit depth PNG")
    return image.astype(np.float32) / 256.0


class _SSE:
    """Incremental ``text/event-stream`` parser: feed lines, get ``(event, data)`` on blank lines."""

    def __init__(self) -> None:
        self.event, self.data = "message", []

    def feed(self, line: str) -> tuple[str, str] | None:
        line = line.rstrip("\r\n")
        if not line:
            if not self.data:
                return None
            out = (self.event, "\n".join(self.data))
            self.event, self.data = "message", []
            return out
        if line.startswith(":"):
            return None
        name, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "event":
            self.event = value
        elif name == "data":
            self.data.append(value)
        return None


class _Bar:
    """A tqdm progress bar over frames (nothing when disabled)."""

    def __init__(self, enabled: bool, job_id: str) -> None:
        self.bar = None
        if enabled:
            import sys

            from tqdm import tqdm

            self.bar = tqdm(total=None, unit="frame", desc=f"job {job_id[:8]}", file=sys.stderr)

    def update(self, event: JobEvent | Job) -> None:
        if self.bar is None:
            return
        if event.frames_total is not None and self.bar.total != event.frames_total:
            self.bar.total = event.frames_total
        self.bar.n = event.frames_done
        self.bar.set_postfix(state=event.state, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _settle(job: Job, raise_on_failure: bool) -> Job:
    if raise_on_failure and job.state != "succeeded":
        raise JobFailed(job)
    return job


@dataclass(frozen=True)
class _Fetch:
    """A ``wait`` step: read the job (answered with the ``Job``)."""


@dataclass(frozen=True)
class _Follow:
    """A ``wait`` step: follow the job's events until a final one or ``deadline`` (answered with whether one of
    those ended it; False: the stream ended first)."""

    deadline: float | None


@dataclass(frozen=True)
class _Pause:
    """A ``wait`` step: sleep ``seconds``."""

    seconds: float


_Step = _Fetch | _Follow | _Pause


def _stops_following(event: JobEvent, deadline: float | None) -> bool:
    """Whether following ends at ``event``: it is final, or the wait's time is up."""
    return event.state in TERMINAL_STATES or (deadline is not None and time.monotonic() > deadline)


def _wait_steps(job_id: str, timeout: float | None, raise_on_failure: bool,
                retry_s: float) -> Generator[_Step, Any, Job]:
    """``wait``'s rule, once for both clients: the steps it takes, each answered by the client that carries it out
    (or its exception thrown back in). Reconnects across server restarts and 5xx answers; a 4xx ends it."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while deadline is None or time.monotonic() < deadline:
        try:
            job = yield _Fetch()
            if job.state in TERMINAL_STATES:
                return _settle(job, raise_on_failure)
            if not (yield _Follow(deadline)):
                yield _Pause(min(retry_s, 0.2))  # the stream ended early: look again shortly
        except _RETRYABLE:
            yield _Pause(retry_s)  # the server is restarting: jobs survive it, so keep waiting
        except ApiError as exc:
            if exc.status < 500:
                raise
            yield _Pause(retry_s)
    raise TimeoutError(f"job {job_id} not finished after {timeout} s")


class _Waiting:
    """One ``wait`` in progress: :meth:`next_step` gives the step to carry out (None once the job is final, in
    :attr:`job`), :meth:`answer` or :meth:`fail` reports how it went; the rule's own errors (``JobFailed``, a 4xx
    ``ApiError``, ``TimeoutError``) come out of :meth:`next_step`."""

    def __init__(self, job_id: str, timeout: float | None, raise_on_failure: bool, retry_s: float) -> None:
        self._steps = _wait_steps(job_id, timeout, raise_on_failure, retry_s)
        self._answer: Any = None
        self._error: Exception | None = None
        self.job: Job | None = None

    def answer(self, value: Any) -> None:
        self._answer, self._error = value, None

    def fail(self, error: Exception) -> None:
        self._answer, self._error = None, error

    def next_step(self) -> _Step | None:
        try:
            if self._error is not None:
                return self._steps.throw(self._error)
            return self._steps.send(self._answer)
        except StopIteration as done:
            self.job = done.value
            return None


class _Common:
    def __init__(self, server: str | None, api_key: str | None, timeout: float) -> None:
        self.server = (server or os.environ.get(SERVER_ENV) or DEFAULT_SERVER).rstrip("/")
        key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
        self.headers = {"Authorization": f"Bearer {key}"} if key else {}
        self.timeout = timeout

    @staticmethod
    def _kwargs(call: _Call) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"params": call.params, "headers": call.headers}
        if call.json is not None:
            kwargs["json"] = call.json
        if call.files is not None:
            kwargs["files"], kwargs["data"] = call.files, call.data
        return kwargs


# ---- sync ---------------------------------------------------------------------------------------------
class EgomotionClient(_Common):
    """Synchronous client. ``server`` defaults to ``$EGOMOTION_SERVER`` or http://127.0.0.1:8000, ``api_key``
    to ``$EGOMOTION_API_KEY``."""

    def __init__(self, server: str | None = None, api_key: str | None = None, timeout: float = 120.0,
                 transport: httpx.BaseTransport | None = None) -> None:
        super().__init__(server, api_key, timeout)
        self.http = httpx.Client(base_url=self.server, headers=self.headers, timeout=timeout, transport=transport)

    def __enter__(self) -> "EgomotionClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def _call(self, call: _Call) -> Any:
        response = self.http.request(call.method, call.path, **self._kwargs(call))
        _raise_for_problem(response)
        return call.parse(response)

    # submit
    def submit_path(self, path: str, sequence: str | None = None,
                    options: JobOptions | Mapping[str, Any] | None = None, idempotency_key: str | None = None) -> Job:
        """A job on an input under the server's data root (``path`` relative to it): a KITTI root with its
        ``sequence`` (None where it holds one), a ROS bag, a EuRoC folder, a stereo folder with its calibration
        (``sequence`` None)."""
        return self._call(_ops.submit_path(path, sequence, options, idempotency_key))

    def submit_archive(self, archive: str | Path, sequence: str | None = None,
                       options: JobOptions | Mapping[str, Any] | None = None,
                       idempotency_key: str | None = None) -> Job:
        """Upload a zip or tar of a KITTI-layout sequence, or of a ROS bag, EuRoC folder or stereo folder as it is
        (``sequence`` None)."""
        with open(archive, "rb") as handle:
            return self._call(_ops.submit_archive(handle, Path(archive).name, sequence, options, idempotency_key))

    def submit_folder(self, root: str | Path, sequence: str | None = None,
                      options: JobOptions | Mapping[str, Any] | None = None, idempotency_key: str | None = None) -> Job:
        """Pack the input at ``root`` (:func:`pack_input`: of a KITTI root only ``sequences/SEQUENCE``'s frames
        ``max_frames`` keeps) and upload it."""
        opts = _options(options)
        packed, sequence = pack_input(root, sequence, opts.max_frames)
        try:
            return self.submit_archive(packed, sequence, opts, idempotency_key)
        finally:
            packed.unlink(missing_ok=True)

    # read and control
    def get_job(self, job_id: str) -> Job:
        return self._call(_ops.get(job_id))

    def list_jobs(self, state: str | None = None, limit: int = 20, offset: int = 0) -> JobList:
        return self._call(_ops.list(state, limit, offset))

    def cancel(self, job_id: str) -> Job:
        return self._call(_ops.cancel(job_id))

    def purge(self, job_id: str) -> None:
        """Delete a finished job with its inputs and results (``ApiError`` 409 while it is queued or running:
        :meth:`cancel` it first)."""
        self._call(_ops.purge(job_id))

    def events(self, job_id: str) -> Iterator[JobEvent]:
        """Progress events until the job is final or the server ends the stream."""
        parser = _SSE()
        with self.http.stream("GET", f"/v1/jobs/{job_id}/events", timeout=httpx.Timeout(self.timeout, read=60)) as r:
            if r.status_code >= 400:
                r.read()
                _raise_for_problem(r)
            for line in r.iter_lines():
                if (event := parser.feed(line)) is not None:
                    yield JobEvent.model_validate_json(event[1])

    def wait(self, job_id: str, progress: bool = False, timeout: float | None = None,
             raise_on_failure: bool = True, retry_s: float = 1.0) -> Job:
        """Follow the job (SSE; reconnects across server restarts) until it is final. ``JobFailed`` if it did
        not succeed (unless ``raise_on_failure=False``); ``TimeoutError`` after ``timeout`` seconds."""
        bar = _Bar(progress, job_id)

        def carry_out(step: _Step) -> Any:
            if isinstance(step, _Fetch):
                job = self.get_job(job_id)
                bar.update(job)
                return job
            if isinstance(step, _Follow):
                for event in self.events(job_id):
                    bar.update(event)
                    if _stops_following(event, step.deadline):
                        return True
                return False
            time.sleep(step.seconds)

        waiting = _Waiting(job_id, timeout, raise_on_failure, retry_s)
        try:
            while (step := waiting.next_step()) is not None:
                try:
                    waiting.answer(carry_out(step))
                except Exception as exc:  # noqa: BLE001 - the rule decides what ends the wait
                    waiting.fail(exc)
            return waiting.job
        finally:
            bar.close()

    # results
    def poses(self, job_id: str):
        """Poses as an ``(N, 4, 4)`` array (first = identity)."""
        return parse_poses(self._call(_ops.raw(f"/v1/jobs/{job_id}/poses")).decode())

    def motion(self, job_id: str) -> list[MotionRow]:
        return self._call(_ops.motion(job_id))

    def metrics(self, job_id: str) -> OdometryMetrics:
        return self._call(_ops.metrics(job_id))

    def inliers_png(self, job_id: str, frame: int) -> bytes:
        return self._call(_ops.raw(f"/v1/jobs/{job_id}/inliers/{frame}.png"))

    def depth(self, job_id: str, frame: int):
        """Depth of frame ``frame`` in metres (float32, 0 = invalid), at the processing size."""
        return decode_depth_png(self._call(_ops.raw(f"/v1/jobs/{job_id}/depth/{frame}.png")))

    def download_results(self, job_id: str, out_dir: str | Path) -> dict[str, Path]:
        """Write the files ``egomotion run`` writes (poses.txt, motion.csv, metrics.json, trajectory.png,
        inlier overlays; an adapt-estimate job's adapt/model.ckpt and adapt/adapt.json) into ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        written = {}
        for name, (path, params) in result_files(self.get_job(job_id)).items():
            written[name] = _write_result(out, name, self._call(_ops.raw(path, params)))
        return written


# ---- async --------------------------------------------------------------------------------------------
class AsyncEgomotionClient(_Common):
    """The same calls as :class:`EgomotionClient`, awaitable."""

    def __init__(self, server: str | None = None, api_key: str | None = None, timeout: float = 120.0,
                 transport: httpx.AsyncBaseTransport | None = None) -> None:
        super().__init__(server, api_key, timeout)
        self.http = httpx.AsyncClient(base_url=self.server, headers=self.headers, timeout=timeout,
                                      transport=transport)

    async def __aenter__(self) -> "AsyncEgomotionClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def close(self) -> None:
        await self.http.aclose()

    async def _call(self, call: _Call) -> Any:
        response = await self.http.request(call.method, call.path, **self._kwargs(call))
        _raise_for_problem(response)
        return call.parse(response)

    async def submit_path(self, path: str, sequence: str | None = None,
                          options: JobOptions | Mapping[str, Any] | None = None,
                          idempotency_key: str | None = None) -> Job:
        return await self._call(_ops.submit_path(path, sequence, options, idempotency_key))

    async def submit_archive(self, archive: str | Path, sequence: str | None = None,
                             options: JobOptions | Mapping[str, Any] | None = None,
                             idempotency_key: str | None = None) -> Job:
        data = Path(archive).read_bytes()  # httpx's async multipart needs bytes or an async stream
        return await self._call(_ops.submit_archive(data, Path(archive).name, sequence, options, idempotency_key))

    async def submit_folder(self, root: str | Path, sequence: str | None = None,
                            options: JobOptions | Mapping[str, Any] | None = None,
                            idempotency_key: str | None = None) -> Job:
        opts = _options(options)
        packed, sequence = await asyncio.to_thread(pack_input, root, sequence, opts.max_frames)
        try:
            return await self.submit_archive(packed, sequence, opts, idempotency_key)
        finally:
            packed.unlink(missing_ok=True)

    async def get_job(self, job_id: str) -> Job:
        return await self._call(_ops.get(job_id))

    async def list_jobs(self, state: str | None = None, limit: int = 20, offset: int = 0) -> JobList:
        return await self._call(_ops.list(state, limit, offset))

    async def cancel(self, job_id: str) -> Job:
        return await self._call(_ops.cancel(job_id))

    async def purge(self, job_id: str) -> None:
        """As :meth:`EgomotionClient.purge`."""
        await self._call(_ops.purge(job_id))

    async def events(self, job_id: str):
        parser = _SSE()
        async with self.http.stream("GET", f"/v1/jobs/{job_id}/events",
                                    timeout=httpx.Timeout(self.timeout, read=60)) as r:
            if r.status_code >= 400:
                await r.aread()
                _raise_for_problem(r)
            async for line in r.aiter_lines():
                if (event := parser.feed(line)) is not None:
                    yield JobEvent.model_validate_json(event[1])

    async def wait(self, job_id: str, progress: bool = False, timeout: float | None = None,
                   raise_on_failure: bool = True, retry_s: float = 1.0) -> Job:
        """As :meth:`EgomotionClient.wait`."""
        bar = _Bar(progress, job_id)

        async def carry_out(step: _Step) -> Any:
            if isinstance(step, _Fetch):
                job = await self.get_job(job_id)
                bar.update(job)
                return job
            if isinstance(step, _Follow):
                async for event in self.events(job_id):
                    bar.update(event)
                    if _stops_following(event, step.deadline):
                        return True
                return False
            await asyncio.sleep(step.seconds)

        waiting = _Waiting(job_id, timeout, raise_on_failure, retry_s)
        try:
            while (step := waiting.next_step()) is not None:
                try:
                    waiting.answer(await carry_out(step))
                except Exception as exc:  # noqa: BLE001 - the rule decides what ends the wait
                    waiting.fail(exc)
            return waiting.job
        finally:
            bar.close()

    async def poses(self, job_id: str):
        return parse_poses((await self._call(_ops.raw(f"/v1/jobs/{job_id}/poses"))).decode())

    async def motion(self, job_id: str) -> list[MotionRow]:
        return await self._call(_ops.motion(job_id))

    async def metrics(self, job_id: str) -> OdometryMetrics:
        return await self._call(_ops.metrics(job_id))

    async def inliers_png(self, job_id: str, frame: int) -> bytes:
        return await self._call(_ops.raw(f"/v1/jobs/{job_id}/inliers/{frame}.png"))

    async def depth(self, job_id: str, frame: int):
        return decode_depth_png(await self._call(_ops.raw(f"/v1/jobs/{job_id}/depth/{frame}.png")))

    async def download_results(self, job_id: str, out_dir: str | Path) -> dict[str, Path]:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        written = {}
        for name, (path, params) in result_files(await self.get_job(job_id)).items():
            written[name] = _write_result(out, name, await self._call(_ops.raw(path, params)))
        return written


__all__ = ["ApiError", "AsyncEgomotionClient", "EgomotionClient", "JobFailed", "pack_input", "pack_sequence",
           "parse_poses", "decode_depth_png", "result_files"]
