"""The input a submission names, opened as its job will open it (:class:`service.job_input.JobInput`): a 422 (or
403) at submission rather than a failed job later."""
from __future__ import annotations

from pathlib import Path

from egomotion.data.base import InputError
from egomotion.data.inputs import input_kind
from egomotion.data.kitti import OutsideRootError
from egomotion.data.sequence import StereoSequence
from egomotion.images import FrameTooLargeError
from egomotion.settings.service import ServiceSettings

from ..errors import ProblemError, hide_paths
from ..job_input import JobInput

# the input layer speaks of the CLI's flags; a submission has fields, and no topic or calibration flags
_API_WORDS = (("name them with --left-topic and --right-topic",
               "this service reads bags with one left/right pair of image topics (egomotion run --left-topic/"
               "--right-topic picks one of several)"),
              ("with --calib", "with its calibration file in it"), ("--data ", ""), ("--sequence", "sequence"))


def api_words(message: str) -> str:
    """An input layer's message in the API's terms (its fields, not the CLI's flags)."""
    for cli, api in _API_WORDS:
        message = message.replace(cli, api)
    return message


def open_submitted_input(settings: ServiceSettings, path: Path, sequence: str | None, field: str, confine_to: Path,
                         shown: dict[Path, str] | None = None) -> StereoSequence:
    """Open and validate the input at ``path`` (``sequence``: a KITTI root's), every file confined to
    ``confine_to``; a 422 naming ``field`` (or ``sequence``, where that is what is wrong) if it is not usable,
    a 403 if a file links out of its folder (server paths hidden in both)."""
    kind = input_kind(path)
    try:
        return JobInput(str(path), sequence, str(confine_to), settings.max_frame_pixels).open()
    except FrameTooLargeError as exc:
        raise ProblemError(422, hide_paths(str(exc), settings, shown), field=field, slug="frame-too-large") \
            from None
    except OutsideRootError as exc:
        named = f"sequence {sequence!r}: " if sequence is not None else ""
        raise ProblemError(403, f"{named}{hide_paths(str(exc), settings, shown)}", field=field,
                           slug="path-outside-data-root") from None
    except InputError as exc:
        message = api_words(hide_paths(str(exc), settings, shown))
        if kind not in (None, "kitti") and sequence is not None:  # a sequence names a KITTI root's, never this
            raise ProblemError(422, message, field="sequence", slug="sequence-not-applicable") from None
        if kind == "kitti" and sequence is None:  # a root of several sequences: which one
            raise ProblemError(422, message, field="sequence", slug="sequence-not-found") from None
        raise ProblemError(422, f"not a usable input: {message}", field=field, slug="invalid-input") from None
    except (ValueError, OSError) as exc:
        message = api_words(hide_paths(str(exc), settings, shown))
        what = "KITTI sequence" if kind == "kitti" else "input"
        raise ProblemError(422, f"not a usable {what}: {message}", field=field, slug="invalid-sequence") \
            from None
