"""The sequence a submission names, opened as its job will open it: a 422 (or 403) at submission rather than a
failed job later."""
from __future__ import annotations

from pathlib import Path

from egomotion.data.kitti import OutsideRootError, open_kitti_sequence
from egomotion.images import FrameTooLargeError
from egomotion.settings.service import ServiceSettings

from ..errors import ProblemError, hide_paths


def open_submitted_sequence(settings: ServiceSettings, root: Path, sequence: str, field: str, confine_to: Path,
                            shown: dict[Path, str] | None = None):
    """Open and validate a sequence, every file confined to ``confine_to``; a 422 naming ``field`` if it is not
    usable, a 403 if a file links out of its folder (server paths hidden in both)."""
    try:
        return open_kitti_sequence(root, sequence, confine_to=confine_to, max_pixels=settings.max_frame_pixels)
    except FrameTooLargeError as exc:
        raise ProblemError(422, hide_paths(str(exc), settings, shown), field=field, slug="frame-too-large") \
            from None
    except OutsideRootError as exc:
        raise ProblemError(403, f"sequence {sequence!r}: {hide_paths(str(exc), settings, shown)}", field=field,
                           slug="path-outside-data-root") from None
    except (ValueError, OSError) as exc:
        message = hide_paths(str(exc), settings, shown)
        raise ProblemError(422, f"not a usable KITTI sequence: {message}", field=field, slug="invalid-sequence") \
            from None
