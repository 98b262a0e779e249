"""The default model's training recipe: stages that converge on two CPU cores, each resumable.

    egomotion train-recipe --data ROOT [--data ROOT2 ...] --sequences 00,02,06 [--flow-sequences 07] --out DIR
                           [--max-gap 3] [--mirrored] [--synthetic 9] [--time-limit S]

Every stage trains on the same pairs: 1 to ``--max-gap`` frames apart in both time orders, each stereo sequence
also played mirrored, and ``--synthetic`` rendered streets with exact labels (the command's defaults made the
shipped model). Stages (docs/training.md says why, with the ablation figures):

1. ``teacher-224``: 224x64, the classical front end's pseudo-labels alone (:mod:`egomotion.train.teacher`), a
   high learning rate: the networks learn to match in minutes at a quarter of the pixels (left-only sequences for
   the flow network may join with ``--flow-sequences``; the shipped model had none);
2. ``teacher-448``: 448x128, the same at the size the pipeline runs at, from stage 1's weights;
3. ``paper-448``: 448x128, the paper's losses (photometric + SSIM, forward-backward consistency, edge-aware
   smoothness, out-of-image masks) with the RANSAC refinement losses from the first step, the pseudo-labels kept
   at a small weight so the photometric terms refine the flow without letting it drift;
4. ``guided-448``: 448x128, the pseudo-labels again, half the flow samples with their t+1 image pre-warped by a
   guess of the flow and the residual as label (:func:`egomotion.train.augment.guess_augment`): the input the
   pipeline's guided flow gives the network (:mod:`egomotion.frontends.learned`).

Each stage writes ``DIR/<stage>/`` (``last.ckpt``, ``train_log.jsonl``, ``config.json``); a rerun skips finished
stages and resumes an interrupted one, so ``--time-limit`` runs can be chained across sessions. No ground truth is
read, ever.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

from ..models.checkpoint import read_header
from .config import TrainConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stage:
    """One stage of the recipe: the :class:`TrainConfig` settings that differ from the trainer's defaults."""

    name: str
    size: tuple[int, int]
    steps: int
    batch_size: int
    lr: float
    teacher_only: bool  # the pseudo-label loss alone (the paper's losses off)
    teacher_weight: float = 1.0
    refinement: bool = True  # with the paper's losses: the RANSAC refinement losses from the stage's first step
    geometric_augment: bool = False  # teacher-only stages: zoom-and-crop and mirrored flow pairs (off in the shipped model)
    guided_inputs: float = 0.0  # teacher-only stages: the fraction of flow samples pre-warped by a guess (residual labels)


DEFAULT_STAGES: tuple[Stage, ...] = (
    Stage("teacher-224", (224, 64), steps=2000, batch_size=8, lr=1e-3, teacher_only=True),
    Stage("teacher-448", (448, 128), steps=1200, batch_size=8, lr=5e-4, teacher_only=True),
    Stage("paper-448", (448, 128), steps=100, batch_size=4, lr=1e-4, teacher_only=False, teacher_weight=0.1),
    Stage("guided-448", (448, 128), steps=300, batch_size=8, lr=2.5e-4, teacher_only=True, guided_inputs=0.5),
)


def stage_config(stage: Stage, base: TrainConfig, out: Path, init: Path | None) -> TrainConfig:
    """The trainer's config for ``stage``: ``base`` (data, threads, seed, ...) with the stage's settings."""
    return replace(
        base, out=str(out), size=stage.size, steps=stage.steps, batch_size=stage.batch_size, lr=stage.lr,
        teacher=True, teacher_weight=stage.teacher_weight,
        photometric_from_step=stage.steps if stage.teacher_only else 0,
        refinement=stage.refinement and not stage.teacher_only, refine_from_step=0,
        geometric_augment=stage.geometric_augment and stage.teacher_only,
        guided_inputs=stage.guided_inputs if stage.teacher_only else 0.0,
        flow_sequences=list(base.flow_sequences) if stage.teacher_only else [],
        init=None if init is None else str(init), resume=(out / "last.ckpt").is_file(),
    )


def finished_steps(checkpoint: Path) -> int:
    """The step a stage's checkpoint reached (0 when there is none)."""
    return int(read_header(checkpoint).get("step", 0)) if checkpoint.is_file() else 0


def run_recipe(base: TrainConfig, stages: tuple[Stage, ...] = DEFAULT_STAGES,
               time_limit_s: float | None = None) -> dict:
    """Run (or continue) every stage under ``base.out``; returns ``{"checkpoint", "stages", "finished"}``.

    ``time_limit_s`` bounds the training time of this call over all stages; an unfinished stage is saved and
    the next call resumes it.
    """
    from .trainer import Trainer

    root = Path(base.out)
    started = time.perf_counter()
    previous: Path | None = None
    report = []
    for stage in stages:
        out = root / stage.name
        checkpoint = out / "last.ckpt"
        if finished_steps(checkpoint) >= stage.steps:
            report.append({"stage": stage.name, "steps": finished_steps(checkpoint), "skipped": True})
            previous = checkpoint
            continue
        left = None if time_limit_s is None else time_limit_s - (time.perf_counter() - started)
        if left is not None and left <= 0:
            return {"checkpoint": None, "stages": report, "finished": False}
        config = replace(stage_config(stage, base, out, previous), time_limit_s=left)
        summary = Trainer(config).run()
        report.append({"stage": stage.name, "steps": summary["steps"], "seconds": summary["seconds"],
                       "model_id": summary["model_id"]})
        if summary["stopped_early"]:
            return {"checkpoint": None, "stages": report, "finished": False}
        previous = checkpoint
    return {"checkpoint": str(previous), "stages": report, "finished": True}
