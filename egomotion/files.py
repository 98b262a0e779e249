"""Files that appear whole: written under a temporary name in the same folder, then renamed into place.

A reader (the service answering ``GET .../depth/{frame}.png`` while the job still writes) sees either no file, the
previous one, or the whole new one, never a file still growing: ``os.replace`` within one folder is atomic on
POSIX and Windows. It is not a durability promise (no fsync): after a power cut a file may be missing, not torn.
"""
from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Callable


def write_atomically(path: str | Path, content: bytes | str | Callable[[Path], object]) -> Path:
    """Write ``path`` so that no reader ever sees it partly written; returns it.

    ``content``: the bytes, the text (UTF-8), or a function that writes a given path (``cv2.imwrite``,
    ``savefig``, ``shutil.copyfile``); that path keeps ``path``'s suffix, so writers that choose the format by the
    extension choose the same. Concurrent writers of one path each write their own temporary file and the last
    rename wins. The temporary file is removed whatever happens; an ``OSError`` if the function wrote nothing."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex}.tmp{path.suffix}")
    try:
        if isinstance(content, bytes):
            tmp.write_bytes(content)
        elif isinstance(content, str):
            tmp.write_text(content, encoding="utf-8")
        else:
            content(tmp)
            if not tmp.is_file():
                raise OSError(f"nothing was written for {path}")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
