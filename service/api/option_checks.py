"""A submission's options: validated by ``JobOptions`` (the estimator's own bounds), then by the server's rules
(a checkpoint must be in its models folder, an adaptation needs one to write to, an adapt-estimate job the learned
front end)."""
from __future__ import annotations

from typing import Any

from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from egomotion.protocol.jobs import JobOptions
from egomotion.settings.service import ServiceSettings

from ..errors import ProblemError
from ..runner import frontend_refusal, resolve_checkpoint


def validation_failed(exc: ValidationError, *prefix: str) -> RequestValidationError:
    """Pydantic's errors of a body part as the request's 422 (``prefix``: where the part lies in the body)."""
    return RequestValidationError([{**e, "loc": ("body", *prefix, *e["loc"])} for e in exc.errors()])


def parse_options(raw: Any) -> JobOptions:
    """``options`` of a submission (None: the defaults); a 422 naming each field out of its bounds."""
    try:
        return JobOptions.model_validate(raw if raw is not None else {})
    except ValidationError as exc:
        raise validation_failed(exc, "options") from None


def check_options(options: JobOptions, settings: ServiceSettings) -> None:
    """The rules a model cannot know: the checkpoint is a file of this server's models folder, an adaptation
    has a models folder to write to, under a name not taken, and an adapt-estimate job adapts the learned front
    end's model, in its own results; a 422 naming the option otherwise."""
    try:
        resolve_checkpoint(options.checkpoint, settings)
    except ValueError as exc:
        raise ProblemError(422, str(exc), field="options.checkpoint", slug="validation") from None
    if options.task == "adapt-estimate":
        _check_adapt_estimate(options)
    if options.task == "adapt":
        if settings.models_dir is None:
            raise ProblemError(422, "this server has no models folder (EGOMOTION_MODELS_DIR): an adaptation has "
                               "nowhere to write its model", field="options.task", slug="validation")
        if options.model_name and (settings.models_dir / options.model_name).exists():
            raise ProblemError(422, f"a model named {options.model_name!r} exists already", field="options.model_name",
                               slug="validation")


def _check_adapt_estimate(options: JobOptions) -> None:
    """An adapt-estimate job runs the learned front end it adapts, and writes nothing into the models folder."""
    wrong_frontend = frontend_refusal(options)
    if wrong_frontend:
        raise ProblemError(422, wrong_frontend, field="options.frontend", slug="validation")
    if options.model_name is not None:
        raise ProblemError(422, "task adapt-estimate keeps its adapted model in the job's results, not in the models "
                           "folder: options.model_name is for task adapt", field="options.model_name",
                           slug="validation")
