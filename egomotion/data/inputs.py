"""``--data PATH``: one entry to every input, recognised by what PATH is.

* a KITTI odometry root (``sequences/SS``; ``sequence`` picks one and may be left out where there is only one),
  or one of its sequence folders;
* a ROS 2 bag folder (``metadata.yaml``; sqlite3 or MCAP storage), a ROS 1 ``.bag``, a bare ``.mcap``
  (:mod:`egomotion.data.bags`; ``left_topic``/``right_topic`` where the bag holds several image pairs);
* a EuRoC/ASL folder (``mav0/cam0``, ``mav0/cam1``: :mod:`egomotion.data.euroc`);
* a stereo folder ``left/``, ``right/`` with a calibration (``calib``: :mod:`egomotion.data.stereo_folder`).

Each gives a rectified :class:`~egomotion.data.sequence.StereoSequence`; a path that is none of them, or a flag
that does not apply to it, is an ``InputError`` saying what was expected and what was found (with ``sequence``
given, the KITTI reader's own message first: whoever names a sequence meant a KITTI root).
"""
from __future__ import annotations

from pathlib import Path

from .bags import is_bag, open_bag
from .base import InputError
from .euroc import is_euroc, open_euroc
from .kitti import DatasetError, open_kitti_sequence
from .sequence import StereoSequence
from .stereo_folder import FOLDER_PAIRS, open_stereo_folder, stereo_folders

KINDS = {"kitti": "a KITTI odometry root", "bag": "a ROS bag", "euroc": "a EuRoC folder",
         "stereo-folder": "a stereo folder"}


def input_kind(path: str | Path) -> str | None:
    """``kitti``, ``bag``, ``euroc`` or ``stereo-folder``; None for a path that is none of them."""
    path = Path(path)
    if is_bag(path):
        return "bag"
    if path.is_dir():
        if (path / "sequences").is_dir() or (path.parent.name == "sequences" and (path / "calib.txt").is_file()):
            return "kitti"
        if is_euroc(path):
            return "euroc"
        if stereo_folders(path) is not None:
            return "stereo-folder"
    return None


EXPECTED = (f"a KITTI odometry root (sequences/SS), a ROS 2 bag folder (metadata.yaml), a ROS 1 .bag, an .mcap "
            f"file, a EuRoC folder (mav0/cam0, mav0/cam1) or a stereo folder "
            f"({', '.join(f'{a}/ + {b}/' for a, b in FOLDER_PAIRS[:3])}, with --calib)")


def unknown_input(path: Path) -> str:
    """Why ``path`` is no input: what was expected and what it holds."""
    if not path.exists():
        return f"--data {path}: not found (expected {EXPECTED})"
    entries = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir())[:10] if path.is_dir() else []
    found = f"it holds {', '.join(entries)}" if entries else ("it is an empty folder" if path.is_dir() else
                                                               f"it is a {path.suffix or 'suffix-less'} file")
    return f"--data {path} is none of the inputs this reads: expected {EXPECTED}; {found}"


def kitti_sequence_name(root: Path, sequence: str | None) -> str:
    """``sequence``, or the only sequence under ``root/sequences`` when it is None."""
    if sequence is not None:
        return sequence
    found = sorted(p.name for p in (root / "sequences").iterdir() if p.is_dir() and not p.name.startswith("."))
    if len(found) != 1:
        raise InputError(f"{root} holds {len(found)} sequences ({', '.join(found) or 'none'}): pick one with "
                         f"--sequence")
    return found[0]


def open_input(path: str | Path, sequence: str | None = None, *, calib: list[str | Path] | None = None,
               left_topic: str | None = None, right_topic: str | None = None, ground_truth: bool = True,
               confine_to: str | Path | None = None, max_pixels: int | None = None) -> StereoSequence:
    """The rectified stereo sequence at ``path`` (see the module doc). ``sequence``: the KITTI sequence;
    ``calib``: a stereo folder's calibration file(s); ``left_topic``/``right_topic``: a bag's image topics;
    ``ground_truth=False`` never reads ground truth; ``confine_to`` and ``max_pixels`` as for
    :func:`egomotion.data.kitti.open_kitti_sequence`."""
    path = Path(path)
    kind = input_kind(path)
    if kind is None:
        if sequence is not None:  # meant as a KITTI root: its reader says what the folder lacks
            try:
                open_kitti_sequence(path, sequence, ground_truth=False, confine_to=confine_to, max_pixels=max_pixels)
            except DatasetError as exc:
                raise InputError(f"{exc}; nor is it any other input this reads (docs/your-camera.md)") from None
        raise InputError(unknown_input(path))
    given = {"--sequence": sequence if kind != "kitti" else None, "--calib": calib if kind != "stereo-folder" else None,
             "--left-topic": left_topic if kind != "bag" else None,
             "--right-topic": right_topic if kind != "bag" else None}
    wrong = [flag for flag, value in given.items() if value]
    if wrong:
        raise InputError(f"{' and '.join(wrong)} do{'es' if len(wrong) == 1 else ''} not apply to {path}, which is "
                         f"{KINDS[kind]}")
    if kind == "kitti":
        if (path / "sequences").is_dir():
            root, name = path, kitti_sequence_name(path, sequence)
        else:  # a sequence folder itself
            root, name = path.parent.parent, path.name
        return open_kitti_sequence(root, name, ground_truth=ground_truth, confine_to=confine_to, max_pixels=max_pixels)
    if kind == "bag":
        return open_bag(path, left_topic, right_topic, confine_to=confine_to, max_pixels=max_pixels)
    if kind == "euroc":
        return open_euroc(path, ground_truth=ground_truth, confine_to=confine_to, max_pixels=max_pixels)
    return open_stereo_folder(path, calib, confine_to=confine_to, max_pixels=max_pixels, ground_truth=ground_truth)
