"""Every frame's inlier mask and depth, kept compactly so the API can serve any frame after the run.

Per frame t (the left image the mask and depth lie on): ``mask_TTTTTT.png``, a 1-bit PNG (a few hundred
bytes), ``valid_TTTTTT.png``, the same for the pixels the geometry judged (``Motion.valid_mask``; absent
where the estimator does not say), and ``depth_TTTTTT.png``, 16-bit PNG in the KITTI depth convention
(metres x 256, 0 = invalid, saturating at 255.99 m), all at the processing resolution. Overlays are drawn
on request by the same ``save_inlier_overlay`` as ``egomotion run`` and cached beside them. Every file appears
whole (``egomotion.files.write_atomically``): the API serves a running job's frames while later ones are written.
"""
from __future__ import annotations

import re
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from egomotion.files import write_atomically

DEPTH_SCALE = 256.0  # KITTI depth PNG: uint16 value = metres * 256
_MASK = re.compile(r"^mask_(\d{6,})\.png$")
# zlib level 1, run-length matching, one fixed row filter ("sub": libpng's adaptive choice of filter per row
# costs as much again): a depth map is written at every frame of a job, so its encoding time is the job's,
# and a few more bytes cost less (figures in docs/benchmarks.md)
_DEPTH_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
              cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


class FrameStore:
    """The ``frames/`` folder of one job."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    def mask_path(self, frame: int) -> Path:
        return self.folder / f"mask_{frame:06d}.png"

    def depth_path(self, frame: int) -> Path:
        return self.folder / f"depth_{frame:06d}.png"

    def overlay_path(self, frame: int) -> Path:
        return self.folder / f"inliers_{frame:06d}.png"

    def depth_view_path(self, frame: int) -> Path:
        return self.folder / f"depthview_{frame:06d}.png"

    def valid_path(self, frame: int) -> Path:
        return self.folder / f"valid_{frame:06d}.png"

    def save(self, frame: int, inlier_mask: np.ndarray, depth: np.ndarray,
             valid_mask: np.ndarray | None = None) -> None:
        """Write frame ``frame``'s mask (bool HxW), depth (float metres HxW, 0 = invalid) and, if given, the
        mask of the pixels that were judged (bool HxW)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        if valid_mask is not None:
            _write_bilevel(self.valid_path(frame), valid_mask)
        d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        encoded = np.clip(np.rint(d * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        _write_png(self.depth_path(frame), encoded, _DEPTH_PNG)
        # the inlier mask last: frames() lists a frame by it, so a listed frame has all its files
        _write_bilevel(self.mask_path(frame), inlier_mask)

    def frames(self) -> list[int]:
        """Frame indices with a saved mask, ascending."""
        if not self.folder.is_dir():
            return []
        return sorted(int(m.group(1)) for p in self.folder.iterdir() if (m := _MASK.match(p.name)))

    def load_mask(self, frame: int) -> np.ndarray | None:
        return _read_bilevel(self.mask_path(frame))

    def load_valid(self, frame: int) -> np.ndarray | None:
        """The pixels judged in frame ``frame`` (None when not saved)."""
        return _read_bilevel(self.valid_path(frame))

    def load_depth(self, frame: int) -> np.ndarray | None:
        """Depth in metres (float32), 0 where invalid."""
        image = cv2.imread(str(self.depth_path(frame)), cv2.IMREAD_UNCHANGED)
        return None if image is None else image.astype(np.float32) / DEPTH_SCALE

    def overlay(self, frame: int, left_image: np.ndarray) -> Path:
        """The inlier overlay PNG of frame ``frame`` on its left image (drawn once, then cached)."""
        from egomotion.evaluation.plots import save_inlier_overlay
        from egomotion.motion import judged_pixels

        def draw(tmp: Path) -> None:
            mask = self.load_mask(frame)
            if mask is None:
                raise FileNotFoundError(f"no inlier mask for frame {frame}")
            valid = self.load_valid(frame)
            save_inlier_overlay(tmp, left_image, mask, judged_pixels(valid, self.load_depth(frame) if valid is None
                                                                     else None))

        return _drawn_once(self.overlay_path(frame), draw)

    def depth_view(self, frame: int) -> Path:
        """Frame ``frame``'s depth colour-mapped for viewing (``egomotion.evaluation.plots.colour_depth``), drawn
        once, then cached."""
        from egomotion.evaluation.plots import colour_depth

        def draw(tmp: Path) -> None:
            depth = self.load_depth(frame)
            if depth is None:
                raise FileNotFoundError(f"no depth for frame {frame}")
            _imwrite(tmp, cv2.cvtColor(colour_depth(depth), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])

        return _drawn_once(self.depth_view_path(frame), draw)

    def size_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.folder.iterdir()) if self.folder.is_dir() else 0


class FrameWriter:
    """Saves frames into a :class:`FrameStore` on a thread of its own, so that estimation never waits for PNG
    encoding (OpenCV releases the GIL while it compresses). At most ``backlog`` frames wait; past that
    :meth:`save` blocks, so memory stays bounded when the disk is slower than the estimator."""

    def __init__(self, store: FrameStore, backlog: int = 8) -> None:
        self.store = store
        self._slots = threading.BoundedSemaphore(backlog)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="frame-writer")
        self._pending: list[Future] = []

    def save(self, frame: int, inlier_mask: np.ndarray, depth: np.ndarray,
             valid_mask: np.ndarray | None = None) -> None:
        """Queue frame ``frame``'s maps (the arrays are kept as given: the caller must not change them)."""
        self._slots.acquire()
        future = self._pool.submit(self.store.save, frame, inlier_mask, depth, valid_mask)
        future.add_done_callback(lambda _f: self._slots.release())
        self._pending = [f for f in self._pending if not f.done() or f.exception() is not None] + [future]

    def close(self) -> None:
        """Wait until every queued frame is written; raises the first error a write met."""
        self._pool.shutdown(wait=True)
        for future in self._pending:
            future.result()

    def __enter__(self) -> "FrameWriter":
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()
        else:  # the job failed or was cancelled: finish the writes in flight, keep the job's own error
            self._pool.shutdown(wait=True)


def _drawn_once(path: Path, draw: Callable[[Path], None]) -> Path:
    """``path``, drawn by ``draw(tmp)`` unless it exists already (concurrent requests each draw their own copy and
    the last rename wins: none ever serves a half-written file)."""
    if not path.is_file():
        write_atomically(path, draw)
    return path


def _imwrite(path: Path, image: np.ndarray, params: list[int]) -> None:
    """``cv2.imwrite`` that raises ``OSError`` when it cannot write (a temporary path of ``write_atomically``)."""
    if not cv2.imwrite(str(path), image, params):
        raise OSError(f"could not write {path}")


def _write_png(path: Path, image: np.ndarray, params: list[int]) -> None:
    """``image`` as the PNG ``path``, appearing whole."""
    write_atomically(path, lambda tmp: _imwrite(tmp, image, params))


def _write_bilevel(path: Path, mask: np.ndarray) -> None:
    _write_png(path, np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8), [cv2.IMWRITE_PNG_BILEVEL, 1])


def _read_bilevel(path: Path) -> np.ndarray | None:
    """A mask written by :func:`_write_bilevel`, or None when there is none (a missing file is not an error)."""
    if not path.is_file():
        return None
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return None if image is None else image > 127
