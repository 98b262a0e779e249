"""The batch service against the offline pipeline, on the bundled KITTI 06 sample.

    python -m benchmarks.service [--frames 20] [--repeats 3] [--concurrent 4] [--concurrency 2] [--job-only]

* one job through the API (``python -m service`` on loopback, SQLite, the SDK: submit, SSE wait) versus
  ``run_sequence`` with the same Estimator in this process, interleaved; the ratio is the service's cost
  (HTTP, database, per-frame mask/depth files, process hop). Path jobs and uploads (zip + safe extraction).
* the job itself (its ``run_s``: its process, the estimation, every frame's mask and depth saved, the files)
  against ``egomotion run --processes 1`` on the same clip (the target: within 10 %), alternated, each run
  after a pause so that neither meets the other's leftovers (the next job's process warming up); the ratio
  is the median of the per-round ratios. ``egomotion run`` runs twice a round: in this process, its imports
  and first frames already paid (the strict baseline), and as the command a user types (a new process).
* N jobs submitted at once to a server running ``--concurrency`` jobs in parallel: makespan and throughput.

Times are wall-clock seconds; on a shared machine they are noisy (the load average is printed first):
compare medians.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

from benchmarks.common import REPO, format_table, machine_description

SAMPLE = REPO / "egomotion" / "sample"
KEY = "benchmark-key"
SETTLE_S = 1.5  # pause before each timed run of the job row: the previous run's leftovers finish first


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Server:
    def __init__(self, state: Path, concurrency: int) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "EGOMOTION_API_KEYS": KEY, "EGOMOTION_DATA_ROOT": str(SAMPLE),
               "EGOMOTION_LOG_LEVEL": "WARNING",
               "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
        self.log = open(state / "service.log", "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "service", "--port", str(self.port), "--state-dir",
                                      str(state), "--concurrency", str(concurrency)], cwd=REPO, env=env,
                                     stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited: see {state / 'service.log'}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("service did not become ready")

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


def _offline(frames: int, out: Path) -> float:
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.pipeline import run_sequence
    from egomotion.settings.service import ServiceSettings
    from egomotion.protocol.jobs import JobOptions
    from service.runner import build_estimator

    started = time.perf_counter()
    sequence = open_kitti_sequence(SAMPLE / "kitti", "06").truncated(frames)
    estimator = build_estimator(JobOptions(max_frames=frames), ServiceSettings())
    run_sequence(sequence, estimator, out)
    return time.perf_counter() - started


def _cli_args(frames: int, out: Path) -> list[str]:
    return ["run", "--data", str(SAMPLE / "kitti"), "--sequence", "06", "--max-frames", str(frames),
            "--processes", "1", "--out", str(out), "--quiet"]


def _cli_run(frames: int, out: Path) -> float:
    """``egomotion run --processes 1`` on the clip, in this process (imports already paid), in seconds."""
    from egomotion.cli import main as egomotion_main

    started = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        assert egomotion_main(_cli_args(frames, out)) == 0
    return time.perf_counter() - started


def _cli_command(frames: int, out: Path) -> float:
    """``egomotion run --processes 1`` on the clip as a new process (its start-up and imports included)."""
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import sys; from egomotion.cli import main; sys.exit(main())",
                    *_cli_args(frames, out)], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": os.pathsep.join(
                       [str(REPO), os.environ.get("PYTHONPATH", "")])})
    return time.perf_counter() - started


def _job_row(client, frames: int, repeats: int, tmp: Path) -> str:
    """The job row: a service job's ``run_s`` against ``egomotion run --processes 1``, frames saved."""
    names = ("egomotion run --processes 1", "egomotion run (new process)", "service job run_s")
    runs: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):  # alternated: load drifts hit every variant alike
        time.sleep(SETTLE_S)
        runs[names[0]].append(_cli_run(frames, tmp / f"cli{r}"))
        time.sleep(SETTLE_S)
        runs[names[1]].append(_cli_command(frames, tmp / f"cmd{r}"))
        time.sleep(SETTLE_S)
        _job_run_s.clear()
        _api(client, frames, upload=False)
        runs[names[2]].append(_job_run_s[0])
    base = runs[names[0]]
    pairs = frames - 1
    return format_table(["same clip, frames saved", "median s", "min s", "frames/s", "x egomotion run (median)"],
                        [[name, statistics.median(v), min(v), pairs / statistics.median(v),
                          statistics.median([a / b for a, b in zip(v, base)])] for name, v in runs.items()])


_job_run_s: list[float] = []  # the server's own run_s of each path job timed by _api


def _api(client, frames: int, upload: bool) -> float:
    started = time.perf_counter()
    if upload:
        job = client.submit_folder(SAMPLE / "kitti", "06", {"max_frames": frames})
    else:
        job = client.submit_path("kitti", "06", {"max_frames": frames})
    done = client.wait(job.id, timeout=1800)
    if not upload:
        _job_run_s.append(done.timings.run_s)
    return time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames per job (max 51)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--concurrent", type=int, default=4, help="jobs submitted at once")
    parser.add_argument("--concurrency", type=int, default=2, help="jobs the server runs in parallel")
    parser.add_argument("--job-only", action="store_true", help="only the job row (a job against "
                                                                  "egomotion run)")
    args = parser.parse_args(argv)

    from clients.http import EgomotionClient

    print(f"machine: {machine_description()}; load average {os.getloadavg()[0]:.1f}")
    print(f"KITTI 06 sample, {args.frames} frames per job, classical front end, 448x128, 100 hypotheses")
    with tempfile.TemporaryDirectory() as tmp:
        server = _Server(Path(tmp), args.concurrency)
        try:
            with EgomotionClient(server.url, api_key=KEY, timeout=600) as client:
                _api(client, 3, upload=False)  # warm up the server's imports and caches
                _offline(3, Path(tmp) / "warm")
                _cli_run(3, Path(tmp) / "warm-cli")
                if args.job_only:
                    print(_job_row(client, args.frames, args.repeats, Path(tmp)))
                    return 0
                times: dict[str, list[float]] = {"offline": [], "api (path)": [], "api (upload)": []}
                for r in range(args.repeats):  # interleaved: load drifts hit every variant alike
                    times["offline"].append(_offline(args.frames, Path(tmp) / f"offline{r}"))
                    times["api (path)"].append(_api(client, args.frames, upload=False))
                    times["api (upload)"].append(_api(client, args.frames, upload=True))
                base = statistics.median(times["offline"])
                pairs = args.frames - 1
                rows = [[name, statistics.median(v), min(v), pairs / statistics.median(v),
                         statistics.median(v) / base] for name, v in times.items()]
                print(format_table(["one job", "median s", "min s", "frames/s", "x offline"], rows))

                print(_job_row(client, args.frames, args.repeats, Path(tmp)))

                started = time.perf_counter()
                with ThreadPoolExecutor(args.concurrent) as pool:
                    list(pool.map(lambda _: _api(client, args.frames, upload=False), range(args.concurrent)))
                makespan = time.perf_counter() - started
                single = statistics.median(times["api (path)"])
                print(format_table(
                    [f"{args.concurrent} jobs at once", "makespan s", "frames/s", "x one job's time"],
                    [[f"server concurrency {args.concurrency}", makespan, args.concurrent * pairs / makespan,
                      makespan / single]]))
        finally:
            server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
