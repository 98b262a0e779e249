"""A run recorded as ``run.mcap`` with Foxglove's SDK: the channels of :mod:`egomotion.foxglove.channels`, one
message each per frame pair, for ``egomotion run --mcap`` and the batch service's jobs.

```python
with McapRecording(out / "run.mcap", sequence) as recording:
    run_sequence(sequence, estimator, out, progress=recording.progress)  # one process: the pairs in order
```

The pairs are drawn and written on a thread of the recording's own, beside the estimation (decoding the left
image again, the overlay, two JPEGs). The file is written as ``run.mcap.partial`` and renamed once complete: a
failed or cancelled run leaves no ``run.mcap`` behind.
"""
from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..data.sequence import frame_times
from ..images import ImageError
from ..poses import accumulate
from .channels import DEFAULT_PATH_POSES, PairView, RunChannels

if TYPE_CHECKING:
    from ..data.sequence import StereoSequence
    from ..motion import Motion

MCAP_NAME = "run.mcap"
_BACKLOG = 8  # pairs waiting to be written before the estimation waits for the writer


class RecordingError(RuntimeError):
    """The recording could not be written, or was not given every pair once (``add``, ``close``)."""


class McapRecording:
    """Records the pairs of a run of ``sequence`` into ``path`` (``run.mcap``), written in sequence order.

    Feed it every pair's motion with its per-pixel maps (``progress`` as ``run_sequence``'s progress callback, in
    one process; or ``add`` with each pair's position); then :meth:`close` (the file appears) or :meth:`abort`
    (nothing remains). As a context manager it closes on success and aborts on an exception. ``metadata``
    (strings) is written into the file's ``egomotion`` metadata record."""

    def __init__(self, path: str | Path, sequence: "StereoSequence", metadata: dict[str, str] | None = None,
                 max_path_poses: int = DEFAULT_PATH_POSES) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        from ..pipeline import rebased_ground_truth

        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.sequence = sequence
        self._times = frame_times(sequence)  # the input's own clock, else the frame indices at 10 Hz
        self.ground_truth = rebased_ground_truth(sequence)
        self.pairs = 0  # pairs handed to the writer, in order
        self._waiting: dict[int, "Motion"] = {}  # pairs that came before an earlier one
        self._pose = np.eye(4)
        self._context = foxglove.Context()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # zstd at its fastest level: the JPEGs do not shrink and the depth shrinks nearly as much as at higher ones
        options = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_level=1)
        self._writer = foxglove.open_mcap(self.partial, allow_overwrite=True, context=self._context,
                                          writer_options=options)
        self._writer.write_metadata("egomotion", {"sequence": str(sequence.sequence),
                                                  "frames": str(len(sequence)), **(metadata or {})})
        self._channels = RunChannels(self._context, ground_truth=self.ground_truth is not None,
                                     max_path_poses=max_path_poses)
        self._queue: queue.Queue[tuple[int, Any] | None] = queue.Queue(maxsize=_BACKLOG)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._write_loop, name="mcap-recording", daemon=True)
        self._thread.start()

    def progress(self, done: int, total: int, motion: "Motion") -> None:
        """``run_sequence``'s progress callback: ``done`` motions so far, the last one ``motion``."""
        self.add(done - 1, motion)

    def add(self, position: int, motion: "Motion") -> None:
        """The motion of the pair (``position``, ``position`` + 1), with its maps. Positions may come out of order
        (chunks of a Ray run): a motion waits, maps and all, until the pairs before it are in. Raises
        :class:`RecordingError` if the writer has failed, or for a position given twice or outside the run."""
        if self._error is not None:
            raise RecordingError(f"writing {self.path.name} failed: {self._error}") from self._error
        if not 0 <= position < len(self.sequence) - 1 or position < self.pairs or position in self._waiting:
            raise RecordingError(f"pair {position} given twice or outside the run's {len(self.sequence) - 1} pairs")
        self._waiting[position] = motion
        while self.pairs in self._waiting:
            ready = self._waiting.pop(self.pairs)
            self._pose = accumulate([ready.pose], self._pose)[-1]
            self._queue.put((self.pairs, (self._pose, ready)))
            self.pairs += 1

    def _write_loop(self) -> None:
        while (item := self._queue.get()) is not None:
            if self._error is not None:
                continue  # drained, so that add() never blocks on a dead writer
            position, (pose, motion) = item
            try:
                self._channels.log(self._pair(position, pose, motion))
            except BaseException as error:  # noqa: BLE001 - reported by the next add() or close()
                self._error = error

    def _pair(self, position: int, pose: np.ndarray, motion: "Motion") -> PairView:
        try:
            left = self.sequence.frame(position, right=False).left
        except ImageError:  # a skipped frame: sequence.unreadable names it; no image messages for the pair
            left = None
        truth = None if self.ground_truth is None else self.ground_truth[position + 1]
        return PairView(pose=pose, stamp_s=self._times[position + 1], left=left,
                        inlier_mask=motion.inlier_mask, valid_mask=motion.valid_mask, depth=motion.depth,
                        ground_truth=truth)

    def _finish_writer(self) -> None:
        self._queue.put(None)
        self._thread.join()
        self._writer.close()
        self._channels.close()

    def close(self) -> Path:
        """Write the rest, finish the file and move it to ``path``; returns ``path``. Raises
        :class:`RecordingError` (and leaves no file) if a pair could not be written or never came."""
        self._finish_writer()
        if self._error is None and self.pairs != len(self.sequence) - 1:
            self._error = RecordingError(f"only {self.pairs} of {len(self.sequence) - 1} pairs came in order (the "
                                         f"first missing: {self.pairs})")
        if self._error is not None:
            self.partial.unlink(missing_ok=True)
            raise RecordingError(f"writing {self.path.name} failed: {self._error}") from self._error
        self.partial.replace(self.path)
        return self.path

    def abort(self) -> None:
        """Stop and remove the unfinished file."""
        self._finish_writer()
        self.partial.unlink(missing_ok=True)

    def __enter__(self) -> "McapRecording":
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
