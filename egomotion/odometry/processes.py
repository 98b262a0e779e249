"""A sequence's frame pairs estimated by several processes at once: batch runs on a multi-core machine.

Every motion depends on its own two frames only, so the pairs split into contiguous chunks that share their
boundary frame (:func:`egomotion.chunks.plan_chunks`, overlap 1); forked child processes estimate them with
the parent's Estimator (``estimate_in_one_process``, one pair at a time on one thread) and send every motion
back through a pipe as it is done (with the windowed refinement, once final: each chunk then also estimates the
window's size - 1 pairs after it, so that its last pairs' windows are whole). The result is the list a single
process gives, in sequence order. With guides (``Estimator.uses_motion_prior``: each pair's flow guided by the
pair before) the chunks start where the chain of priors restarts anyway (:mod:`egomotion.odometry.chain`), so no
pair misses its prior. A chunk's first pair only lacks the previous motion that a restart falls back on where its
sparse guide finds no pose: such a chunk first estimates, without sending them, the pairs from the restart where
that motion's chain began (:func:`egomotion.odometry.warm_start_position`), so its motions are still one
process's.

Why processes and not more threads: the geometry is numpy-heavy Python and holds the GIL, so the threads of one
process hinder each other (docs/benchmarks.md, "Where a 448x128 frame's CPU goes").

Only front ends that survive a fork take part (``fork_safe = True``): the classical front end and the OpenCV
peer (plain OpenCV state), and the learned one on onnxruntime, whose ``after_fork(processes)`` opens new
sessions in each child (the parent's thread pools do not exist there) with the cores divided between the
processes. On torch (CUDA contexts, OpenMP pools) it runs in one process, as everything does outside Linux.
"""
from __future__ import annotations

import multiprocessing
import pickle
import sys
from multiprocessing.connection import Connection, wait
from typing import Callable

from ..chunks import Chunk, plan_chunks, plan_split
from ..concurrency import available_cores
from ..data.sequence import StereoSequence
from ..estimator import Estimator
from ..images import ImageError
from ..motion import Motion
from .chain import prior_chain_starts
from .single import Cancelled, ProgressCallback, estimate_in_one_process
from .warm_start import warm_start_position
from .window import window_pairs


MAX_DEFAULT_PROCESSES = 8  # a many-core machine: more children cost memory and start-up for little gain


def default_processes() -> int:
    """The processes a batch run uses when not told: one per core, at most ``MAX_DEFAULT_PROCESSES``."""
    return max(1, min(available_cores(), MAX_DEFAULT_PROCESSES))


def usable_processes(estimator: Estimator, requested: int, pairs: int) -> int:
    """How many processes a run of ``pairs`` frame pairs really uses when ``requested`` are asked for: 1 unless
    the front end is fork-safe and this is Linux, and never fewer than 2 pairs a process."""
    fork_safe = getattr(estimator.frontend, "fork_safe", False)
    # Linux only: macOS has fork, but its system frameworks are not safe in a forked child (CPython's own default
    # there is spawn for that reason); Windows has no fork
    if requested <= 1 or not fork_safe or not sys.platform.startswith("linux"):
        return 1
    return max(1, min(requested, pairs // 2))


def estimate_in_processes(sequence: StereoSequence, estimator: Estimator, processes: int,
                          progress: ProgressCallback | None = None,
                          should_cancel: Callable[[], bool] | None = None,
                          keep_maps: Callable[[int], bool] | None = None,
                          send_maps: Callable[[int], bool] | None = None) -> list[Motion]:
    """``estimate_sequence(sequence, estimator)`` on ``processes`` forked processes (see the module doc).

    ``progress(done, total, motion)`` is called as motions arrive (chunks interleave); ``should_cancel`` is
    polled while waiting and stops every child. An error is raised as a single process would raise it: the
    first in sequence order, once every chunk before it is done. Frames found unreadable are added to
    ``sequence.unreadable``. ``send_maps(position)``: whether a child sends that motion's per-pixel maps at all
    (None: every motion's, for a ``progress`` that uses them)."""
    total = len(sequence) - 1
    if getattr(estimator, "uses_motion_prior", False):  # cut only where the prior chain restarts: one process's motions
        cuts = prior_chain_starts(sequence.frame_indices, estimator.config.motion_prior_block)
        chunks = plan_split(len(sequence), processes, cuts)
    else:
        chunks = plan_chunks(len(sequence), -(-total // processes) + 1, overlap=1)
    if len(chunks) == 1:  # too short to cut where the prior chain restarts: nothing to share
        return estimate_in_one_process(sequence, estimator, progress, should_cancel, keep_maps=keep_maps)
    context = multiprocessing.get_context("fork")
    children = []
    for k, chunk in enumerate(chunks):
        receive, send = context.Pipe(duplex=False)
        child = context.Process(target=_estimate_chunk, args=(send, sequence, estimator, chunk, len(chunks), send_maps),
                                name=f"egomotion-frames-{chunk.start}-{chunk.stop - 1}", daemon=True)
        child.start()
        send.close()  # the child holds the sending end: its exit ends the pipe
        children.append((child, receive))
    results: list[list[Motion]] = [[] for _ in chunks]
    errors: dict[int, BaseException] = {}
    waiting = {receive: k for k, (_, receive) in enumerate(children)}
    done = 0
    try:
        while waiting:
            if should_cancel is not None and should_cancel():
                raise Cancelled()
            for connection in wait(list(waiting), timeout=0.2):
                k = waiting[connection]
                try:
                    kind, payload = connection.recv()
                except EOFError:  # ended without a word: killed, or out of memory
                    children[k][0].join()
                    kind, payload = "error", RuntimeError(
                        f"the process estimating frames {chunks[k].start}-{chunks[k].stop - 1} ended unexpectedly "
                        f"(exit code {children[k][0].exitcode})")
                if kind == "motion":
                    done += 1
                    if progress is not None:
                        progress(done, total, payload)
                    position = chunks[k].start + len(results[k])  # this motion's place in the whole run
                    keep = keep_maps is None or keep_maps(position)
                    results[k].append(payload if keep else payload.without_maps())
                    continue
                del waiting[connection]
                if kind == "done":
                    sequence.unreadable.update(payload)
                else:
                    errors[k] = payload
            if errors and all(k not in waiting.values() for k in range(min(errors))):
                break  # every chunk before the first error is done: nothing can come before it
    finally:
        for child, receive in children:
            if child.is_alive():
                child.terminate()
            child.join()
            receive.close()
    if errors:
        raise errors[min(errors)]
    return [motion for chunk_motions in results for motion in chunk_motions]


def _estimate_chunk(connection: Connection, sequence: StereoSequence, estimator: Estimator, chunk: Chunk,
                    processes: int, send_maps: Callable[[int], bool] | None = None) -> None:
    """In the child: the chunk's pairs, each motion sent as it is done, then ``("done", unreadable frames)``."""
    try:
        after_fork = getattr(estimator.frontend, "after_fork", None)
        if after_fork is not None:
            after_fork(processes)
        # a restart that finds no guide of its own falls back on the previous motion in one process: then the chunk
        # estimates from where that motion's chain began, as one process did (warm_start_position)
        start = warm_start_position(sequence, estimator, chunk.start)
        if sequence.skip_unreadable:
            # a single run pairs the chunk's first pair with the last readable frame before it: so does this one
            while start > 0 and not _readable(sequence, start, estimator.uses_right_image):
                start -= 1
        # with the windowed refinement a pair's final pose needs the window's pairs after it: the chunk also
        # estimates that many of the next chunk's pairs (which start a prior chain, so they come out as that
        # chunk's own) and sends none of them
        later = max(0, window_pairs(estimator) - 1)
        frames = sequence.window(start, min(len(sequence), chunk.stop + later))
        earlier = chunk.start - start  # pairs before the chunk's own: the previous chunk's, not sent

        def send(done: int, total: int, motion: Motion) -> None:
            position = chunk.start + done - earlier - 1  # in the whole run
            if done > earlier and position < chunk.stop - 1:
                connection.send(("motion", motion if send_maps is None or send_maps(position) else motion.without_maps()))

        # one pair at a time and the frames read in turn, on this one thread: the other processes keep the other
        # cores busy, and threads of its own only competed with them (448x128 CPU a frame, three alternated runs:
        # median 49.5 against 53.8 ms with a frame-reading thread)
        # each motion's maps go to the parent: this process keeps none (a long chunk's would fill the memory)
        estimate_in_one_process(frames, estimator, progress=send, overlap=False, read_ahead=False,
                                keep_maps=lambda position: False)
        connection.send(("done", frames.unreadable))
    except BaseException as error:  # noqa: BLE001 - everything goes to the parent, which raises it in order
        connection.send(("error", _picklable(error)))
    finally:
        connection.close()


def _readable(sequence: StereoSequence, position: int, right: bool) -> bool:
    try:
        sequence.frame(position, right)
        return True
    except ImageError:
        return False


def _picklable(error: BaseException) -> BaseException:
    """``error`` itself when it survives pickling (ImageError, ValueError, ...), else a RuntimeError naming it."""
    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(error).__name__}: {error}")
