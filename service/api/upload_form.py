"""The multipart body of an upload: an ``archive`` file part, an optional ``sequence`` and ``options`` (JSON)."""
from __future__ import annotations

import json
import re
from dataclasses import dataclass

from starlette.datastructures import FormData, UploadFile

from egomotion.protocol.jobs import SEQUENCE_PATTERN, JobOptions

from ..errors import ProblemError
from .option_checks import parse_options

FORM_FIELDS = ("archive", "sequence", "options")
MAX_FORM_FILES, MAX_FORM_FIELDS, MAX_FORM_PART_BYTES = 1, 4, 256 * 1024  # the limits the form is parsed with


@dataclass(frozen=True)
class UploadForm:
    """An upload's parts, checked: the archive, the sequence it names (None: the archive holds one) and options."""

    archive: UploadFile
    sequence: str | None
    options: JobOptions


def _text(form: FormData, name: str, what: str) -> str | None:
    value = form.get(name)
    if value is not None and not isinstance(value, str):
        raise ProblemError(422, f"{name} must be a text field{what}", field=name, slug="validation")
    return value


def read_upload_form(form: FormData) -> UploadForm:
    """The parts of a parsed multipart form; a 422 naming the part that is missing, unknown or malformed."""
    archive = form.get("archive")
    if not isinstance(archive, UploadFile):
        raise ProblemError(422, "multipart body needs a file part named 'archive'", field="archive", slug="validation")
    unknown = sorted(set(form.keys()) - set(FORM_FIELDS))
    if unknown:
        raise ProblemError(422, f"unknown form field {unknown[0]!r}", field=unknown[0], slug="validation")
    sequence = (_text(form, "sequence", "") or "").strip() or None
    if sequence is not None and not re.fullmatch(SEQUENCE_PATTERN, sequence):
        raise ProblemError(422, f"sequence {sequence!r} must match {SEQUENCE_PATTERN}", field="sequence",
                           slug="validation")
    options_text = _text(form, "options", " (JSON)")
    try:
        raw = json.loads(options_text) if options_text and options_text.strip() else {}
    except json.JSONDecodeError as exc:
        raise ProblemError(422, f"options is not valid JSON: {exc}", field="options", slug="validation") from None
    return UploadForm(archive, sequence, parse_options(raw))
