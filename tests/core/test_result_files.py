"""Result files appear whole: a reader polling a job's frames folder while the frames are written never reads a
partial file (``egomotion.files.write_atomically``)."""
from __future__ import annotations

import re
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from egomotion.files import write_atomically
from service.frames import FrameStore

PNG_END = b"IEND\xaeB`\x82"  # the last chunk of every whole PNG
FRAME_FILE = re.compile(r"^(mask|depth|valid)_\d{6}\.png$")


def _read_while(folder: Path, writing: threading.Event, seen: list[str], partial: list[str]) -> None:
    """Read every frame file that is there (by the names the service serves), over and over, until the writer
    is done."""
    while writing.is_set():
        for path in folder.glob("*.png") if folder.is_dir() else []:
            if not FRAME_FILE.match(path.name):
                continue
            try:
                data = path.read_bytes()
            except FileNotFoundError:  # replaced between the listing and the read
                continue
            seen.append(path.name)
            if not data.endswith(PNG_END) or cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) is None:
                partial.append(f"{path.name}: {len(data)} bytes")


def test_a_reader_never_sees_a_frame_file_partly_written(tmp_path: Path) -> None:
    """Before: masks and depth maps were written in place by ``cv2.imwrite``; a reader polling the folder (as the
    API and the dashboard do while a job runs) read depth PNGs cut short."""
    store = FrameStore(tmp_path / "frames")
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 80.0, (256, 832)).astype(np.float32)  # noise: a large PNG, written in many pieces
    mask = rng.random((256, 832)) > 0.5
    writing, seen, partial = threading.Event(), [], []
    writing.set()
    reader = threading.Thread(target=_read_while, args=(store.folder, writing, seen, partial))
    reader.start()
    try:
        for frame in range(40):
            store.save(frame % 4, mask, depth + frame, valid_mask=mask)  # new frames and rewrites of old ones
    finally:
        writing.clear()
        reader.join(30)
    assert len(seen) > 40, "the reader hardly read anything: the test proves nothing"
    assert not partial, partial[:5]
    assert store.frames() == [0, 1, 2, 3]
    assert sorted(p.name for p in store.folder.iterdir()) == sorted(
        f"{kind}_{frame:06d}.png" for kind in ("mask", "depth", "valid") for frame in range(4))  # no leftovers


def test_write_atomically_writes_bytes_text_or_through_a_writer_and_leaves_nothing_behind(tmp_path: Path) -> None:
    assert write_atomically(tmp_path / "a.txt", "poses\n").read_text() == "poses\n"
    assert write_atomically(tmp_path / "b.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    image = np.full((8, 8), 200, np.uint8)
    written = write_atomically(tmp_path / "c.png", lambda tmp: cv2.imwrite(str(tmp), image))  # suffix kept: PNG
    assert cv2.imread(str(written), cv2.IMREAD_UNCHANGED).tolist() == image.tolist()
    with pytest.raises(OSError, match="nothing was written"):
        write_atomically(tmp_path / "d.png", lambda tmp: None)
    with pytest.raises(ZeroDivisionError):
        write_atomically(tmp_path / "a.txt", lambda tmp: (tmp.write_text("half"), 1 / 0))
    assert (tmp_path / "a.txt").read_text() == "poses\n"  # a failed write leaves the old file as it was
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.bin", "c.png"]
