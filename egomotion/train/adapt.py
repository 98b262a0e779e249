"""Self-supervised adaptation: fine-tune a model on a user's own unlabelled stereo sequence.

    egomotion adapt --data ROOT --sequence SS --out DIR [--minutes M] [--from CKPT]

The paper's losses (photometric + SSIM, consistency, smoothness) with the RANSAC refinement losses, on the
sequence's own stereo pairs, starting from the shipped model (or ``--from``), for ``M`` minutes of training; the
classical front end's pseudo-labels stay in at the small weight of the recipe's last stage (``--teacher-weight 0``
drops them). No ground truth is read, even where the sequence has one. Writes ``DIR/model.ckpt`` (weights only,
for ``egomotion run --checkpoint``), ``DIR/adapt.json`` and the trainer's ``DIR/train/``.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..losses.unsupervised import StereoPairs, base_loss
from ..models.checkpoint import read_header, save_checkpoint
from .config import TrainConfig

ADAPT_LR = 1e-4  # the recipe's last stage: a fine-tune, not a new training
ADAPT_BATCH = 4
EVAL_PAIRS = 24  # pairs (evenly spaced over the sequence) on which the before/after photometric loss is measured
# Pairs trained on, evenly spread: minutes of CPU fine-tuning see a few hundred samples, and the pseudo-labels of a
# whole KITTI sequence (9,000 pairs) would take minutes to compute and gigabytes to hold.
MAX_PAIRS = 600


@dataclass
class AdaptResult:
    """What :func:`adapt` did: the new checkpoint and the photometric loss before and after."""

    checkpoint: str
    model_id: str
    initial_model_id: str
    photometric_before: float
    photometric_after: float
    steps: int
    seconds: float

    def to_dict(self) -> dict:
        return dict(vars(self))


def fine_tune_config(init: str | Path, out: str | Path, minutes: float, teacher_weight: float = 0.1,
                     steps: int = 10 ** 9, **options) -> TrainConfig:
    """The training of an adaptation: the recipe's last stage (Adam at ``ADAPT_LR``, no decay, the refinement
    losses from the first step, the teacher's pseudo-labels at ``teacher_weight``, 0: none) from the weights
    ``init``, for ``minutes`` or ``steps``, whichever ends first; no checkpoints or TensorBoard on the way (the
    caller saves the result). ``options``: other :class:`TrainConfig` fields (``data`` defaults to none: the
    trainer is then given its sources)."""
    fields = {"data": [], "batch_size": ADAPT_BATCH, "tensorboard": False, "progress": False, **options}
    return TrainConfig(out=str(out), steps=steps, time_limit_s=60.0 * minutes, lr=ADAPT_LR, lr_decay_at=(),
                       init=str(init), teacher=teacher_weight > 0, teacher_weight=teacher_weight, refine_from_step=0,
                       checkpoint_every=10 ** 9, **fields)


def mean_photometric(trainer, indices: list[int], dataset=None) -> float:
    """The base loss's full-resolution photometric term, averaged over the items ``indices`` of ``dataset`` (default:
    the trainer's own; another :class:`~egomotion.train.dataset.StereoPairDataset` at the trainer's size: pairs held
    back from training), in eval mode and without augmentation (the same pairs before and after, so the two figures
    compare)."""
    dataset = trainer.dataset if dataset is None else dataset
    trainer.flow_model.eval()
    trainer.disparity_model.eval()
    stereo = trainer.networks.config.disparity_input == "stereo"
    values = []
    with torch.no_grad():
        for k in indices:
            item = dataset[k]
            pairs = StereoPairs(*(item[key][None].to(trainer.device) for key in ("left0", "right0", "left1", "right1")))
            flows = trainer.flow_model(pairs.flow_inputs())
            disps = trainer.disparity_model(pairs.disparity_inputs(stereo))
            _, scalars, _ = base_loss(pairs, flows, disps, trainer.cfg.loss)
            values.append(float(scalars["photometric"]))
    return float(np.mean(values))


def adapt(data: str | Path, sequence: str | None, out: str | Path, minutes: float, init: str | Path | None = None,
          teacher_weight: float = 0.1, threads: int | None = None, seed: int = 0, progress: bool = False,
          should_stop: Callable[[float], bool] | None = None, confine_to: str | Path | None = None,
          max_pixels: int | None = None) -> AdaptResult:
    """Fine-tune ``init`` (default: the shipped model) on ``sequence`` under ``data`` for ``minutes``; see the
    module docstring. ``data`` is any input of :func:`egomotion.data.inputs.open_input` that needs no flags (a
    KITTI root, ``sequence`` None where it holds one; a bag with one image pair; a EuRoC folder; a stereo folder
    with its calibration file in it). ``should_stop(seconds_trained)`` is asked before each pair's pseudo-label (with
    0 seconds: True there raises :class:`~egomotion.train.teacher.LabellingCancelled`, nothing written) and after
    every training step (True ends the training early; the model so far is still written). ``confine_to``, ``max_pixels``: every file of the
    sequence is checked to lie inside that folder, and every frame's declared size, as it is opened (the service's
    adaptation jobs: ``OutsideRootError`` / ``FrameTooLargeError`` naming the file). Raises ``DatasetError`` for a missing
    sequence, ``CheckpointError`` for a bad ``init``."""
    from ..models.default_model import default_checkpoint
    from .trainer import Trainer

    if minutes <= 0:
        raise ValueError(f"--minutes must be positive, got {minutes:g}")
    if sequence is None and (Path(data) / "sequences").is_dir():  # a KITTI root: its one sequence, never all
        from ..data.inputs import kitti_sequence_name

        sequence = kitti_sequence_name(Path(data), None)
    out = Path(out)
    init = Path(init) if init is not None else default_checkpoint()
    header = read_header(init)
    size = tuple(header["network"]["input_size"])
    config = fine_tune_config(
        init, out / "train", minutes, teacher_weight, data=[str(data)],
        sequences=None if sequence is None else [sequence], size=size, max_pairs=MAX_PAIRS, seed=seed,
        threads=threads, progress=progress, confine_to=None if confine_to is None else str(confine_to),
        max_pixels=max_pixels,
    )
    started = time.perf_counter()
    trainer = Trainer(config, cancelled=None if should_stop is None else (lambda: should_stop(0.0)))
    indices = sorted({round(v) for v in np.linspace(0, len(trainer.dataset) - 1, EVAL_PAIRS)})
    before = mean_photometric(trainer, indices)
    training_started = time.perf_counter()
    stop = None if should_stop is None else (lambda _step: should_stop(time.perf_counter() - training_started))
    summary = trainer.run(should_stop=stop)
    after = mean_photometric(trainer, indices)
    checkpoint = out / "model.ckpt"
    model_id = save_checkpoint(checkpoint, trainer.networks, step=trainer.step,
                               train={"adapted_from": header.get("model_id"), "sequence": sequence or Path(data).name,
                                      "minutes": minutes, "teacher_weight": teacher_weight})
    result = AdaptResult(str(checkpoint), model_id, str(header.get("model_id")), before, after, summary["steps"],
                         time.perf_counter() - started)
    (out / "adapt.json").write_text(json.dumps(result.to_dict(), indent=2))
    return result
