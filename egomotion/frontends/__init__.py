"""Front ends: classical (OpenCV SGBM + DIS) and learned (FlowNet-mini networks)."""
from __future__ import annotations

from .base import Frontend, FrontendOutput

FRONTENDS = ("classical", "learned")


def make_frontend(name: str, checkpoint: str | None = None, **options) -> Frontend:
    """Build a front end by name; ``learned`` loads ``checkpoint``, or the model shipped in the package without one
    (:func:`egomotion.models.default_model.default_checkpoint`)."""
    if name == "classical":
        from .classical import ClassicalFrontend

        return ClassicalFrontend(**options)
    if name == "learned":
        from .learned import LearnedFrontend

        if not checkpoint:
            from ..models.default_model import default_checkpoint

            checkpoint = str(default_checkpoint())

        return LearnedFrontend(checkpoint, **options)
    raise ValueError(f"unknown front end {name!r}; choose one of {', '.join(FRONTENDS)}")


__all__ = ["Frontend", "FrontendOutput", "FRONTENDS", "make_frontend"]
