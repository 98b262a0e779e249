"""The model that ships in the package: what ``--frontend learned`` uses when no checkpoint is named.

Weights only (float16 safetensors, the checkpoint format of :mod:`egomotion.models.checkpoint`), made by
``egomotion train-recipe`` and ``egomotion ship-model`` (docs/model-card.md says on what data, how, and how well).
"""
from __future__ import annotations

from pathlib import Path

from .checkpoint import CheckpointError

DEFAULT_MODEL_PATH = Path(__file__).with_name("default") / "flownet-mini-stereo-grey.safetensors"


def default_checkpoint() -> Path:
    """The shipped model's file; ``CheckpointError`` naming it where this installation lacks it."""
    if not DEFAULT_MODEL_PATH.is_file():
        raise CheckpointError(f"no default model in this installation ({DEFAULT_MODEL_PATH} is missing): "
                              "name a checkpoint with --checkpoint")
    return DEFAULT_MODEL_PATH
