"""Ray executor: a long sequence split into overlapping chunks, each estimated by a Ray actor holding an
Estimator, and the chunk trajectories stitched into one.

Chunks share ``overlap`` frames. Every frame pair inside an overlap is estimated by both neighbours; the
stitched trajectory takes the earlier chunk's motion before the middle of the overlap and the later chunk's
after it (with the motion prior, chunks start where its chain restarts, every 8 frames, and each chunk's
motions are used up to the next chunk's start: then they are a local run's), then chains the relative
motions, which is the same as aligning each chunk's trajectory to the previous one at a shared frame. With the
windowed refinement the overlap grows to what the window needs (``estimate_on_ray``), so that the pairs each chunk
owns have their whole windows. The pipeline then writes the files exactly as ``egomotion run`` does (the
stitched motions are written by ``egomotion.pipeline.write_results``, as a local run's are).

Actors read the frames themselves (each reopens the job's input, :class:`service.job_input.JobInput`), so the
data (upload folder or data root) must be visible at the same path on every Ray node (one machine, or a shared
filesystem). The Estimator is the CLI's: each actor builds it from the job's ``EstimatorOptions`` (sent as
``model_dump()``).
"""
from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

from egomotion.chunks import Chunk, pair_owners, plan_chunks, plan_chunks_at  # noqa: F401  (Chunk: re-exported)
from egomotion.settings.service import ServiceSettings

if TYPE_CHECKING:
    from egomotion.estimator_options import EstimatorOptions

    from .job_input import JobInput

log = logging.getLogger(__name__)
_connect_lock = threading.Lock()
_actor_class = None
_started_local = False  # this process started the local Ray instance (and so stops it)


def _project_root() -> str:
    import egomotion

    return str(Path(egomotion.__file__).resolve().parent.parent)


def connect(settings: ServiceSettings) -> None:
    """Join the Ray cluster at ``settings.ray_address``, or start a local Ray instance (once a process)."""
    # Ray's C++ failure handler would catch the server's SIGTERM and make ray.shutdown() abort the process
    # mid-shutdown; uvicorn's own handler must see it (jobs go back to the queue). Read when ray is imported.
    os.environ.setdefault("RAY_DISABLE_FAILURE_SIGNAL_HANDLER", "1")
    import ray

    global _started_local
    with _connect_lock:
        if ray.is_initialized():
            return
        # Workers import egomotion from the same checkout as this process (a local instance); a real cluster
        # has the package installed (docker image) and this PYTHONPATH entry is harmless there.
        path = os.pathsep.join(p for p in (_project_root(), os.environ.get("PYTHONPATH", "")) if p)
        common = dict(ignore_reinit_error=True, log_to_driver=False, runtime_env={"env_vars": {"PYTHONPATH": path}})
        if settings.ray_address:
            ray.init(address=settings.ray_address, **common)
        else:
            ray.init(num_cpus=max(settings.ray_actors, 1), include_dashboard=False,
                     object_store_memory=256 * 1024 * 1024, **common)
            _started_local = True
        log.info("Ray connected: %s", ray.cluster_resources())


def _children(pids: set[int]) -> set[int]:
    """Every live descendant of ``pids`` (Linux /proc; empty elsewhere)."""
    found: set[int] = set()
    frontier = set(pids)
    try:
        table = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    stat = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
                    table[int(entry)] = int(stat[1])
                except (OSError, IndexError, ValueError):
                    continue
    except OSError:
        return found
    while frontier:
        frontier = {pid for pid, parent in table.items() if parent in frontier and pid not in found}
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    except (OSError, IndexError):
        return False


def disconnect() -> None:
    """Leave the cluster; a local Ray instance this process started is stopped, with every process it ran
    (some Ray versions leave their agent processes behind after ``ray.shutdown``)."""
    import signal

    import ray

    global _started_local
    with _connect_lock:
        if not ray.is_initialized():
            return
        spawned: set[int] = set()
        if _started_local:
            node = getattr(ray._private.worker, "_global_node", None)
            roots = {info.process.pid for infos in getattr(node, "all_processes", {}).values() for info in infos
                     if getattr(info, "process", None) is not None}
            spawned = roots | _children(roots)
        ray.shutdown()
        _started_local = False
        log.info("Ray disconnected; waiting for %d local Ray processes to end", len(spawned))
        deadline = time.monotonic() + 2.0
        while spawned and time.monotonic() < deadline and any(_alive(p) for p in spawned):
            time.sleep(0.2)
        for sig in (signal.SIGTERM, signal.SIGKILL):
            left = [p for p in spawned if _alive(p)]
            for pid in left:
                try:
                    os.kill(pid, sig)
                except OSError:
                    pass
            if left:
                time.sleep(1.0)


def _actor():
    """The actor class, defined on first use so importing this module does not need Ray."""
    global _actor_class
    if _actor_class is None:
        import ray

        @ray.remote(num_cpus=1)
        class EstimatorActor:
            """Holds one Estimator (built once) and estimates chunks of a sequence with it."""

            def __init__(self, estimator_options: dict) -> None:
                from egomotion.estimator_options import EstimatorOptions

                self.estimator = EstimatorOptions.from_fields(estimator_options).build()

            def run_chunk(self, source: dict, start: int, stop: int) -> list:
                from egomotion.odometry import estimate_sequence, warm_start_position

                from service.job_input import JobInput

                # opened as the driver opened it: its confinement, frame bound and unreadable-frame policy
                whole = JobInput(**source).open(ground_truth=False)
                # a restart that falls back on the previous motion in a local run: from where that motion's chain began
                begin = warm_start_position(whole, self.estimator, start)
                window = whole.window(begin, stop)
                # one pair at a time on the actor's one CPU, motion priors as in a local run
                return estimate_sequence(window, self.estimator, overlap=False, read_ahead=False)[start - begin:]

        _actor_class = EstimatorActor
    return _actor_class


def estimate_on_ray(sequence, source: "JobInput", estimator_options: "EstimatorOptions", *, actors: int,
                    chunk_frames: int,
                    overlap: int, progress: Callable | None = None,
                    should_cancel: Callable[[], bool] | None = None,
                    on_motion: Callable | None = None, keep_maps: Callable[[int], bool] | None = None,
                    ) -> tuple[list, dict]:
    """All frame-pair motions of ``sequence`` (``source`` opened, and truncated) from Ray actors, each reopening
    ``source`` itself, stitched. Returns ``(motions, report)``;
    the report gives the chunks and how far the two estimates of shared pairs differ (translation, m).

    ``on_motion(position, motion)`` sees each stitched motion whole once, as its chunk arrives (chunks finish in
    any order); then the motion keeps its per-pixel maps only where ``keep_maps(position)`` (None: everywhere),
    so the driver holds the maps of the chunks in flight, not of the whole sequence."""
    import numpy as np
    import ray

    from egomotion.odometry import Cancelled, prior_chain_starts

    aligned = estimator_options.uses_motion_prior
    window = estimator_options.window if estimator_options.window > 1 and not estimator_options.linear_only else 0
    if window:
        # the windowed refinement: a pair's final pose needs the window - 1 pairs after it, so a chunk reaches that
        # far past the last pair it owns (the next chunk's start, or the middle of the overlap)
        overlap = max(overlap, min(window if aligned else 2 * window - 1, chunk_frames - 2))
    if aligned:  # chunks start where the chain of motion priors restarts: a local run's motions, exactly
        chunks = plan_chunks_at(len(sequence), chunk_frames, overlap, prior_chain_starts(sequence.frame_indices))
    else:
        chunks = plan_chunks(len(sequence), chunk_frames, overlap)
    owners = pair_owners(chunks, at_start=aligned)
    total = len(sequence) - 1
    pool = [_actor().remote(estimator_options.model_dump()) for _ in range(min(actors, len(chunks)))]
    results: dict[int, list] = {}
    pending: dict = {}
    todo = list(range(len(chunks)))[::-1]
    done_pairs = 0
    try:
        idle = list(pool)
        while todo or pending:
            while idle and todo:
                k, actor = todo.pop(), idle.pop()
                ref = actor.run_chunk.remote(source.as_dict(), chunks[k].start, chunks[k].stop)
                pending[ref] = (k, actor)
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            if should_cancel is not None and should_cancel():
                raise Cancelled()
            for ref in ready:
                k, actor = pending.pop(ref)
                results[k] = ray.get(ref)
                idle.append(actor)
                for j, motion in enumerate(results[k]):
                    position = chunks[k].start + j
                    if on_motion is not None and owners[position] == k:
                        on_motion(position, motion)
                    if keep_maps is not None and not (owners[position] == k and keep_maps(position)):
                        results[k][j] = motion.without_maps()  # its pose is all the stitching needs
                owned = sum(1 for o in owners if o == k)
                done_pairs += owned
                if progress is not None and results[k]:
                    progress(done_pairs, total, results[k][-1])
    finally:
        for actor in pool:
            ray.kill(actor)

    motions, gaps = [], []
    for pair, k in enumerate(owners):
        motions.append(results[k][pair - chunks[k].start])
    for k in range(len(chunks) - 1):  # shared pairs: how well neighbouring chunks agree
        for pair in range(chunks[k + 1].start, chunks[k].stop - 1):
            a, b = results[k][pair - chunks[k].start], results[k + 1][pair - chunks[k + 1].start]
            gaps.append(float(np.linalg.norm(a.pose[:3, 3] - b.pose[:3, 3])))
    report = {"chunks": [[c.start, c.stop] for c in chunks], "actors": len(pool),
              "overlap_max_translation_gap_m": max(gaps) if gaps else None}
    return motions, report


def run_sequence_on_ray(sequence, source: "JobInput", estimator_options: "EstimatorOptions", out_dir: str | Path, *,
                        lengths: Sequence[float], settings: ServiceSettings, progress: Callable | None = None,
                        on_frame: Callable | None = None, should_cancel: Callable[[], bool] | None = None,
                        overlays: int = 3):
    """The main job on Ray: like ``run_sequence`` (same files, same ``SequenceResult``, the maps kept where
    the overlays are drawn), chunked over actors that each open ``source`` (whose sequence ``sequence`` is).

    ``progress(done, total, motion)`` follows the chunks; ``on_frame(position + 1, total, motion)`` sees every
    stitched motion whole once, as its chunk arrives."""
    from egomotion.pipeline import overlay_positions, write_results

    connect(settings)
    started = time.perf_counter()
    estimator = estimator_options.build()  # checks the options (and the checkpoint) before using the cluster
    total = len(sequence) - 1
    kept = set(overlay_positions(total, overlays))
    on_motion = None if on_frame is None else (lambda position, motion: on_frame(position + 1, total, motion))
    motions, report = estimate_on_ray(sequence, source, estimator_options, actors=settings.ray_actors,
                                      chunk_frames=settings.ray_chunk_frames, overlap=settings.ray_overlap_frames,
                                      progress=progress, should_cancel=should_cancel, on_motion=on_motion,
                                      keep_maps=kept.__contains__)
    result = write_results(sequence, motions, out_dir, config=estimator.config.describe(),
                           frontend=estimator.frontend.name, model_id=estimator.frontend.model_id,
                           wall_s=time.perf_counter() - started,
                           lengths=lengths, overlays=overlays, extra_metrics={"ray": report})
    log.info("Ray run of %d pairs in %d chunks, overlap gap %s m", len(motions), len(report["chunks"]),
             report["overlap_max_translation_gap_m"])
    return result
