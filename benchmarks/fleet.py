"""Fleet benchmark: many simulated vehicles at a fixed rate through one router and W worker processes; what each
frame's answer was, how late the answered ones came, and that no frame is lost silently.

    python -m benchmarks.fleet --vehicles 1,4,8 --workers 2 --rate 10 --frames 40 --size 448x128 [--json FILE]
        [--frontend classical|learned] [--batch-size B --batch-wait-ms T] [--max-age-ms MS]
    python -m benchmarks.fleet --soak 180 --vehicles 4 --workers 1 --rate 50 --size 448x128   # memory under overload

On loopback: an embedded router (``egomotion.transport.start_router``), W ``egomotion worker`` subprocesses, and the
vehicles in this process, each a ``FramePublisher`` of the SDK on one shared session, streaming the bundled KITTI
clip (egomotion/sample/kitti, 51 frames, back and forth) from its own start offset under its own id, at ``--rate``
Hz, the vehicles' capture instants spread evenly over one period. Each frame is encoded by the SDK before the row
starts, stamped with its scheduled capture time, and published at that time: a real vehicle encodes on its own CPU,
so the simulated ones must not take the workers' cores. One ``ResultSubscriber`` of all vehicles takes the answers.

A row per vehicle count (fresh vehicle ids): ``sent``; ``answered`` (a pose: ``ok``, or ``no_estimate`` at a
vehicle's first frame); ``dropped`` (an explicit answer without a pose the vehicle sees: ``stale``, ``overloaded``,
``refused``, or ``skipped``); ``errors``; ``silent_loss`` = sent - answered - dropped - errors, the frames with no
answer within ``--timeout`` s after the last one was sent (the benchmark waits for each one's answer or that
timeout); ``p50_ms`` / ``p99_ms``, capture to answer of the answered frames; each vehicle's and each worker's share
of the answers. Printed, and with ``--json`` written under ``"rows"``.

``--soak S``: instead of the rows, the vehicles stream for S seconds (raw images, the cheapest to make) and every
10 s the resident memory (RSS) of each worker process, its backlog and the answers so far are printed (and kept
under ``"soak"``): the figure for "no memory growth under overload". A simulation on one machine: the vehicles,
router and workers share its cores (the machine is named in the output; say it was shared when quoting).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.common import REPO, format_table, machine_description, write_json

ANSWERED = ("ok", "no_estimate")
DROPPED = ("stale", "overloaded", "refused", "skipped")


@dataclass
class Answer:
    status: str
    received: float  # this process's clock (the vehicles'), UNIX seconds
    worker: str
    late_ms: float | None


@dataclass
class Ledger:
    """Every answer the vehicles received, by (vehicle, seq); a second answer to a frame is counted apart."""

    answers: dict[tuple[str, int], Answer] = field(default_factory=dict)
    duplicates: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, result) -> None:
        if result.seq is None:
            return
        key = (result.vehicle_id, result.seq)
        with self.lock:
            if key in self.answers:
                self.duplicates += 1
                return
            self.answers[key] = Answer(result.status, result.received_time, result.header.worker_id,
                                       result.header.late_ms)


def clip(size: str):
    """The bundled clip at the sent size: (camera of the sent images, [(left, right)], payload size label)."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.data.sample import SAMPLE_SEQUENCE, sample_root
    from egomotion.estimator_options import parse_size
    from egomotion.images import resize

    sequence = open_kitti_sequence(sample_root(), SAMPLE_SEQUENCE)
    send = parse_size(size)
    frames = [sequence.frame(i) for i in range(len(sequence))]
    if send is None:
        return sequence.camera, [(f.left, f.right) for f in frames]
    return sequence.camera.scaled(*send), [(resize(f.left, *send), resize(f.right, *send)) for f in frames]


def clip_index(position: int, length: int) -> int:
    """Frame ``position`` of a drive back and forth through a clip of ``length`` frames (no jump at its end)."""
    period = 2 * (length - 1)
    p = position % period
    return p if p < length else period - p


def start_workers(endpoint: str, count: int, args) -> list[subprocess.Popen]:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1",
               EGOMOTION_MAX_AGE_MS=str(args.max_age_ms), EGOMOTION_BATCH_SIZE=str(args.batch_size),
               EGOMOTION_BATCH_WAIT_MS=str(args.batch_wait_ms))
    command = [sys.executable, "-m", "egomotion", "worker", "--connect", endpoint, "--size", args.size,
               "--frontend", args.frontend, "--connect-wait", "20"]
    return [subprocess.Popen([*command, "--worker-id", f"fleet-w{i}"], cwd=REPO, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in range(count)]


def wait_for_workers(session, count: int, timeout: float = 180.0) -> list[str]:
    from clients.stream import list_workers

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ids = [s["worker_id"] for s in list_workers(session) if s.get("healthy")]
        if len(ids) >= count:
            return ids
        time.sleep(0.5)
    raise RuntimeError(f"fewer than {count} workers came up within {timeout:g} s")


def vehicles_for(prefix: str, count: int) -> list[str]:
    return [f"{prefix}-{k}" for k in range(count)]


def publishers(session, ids: list[str], camera, settings, encoding: str | None = None) -> dict:
    from clients.stream import FramePublisher

    pubs = {v: FramePublisher(v, camera, settings, session, encoding=encoding) for v in ids}
    for pub in pubs.values():
        pub.wait_for_worker(60)
    return pubs


def warm_up(session, workers: list[str], camera, images, settings, ledger: Ledger) -> None:
    """A few lockstep frames through each worker: a fresh worker's first estimates pay one-off costs."""
    from worker.sharding import owner

    names, k = {}, 0
    while len(names) < len(workers):
        vehicle = f"fleet-warm-{k}"
        names.setdefault(owner(vehicle, workers), vehicle)
        k += 1
    pubs = publishers(session, list(names.values()), camera, settings)
    for i in range(3):
        for vehicle, pub in pubs.items():
            seq = pub.send(*images[i])
            deadline = time.monotonic() + 120
            while (vehicle, seq) not in ledger.answers and time.monotonic() < deadline:
                time.sleep(0.01)
    for pub in pubs.values():
        pub.close()


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used, from /proc (0 when it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stream_row(session, count: int, camera, images, args, settings, ledger: Ledger, workers: list[str],
               pids: dict[str, int]) -> dict:
    """One row: ``count`` vehicles, ``args.frames`` frames each at ``args.rate`` Hz. ``pids``: each worker's
    process, whose CPU time the row measures (frames per CPU second: the capacity of a core, on a shared one)."""
    from egomotion.protocol import encode_frame
    from worker.sharding import owner

    ids = vehicles_for(f"fleet-{count}v", count)
    pubs = publishers(session, ids, camera, settings)
    period = 1.0 / args.rate
    length = len(images)
    schedule = []  # (send time offset, vehicle, payload)
    for k, vehicle in enumerate(ids):
        offset = k * length // count  # each vehicle's own start in the shared clip
        for i in range(args.frames):
            schedule.append((i * period + k * period / count, vehicle, clip_index(offset + i, length)))
    schedule.sort()
    t0 = time.perf_counter()
    encode_frame("fleet-probe", 0, *images[0], camera=camera)
    start = time.time() + 0.5 + 2.0 * len(schedule) * (time.perf_counter() - t0)  # after the encoding below
    encoded = [(start + t, vehicle, pubs[vehicle].encode(*images[index], capture_time=start + t))
               for t, vehicle, index in schedule]
    wait = start - time.time()
    if wait < 0:
        raise RuntimeError("encoding the row's frames took longer than planned")
    time.sleep(wait)
    cpu_before = {w: cpu_s(pid) for w, pid in pids.items()}
    late_sends = 0
    for when, vehicle, (seq, payload) in encoded:
        delay = when - time.time()
        if delay > 0:
            time.sleep(delay)
        elif delay < -period:
            late_sends += 1
        pubs[vehicle].publish(payload)
    last_sent = time.time()
    keys = [(vehicle, seq) for _, vehicle, (seq, _) in encoded]
    deadline = last_sent + args.timeout
    while time.time() < deadline and any(k not in ledger.answers for k in keys):
        time.sleep(0.05)
    cpu = {w: cpu_s(pid) - cpu_before[w] for w, pid in pids.items()}
    for pub in pubs.values():
        pub.close()
    captures = {(vehicle, seq): when for when, vehicle, (seq, _) in encoded}
    answers = {k: ledger.answers.get(k) for k in keys}
    statuses = [a.status for a in answers.values() if a is not None]
    answered = [k for k, a in answers.items() if a is not None and a.status in ANSWERED]
    latencies = [(answers[k].received - captures[k]) * 1e3 for k in answered]
    dropped = sum(s in DROPPED for s in statuses)
    errors = statuses.count("error")
    per_vehicle = {v: sum(1 for k in answered if k[0] == v) for v in ids}
    per_worker: dict[str, int] = {}
    for k in answered:
        per_worker[answers[k].worker] = per_worker.get(answers[k].worker, 0) + 1
    stale_late = [a.late_ms for a in answers.values() if a is not None and a.late_ms is not None]
    sent = len(keys)
    return {
        "vehicles": count, "workers": len(workers), "sent": sent, "answered": len(answered), "dropped": dropped,
        "errors": errors, "silent_loss": sent - len(answered) - dropped - errors,
        "by_status": {s: statuses.count(s) for s in sorted(set(statuses))},
        "p50_ms": float(np.percentile(latencies, 50)) if latencies else None,
        "p99_ms": float(np.percentile(latencies, 99)) if latencies else None,
        "max_ms": float(max(latencies)) if latencies else None,
        "answered_per_s": len(answered) / max(1e-9, last_sent - start + period),
        "vehicle_share": {v: round(n / max(1, len(answered)), 4) for v, n in per_vehicle.items()},
        "vehicles_per_worker": {w: sum(owner(v, workers) == w for v in ids) for w in sorted(workers)},
        "worker_share": {w: round(n / max(1, len(answered)), 4) for w, n in sorted(per_worker.items())},
        "worker_cpu_s": {w: round(c, 2) for w, c in cpu.items()},
        # frames answered (with a pose) per CPU second of the workers that answered them: a core's capacity
        "answered_per_cpu_s": len(answered) / max(1e-9, sum(cpu.values())),
        "stale_late_ms_p50": float(np.percentile(stale_late, 50)) if stale_late else None,
        "late_sends": late_sends, "duplicate_answers": ledger.duplicates,
        "payload_bytes_mean": float(np.mean([len(p) for _, _, (_, p) in encoded])),
    }


def rss_mb(pid: int) -> float | None:
    """Resident memory of process ``pid`` (MiB), from /proc (None when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def soak(session, count: int, camera, images, args, settings, ledger: Ledger, procs, workers) -> dict:
    """``count`` vehicles streaming raw frames at ``args.rate`` Hz for ``args.soak`` s; RSS every 10 s."""
    from clients.stream import list_workers

    ids = vehicles_for("fleet-soak", count)
    pubs = publishers(session, ids, camera, settings, encoding="raw")
    stop = threading.Event()
    sent = [0]

    def stream() -> None:
        started, i = time.time(), 0
        while not stop.is_set():
            delay = started + i / args.rate - time.time()
            if delay > 0:
                time.sleep(delay)
            for k, vehicle in enumerate(ids):
                pubs[vehicle].send(*images[clip_index(i + k * 7, len(images))], capture_time=time.time())
                sent[0] += 1
            i += 1

    thread = threading.Thread(target=stream, daemon=True)
    samples = []
    started = time.time()
    thread.start()
    try:
        while True:
            elapsed = time.time() - started
            statuses = {s["worker_id"]: s for s in list_workers(session)}
            with ledger.lock:
                counted = [a.status for (v, _), a in ledger.answers.items() if v.startswith("fleet-soak")]
            sample = {"t_s": round(elapsed, 1), "sent": sent[0],
                      "answered": sum(s in ANSWERED for s in counted), "dropped": sum(s in DROPPED for s in counted),
                      "rss_mb": {w: rss_mb(p.pid) for w, p in zip(workers, procs)},
                      "backlog": {w: statuses.get(w, {}).get("pending_frames") for w in workers}}
            samples.append(sample)
            print(f"[soak] t={sample['t_s']:6.1f} s sent {sample['sent']:6d} answered {sample['answered']:5d} "
                  f"dropped {sample['dropped']:6d} RSS MiB " +
                  ", ".join(f"{w} {m:.1f}" for w, m in sample["rss_mb"].items() if m is not None) +
                  f" backlog {sample['backlog']}", flush=True)
            if elapsed >= args.soak:
                break
            time.sleep(min(10.0, args.soak - elapsed + 0.01))
    finally:
        stop.set()
        thread.join(10)
        for pub in pubs.values():
            pub.close()
    deadline = time.time() + args.timeout  # then every frame's answer, or the timeout: the silent loss
    while time.time() < deadline:
        with ledger.lock:
            heard = sum(1 for v, _ in ledger.answers if v.startswith("fleet-soak"))
        if heard >= sent[0]:
            break
        time.sleep(0.2)
    span = samples[-1]["t_s"] - samples[0]["t_s"] if len(samples) > 1 else 0.0
    answered_rate = samples[-1]["answered"] / max(1e-9, span)
    return {"seconds": args.soak, "vehicles": count, "rate_hz": args.rate, "offered_per_s": count * args.rate,
            "answered_per_s": answered_rate,
            "overload_factor": count * args.rate / answered_rate if answered_rate else None,
            "sent": sent[0], "silent_loss": sent[0] - heard, "samples": samples}


def run(argv: list[str] | None = None) -> int:
    from clients.stream import ResultSubscriber
    from egomotion.settings.streaming import StreamSettings
    from egomotion.transport import open_session, start_router

    from benchmarks.stream import _free_endpoint

    parser = argparse.ArgumentParser(prog="python -m benchmarks.fleet", description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", default="1,4,8", help="comma list of vehicle counts, one row each")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--rate", type=float, default=10.0, help="frames per second per vehicle (default 10)")
    parser.add_argument("--frames", type=int, default=40, help="frames per vehicle per row (default 40)")
    parser.add_argument("--size", default="448x128", help="sent and processed size: WIDTHxHEIGHT or native")
    parser.add_argument("--frontend", default="classical", choices=["classical", "learned"])
    parser.add_argument("--max-age-ms", type=float, default=500.0, help="the workers' max_age_ms (default 500)")
    parser.add_argument("--batch-size", type=int, default=1, help="the workers' batch_size (learned front end)")
    parser.add_argument("--batch-wait-ms", type=float, default=5.0, help="the workers' batch_wait_ms")
    parser.add_argument("--timeout", type=float, default=30.0, help="s to wait for answers after the last frame")
    parser.add_argument("--soak", type=float, default=0.0, help="instead of rows: stream this many seconds, RSS")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    counts = [int(v) for v in args.vehicles.split(",") if v.strip()]

    camera, images = clip(args.size)
    endpoint = _free_endpoint()
    settings = StreamSettings(zenoh_connect=[endpoint], worker_wait_s=60)
    report: dict = {"machine": machine_description(), "load_average_start": os.getloadavg(), "size": args.size,
                    "frontend": args.frontend, "rate_hz": args.rate, "frames": args.frames,
                    "max_age_ms": args.max_age_ms, "batch_size": args.batch_size, "rows": []}
    ledger = Ledger()
    with start_router(endpoint):
        procs = start_workers(endpoint, args.workers, args)
        session = open_session(settings)
        subscriber = ResultSubscriber("*", settings, session, callback=ledger.add, buffer=1)
        try:
            workers = wait_for_workers(session, args.workers)
            warm_up(session, workers, camera, images, settings, ledger)
            if args.soak:
                report["soak"] = soak(session, counts[-1], camera, images, args, settings, ledger, procs, workers)
                print(f"[soak] {report['soak']['sent']} frames sent, silent loss {report['soak']['silent_loss']}")
            else:
                for count in counts:
                    print(f"[fleet] {count} vehicle(s) x {args.frames} frames at {args.rate:g} Hz ...",
                          file=sys.stderr, flush=True)
                    report["rows"].append(stream_row(session, count, camera, images, args, settings, ledger,
                                                     workers, {f"fleet-w{i}": p.pid for i, p in enumerate(procs)}))
                    time.sleep(1.0)  # the workers' queues empty between rows
        finally:
            subscriber.close()
            session.close()
            for proc in procs:
                proc.terminate()
            for proc in procs:
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    proc.kill()
    report["load_average_end"] = os.getloadavg()
    print(f"machine: {report['machine']} (shared); load average at start {report['load_average_start']}, "
          f"at end {report['load_average_end']}")
    if report["rows"]:
        print(format_table(
            ["vehicles", "workers", "sent", "answered", "dropped", "errors", "silent loss", "p50 ms", "p99 ms",
             "answered/s", "per CPU s", "vehicles per worker", "vehicle shares"],
            [[r["vehicles"], r["workers"], r["sent"], r["answered"], r["dropped"], r["errors"], r["silent_loss"],
              r["p50_ms"], r["p99_ms"], r["answered_per_s"], r["answered_per_cpu_s"],
              "/".join(str(n) for n in r["vehicles_per_worker"].values()),
              " ".join(f"{s:.2f}" for s in r["vehicle_share"].values())] for r in report["rows"]]))
    if args.json:
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(run())
