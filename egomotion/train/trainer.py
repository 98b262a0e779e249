"""The unsupervised trainer: base losses, then base + RANSAC refinement losses (paper, Implementation Details).

One process per device; under ``torchrun`` each process is a DDP rank (NCCL on CUDA, gloo on CPU), the
two networks are each wrapped in ``DistributedDataParallel`` and every rank draws its own slice of each
epoch's permutation. Rank 0 writes ``OUT/train_log.jsonl``, ``OUT/last.ckpt``, ``OUT/config.json`` and
TensorBoard events under ``OUT/tensorboard``.
"""
from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from ..losses.unsupervised import StereoPairs, base_loss
from ..models.checkpoint import load_checkpoint, save_checkpoint
from ..models.networks import NetworkConfig, Networks, check_size
from .augment import GuessConfig, guess_augment, photometric_augment, zoom_augment
from .config import PAPER_EPOCHS, TrainConfig
from .dataset import EpochBatchSampler, StereoPairDataset, build_pairs, steps_per_epoch
from .sources import StereoSource, find_flow_sources, find_sources, mirrored_source
from .splits import PAPER_EXCLUSION_FILES, read_exclusions

log = logging.getLogger(__name__)
IMAGE_KEYS = ("left0", "right0", "left1", "right1")


class ResumeError(ValueError):
    """``resume`` was asked for but the output folder has no checkpoint to resume from."""


@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> "DistInfo":
        return cls(int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
                   int(os.environ.get("LOCAL_RANK", 0)))

    @property
    def main(self) -> bool:
        return self.rank == 0


def choose_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto``: the local rank's CUDA device if there is one, else the CPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("--device cuda asked for, but CUDA is not available")
        if device.index is None:
            device = torch.device("cuda", local_rank % torch.cuda.device_count())
        torch.cuda.set_device(device)
    return device


def _is_grey(source: StereoSource) -> bool:
    return source.read(source.left[0]).ndim == 2


def cpu_computes_bf16() -> bool:
    """Whether this CPU has bf16 arithmetic in hardware (AVX512-BF16 or AMX), as torch sees it."""
    for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):  # private: absent in some builds
        check = getattr(torch.cpu, name, None)
        try:
            if check is not None and check():
                return True
        except RuntimeError:
            continue
    return False


class Trainer:
    """Builds data, networks and optimizer from a :class:`TrainConfig`; :meth:`run` trains."""

    def __init__(self, config: TrainConfig, sources: list[StereoSource] | None = None,
                 cancelled: Callable[[], bool] | None = None) -> None:
        """``sources``: train on these (frames held in memory: a stream's recent frames) instead of finding the
        sequences of ``config.data``; the other data options (flow sequences, mirrored, synthetic) add to them.
        ``cancelled()``, asked before each pair's pseudo-label, ends the construction with
        :class:`~egomotion.train.teacher.LabellingCancelled` when True (:meth:`run` has its own ``should_stop``)."""
        self.cfg = cfg = config
        check_size(*cfg.size)
        if cfg.batch_size < 1:
            raise ValueError(f"batch size must be >= 1, got {cfg.batch_size}")
        self.dist = DistInfo.from_env()
        self.device = choose_device(cfg.device, self.dist.local_rank)
        if self.dist.world_size > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        # bf16 autocast for the networks (the losses and the geometry stay float32): on CUDA, and on CPUs that
        # compute bf16 in hardware (AVX512-BF16 / AMX: both networks' forward + backward 874 -> 316 ms here);
        # elsewhere the CPU emulates bf16, slower than float32, so "auto" keeps float32 there
        self.amp = cfg.amp == "on" or (cfg.amp == "auto" and (self.device.type == "cuda" or cpu_computes_bf16()))
        if self.amp and self.device.type == "cpu" and not cpu_computes_bf16():
            log.warning("--amp on: this CPU emulates bf16 (no AVX512-BF16 / AMX), which is slower than float32")
        self.out = Path(cfg.out)

        # Data.
        self.sources = (list(sources) if sources is not None else
                        find_sources(cfg.data, cfg.sequences, cfg.cameras, cfg.confine_to, cfg.max_pixels))
        if cfg.flow_sequences:
            if not cfg.teacher:
                raise ValueError("flow_sequences (left-only) need the teacher: the paper's losses need stereo pairs")
            self.sources += find_flow_sources(cfg.data, cfg.flow_sequences)
        if cfg.mirrored:
            self.sources += [mirrored_source(s) for s in self.sources if s.stereo]
        if not 0.0 <= cfg.guided_inputs <= 1.0:
            raise ValueError(f"guided_inputs is a fraction of the samples, 0 to 1, got {cfg.guided_inputs}")
        if cfg.guided_inputs and not cfg.teacher:
            raise ValueError("guided_inputs need the teacher: a guided sample's label is the residual of its label")
        if cfg.synthetic:
            if not cfg.teacher:
                raise ValueError("synthetic streets need the teacher: their exact labels are what they add")
            from .synthetic_sources import synthetic_sources

            self.sources += synthetic_sources(cfg.synthetic, tuple(cfg.size))
        files = list(cfg.exclude)
        if cfg.paper_exclusions and any(s.layout == "raw" for s in self.sources):
            files += [str(p) for p in PAPER_EXCLUSION_FILES if p.is_file()]
        exclusions = read_exclusions(files)
        self.pairs = build_pairs(self.sources, cfg.max_gap, exclusions, cfg.exclude_radius)
        if cfg.max_pairs is not None and len(self.pairs) > cfg.max_pairs:
            # evenly spread over the sequences: a long sequence's pseudo-labels would cost minutes and gigabytes
            keep = np.linspace(0, len(self.pairs) - 1, cfg.max_pairs).round().astype(int)
            self.pairs = [self.pairs[k] for k in sorted(set(keep.tolist()))]

        # Networks (a resumed run's checkpoint decides the architecture).
        resume_path = self.out / "last.ckpt"
        self.resumed = None
        if cfg.resume and not resume_path.is_file():
            # starting fresh here would also truncate the log of the run the user meant to continue
            raise ResumeError(f"--resume: {resume_path} not found, so there is nothing to continue; "
                              "run without --resume to start a new training in that folder")
        if cfg.resume:
            self.resumed = load_checkpoint(resume_path, map_location="cpu")
            networks = self.resumed.networks
        elif cfg.init:
            networks = load_checkpoint(cfg.init, map_location="cpu", with_optimizer=False).networks
        else:
            channels = cfg.channels or (1 if all(_is_grey(s) for s in self.sources) else 3)
            torch.manual_seed(cfg.seed)  # the same initial weights on every rank (DDP also broadcasts)
            networks = Networks.build(NetworkConfig(image_channels=channels, input_size=tuple(cfg.size),
                                                    disparity_input=cfg.disparity_input))
        if tuple(networks.config.input_size) != tuple(cfg.size):
            networks.config.input_size = tuple(cfg.size)  # fully convolutional: record the new training size
        self.networks = networks.to(self.device)
        self.memory_format = torch.channels_last if cfg.channels_last else torch.contiguous_format
        for module in self.networks.modules().values():
            module.to(memory_format=self.memory_format)
        teacher = None
        if cfg.teacher:
            from .teacher import compute_teacher_labels

            teacher = compute_teacher_labels(self.sources, self.pairs, tuple(cfg.size), cancelled)
        self.dataset = StereoPairDataset(self.sources, self.pairs, tuple(cfg.size), networks.config.image_channels,
                                         cfg.resize, teacher=teacher)

        # Length and phases.
        self.steps_per_epoch = steps_per_epoch(len(self.pairs), cfg.batch_size, self.dist.world_size)
        self.total_steps = cfg.steps if cfg.steps is not None else cfg.epochs * self.steps_per_epoch
        if self.total_steps < 1:
            raise ValueError("nothing to train: --steps/--epochs must be >= 1")
        if cfg.refine_from_step is not None:
            self.refine_start = cfg.refine_from_step
        elif cfg.steps is not None:
            self.refine_start = round(cfg.steps * cfg.refine_from_epoch / PAPER_EPOCHS)
        else:
            self.refine_start = cfg.refine_from_epoch * self.steps_per_epoch
        if not cfg.refinement:
            self.refine_start = math.inf
        if cfg.flow_sequences and cfg.photometric_from_step < self.total_steps:
            raise ValueError("flow_sequences (left-only) are for teacher-only runs: set photometric_from_step to the "
                             "run's steps, the paper's losses need stereo pairs")

        params = list(self.networks.flow.parameters()) + list(self.networks.disparity.parameters())
        self.params = params
        self.optimizer = torch.optim.Adam(params, lr=cfg.lr)
        self.step = 0
        if self.resumed is not None:
            if self.resumed.optimizer_state is not None:
                self.optimizer.load_state_dict(self.resumed.optimizer_state)
            self.step = self.resumed.step
        if self.dist.world_size > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.flow_model = DistributedDataParallel(self.networks.flow, device_ids=ids)
            self.disparity_model = DistributedDataParallel(self.networks.disparity, device_ids=ids)
        else:
            self.flow_model, self.disparity_model = self.networks.flow, self.networks.disparity
        self._ransac = None
        self.stopped_early = False

    # ----------------------------------------------------------------- pieces
    def ransac_config(self):
        if self._ransac is None:
            from ..geometry import RansacConfig

            self._ransac = RansacConfig(hypotheses=self.cfg.ransac_hypotheses, threshold_px=self.cfg.ransac_threshold,
                                        max_points=self.cfg.ransac_max_points, seed=self.cfg.seed)
        return self._ransac

    def lr_at(self, step: int) -> float:
        drops = sum(step >= frac * self.total_steps for frac in self.cfg.lr_decay_at)
        return self.cfg.lr * self.cfg.lr_gamma ** drops

    def refining(self, step: int) -> bool:
        return step >= self.refine_start and self.photometric(step)

    def photometric(self, step: int) -> bool:
        """Whether the paper's base losses are on at ``step`` (before ``photometric_from_step``: the teacher alone)."""
        return not self.cfg.teacher or step >= self.cfg.photometric_from_step

    def refine_from_step(self) -> int | None:
        """The first step with the refinement losses, or None when this run never reaches one (refinement off,
        or a teacher-only run)."""
        first = max(self.refine_start, self.cfg.photometric_from_step if self.cfg.teacher else 0)
        return None if math.isinf(first) or first >= self.total_steps else int(first)

    def phase(self, step: int) -> str:
        """``teacher``, ``base`` or ``refinement``: what the loss of ``step`` is made of."""
        if not self.photometric(step):
            return "teacher"
        return "refinement" if self.refining(step) else "base"

    def compute_loss(self, batch: dict[str, torch.Tensor], refine: bool, step: int = 0,
                     keep_maps: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict]:
        """Forward both networks on one batch and return ``(loss, scalars, extras)``."""
        images = [batch[k].to(self.device, non_blocking=True) for k in IMAGE_KEYS]
        intrinsics = batch["intrinsics"].to(self.device)
        pairs = StereoPairs(*images)
        inputs = pairs
        if self.cfg.augment and self.flow_model.training:
            generator = torch.Generator().manual_seed(self.cfg.seed * 7919 + step * 131 + self.dist.rank)
            inputs = StereoPairs(*photometric_augment(images, generator))
        photometric = self.photometric(step)
        stereo = self.networks.config.disparity_input == "stereo"
        flow_inputs = inputs.flow_inputs()
        disparity_inputs = inputs.disparity_inputs(stereo)
        labels = {k: v.to(self.device) for k, v in batch.items() if k.startswith("teacher_")}
        if not photometric:  # the teacher alone labels t0 -> t1 on the left camera: the first B of each
            batch_size = pairs.left0.shape[0]
            flow_inputs, disparity_inputs = flow_inputs[:batch_size], disparity_inputs[:batch_size]
            if self.cfg.geometric_augment and self.flow_model.training:
                generator = torch.Generator().manual_seed(self.cfg.seed * 104729 + step * 131 + self.dist.rank)
                flow_inputs, disparity_inputs, labels = zoom_augment(flow_inputs, disparity_inputs, labels, generator)
            if self.cfg.guided_inputs > 0 and self.flow_model.training:
                generator = torch.Generator().manual_seed(self.cfg.seed * 15485863 + step * 131 + self.dist.rank)
                flow_inputs, labels = guess_augment(flow_inputs, labels, generator,
                                                    GuessConfig(fraction=self.cfg.guided_inputs))
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            flows = self.flow_model(flow_inputs.contiguous(memory_format=self.memory_format))
            disps = self.disparity_model(disparity_inputs.contiguous(memory_format=self.memory_format))
        # The losses work on plain float32 NCHW (two-channel maps: the copy is cheap).
        flows = [f.float().contiguous() for f in flows]
        disps = [d.float().contiguous() for d in disps]
        loss, scalars, maps = flows[0].new_zeros(()), {}, {}
        if photometric:
            loss, scalars, maps = base_loss(pairs, flows, disps, self.cfg.loss, keep_maps)
        if self.cfg.teacher:
            from .teacher import teacher_loss

            distill, distill_scalars = teacher_loss(flows, disps, labels, self.cfg.loss.scale_weights)
            loss = loss + self.cfg.teacher_weight * distill
            scalars.update(distill_scalars)
        extras: dict = {"maps": maps, "flow": flows[0].detach(), "disparity": disps[0].detach(), "refinement": None}
        if refine:
            from ..losses.refinement import refinement_loss

            batch_size = pairs.left0.shape[0]
            ref = refinement_loss(pairs.left0, pairs.right0, pairs.left1, flows[0][:batch_size],
                                  disps[0][:batch_size, :1], intrinsics, self.ransac_config(), self.cfg.loss,
                                  seed_key=(self.cfg.seed, step, self.dist.rank))
            loss = loss + self.cfg.loss.refine_flow_weight * ref.flow_loss \
                + self.cfg.loss.refine_disparity_weight * ref.disparity_loss
            scalars.update({
                "refine_flow": ref.flow_loss.detach(), "refine_disparity": ref.disparity_loss.detach(),
                "inlier_fraction": ref.inlier_mask.float().mean(), "ransac_ok": ref.ok.float().mean(),
            })
            extras["refinement"] = ref
        scalars["loss"] = loss.detach()
        return loss, scalars, extras

    def train_step(self, batch: dict[str, torch.Tensor], keep_maps: bool = False) -> tuple[dict[str, float], dict]:
        """One optimizer step; returns the step's scalars (floats) and extras (for pictures)."""
        self.flow_model.train()
        self.disparity_model.train()
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr_at(self.step)
        refine = self.refining(self.step)
        loss, scalars, extras = self.compute_loss(batch, refine, self.step, keep_maps)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        # After backward the gradients are all-reduced, so every rank takes the same decision here.
        norm = torch.nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip)
        skipped = not bool(torch.isfinite(norm))
        if not skipped:
            self.optimizer.step()
        self.step += 1
        out = {k: float(v) for k, v in scalars.items()}
        out.update({"grad_norm": float(norm), "lr": self.lr_at(self.step - 1), "skipped": float(skipped),
                    "refinement": float(refine)})
        return out, extras

    def loader(self) -> DataLoader:
        """Batches for the remaining steps (from the current step on), this rank's share."""
        workers = self.cfg.workers
        if workers is None:
            workers = min(8, os.cpu_count() or 1) if self.device.type == "cuda" else 0
        sampler = EpochBatchSampler(len(self.dataset), self.cfg.batch_size, self.total_steps, self.step,
                                    self.cfg.seed, self.dist.rank, self.dist.world_size)
        return DataLoader(self.dataset, batch_sampler=sampler, num_workers=workers,
                          pin_memory=self.device.type == "cuda", persistent_workers=False)

    def _reduce(self, values: dict[str, float]) -> dict[str, float]:
        if self.dist.world_size == 1:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys], dtype=torch.float64,
                         device=self.device if self.device.type == "cuda" else "cpu")
        dist.all_reduce(t)
        return {k: float(v) / self.dist.world_size for k, v in zip(keys, t.tolist())}

    def describe(self) -> dict:
        return {
            "config": self.cfg.to_dict(),
            "sources": [{"name": s.name, "layout": s.layout, "frames": len(s)} for s in self.sources],
            "pairs": len(self.pairs), "steps_per_epoch": self.steps_per_epoch, "total_steps": self.total_steps,
            "refine_from_step": self.refine_from_step(),
            "world_size": self.dist.world_size, "device": str(self.device), "amp": self.amp,
        }

    def save(self, path: Path | None = None) -> str:
        path = path or self.out / "last.ckpt"
        return save_checkpoint(path, self.networks, step=self.step, epoch=self.step // self.steps_per_epoch,
                               optimizer=self.optimizer, train=self.describe())

    def _images(self, writer, extras: dict, batch: dict) -> None:
        from .visualize import disparity_to_image, flow_to_rgb, image_to_display

        writer.add_image("input/left0", image_to_display(batch["left0"][0]), self.step)
        writer.add_image("flow/left_t0_t1", flow_to_rgb(extras["flow"][0]), self.step)
        writer.add_image("disparity/left_t0", disparity_to_image(extras["disparity"][0, 0]), self.step)
        ref = extras.get("refinement")
        if ref is not None:
            writer.add_image("refinement/inlier_mask", ref.inlier_mask[0].float().cpu().numpy(), self.step)
            writer.add_image("refinement/flow_from_disparity", flow_to_rgb(ref.flow_from_disparity[0]), self.step)
            writer.add_image("refinement/disparity_from_flow", disparity_to_image(ref.disparity_from_flow[0, 0]),
                             self.step)

    def _out_of_time(self, started: float) -> bool:
        """True once ``time_limit_s`` has passed; every rank takes rank 0's decision."""
        if self.cfg.time_limit_s is None:
            return False
        over = torch.tensor([float(time.perf_counter() - started > self.cfg.time_limit_s)])
        if self.dist.world_size > 1:
            over = over.to(self.device) if self.device.type == "cuda" else over
            dist.broadcast(over, src=0)
        return bool(over.item())

    # ----------------------------------------------------------------- loop
    def run(self, should_stop: Callable[[int], bool] | None = None) -> dict:
        """Train to ``total_steps`` (continuing from a resumed step) and return a summary.

        ``should_stop(step)``, asked after every step: True ends the run there, saved, as a time limit does
        (a service job's progress report and cancel check)."""
        from tqdm import tqdm

        main = self.dist.main
        writer = None
        log_file = None
        if main:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps(self.describe(), indent=2))
            log_file = open(self.out / "train_log.jsonl", "a" if self.resumed is not None else "w")
            if self.cfg.tensorboard:
                from torch.utils.tensorboard import SummaryWriter

                writer = SummaryWriter(str(self.out / "tensorboard"), purge_step=self.step or None)
        bar = tqdm(total=self.total_steps, initial=self.step, unit="step", file=sys.stderr, dynamic_ncols=True,
                   disable=not (main and self.cfg.progress))
        window: dict[str, list[float]] = {}
        history: list[dict] = []
        started = time.perf_counter()
        first_step = self.step
        window_start, window_steps = started, 0
        try:
            for batch in self.loader():
                want_images = writer is not None and (self.step % self.cfg.image_every == 0)
                scalars, extras = self.train_step(batch, keep_maps=False)
                window_steps += 1
                for k, v in scalars.items():
                    window.setdefault(k, []).append(v)
                out_of_time = self._out_of_time(started) or (should_stop is not None and bool(should_stop(self.step)))
                last = self.step >= self.total_steps or out_of_time
                if self.step % self.cfg.log_every == 0 or last or self.step == first_step + 1:
                    means = self._reduce({k: sum(v) / len(v) for k, v in window.items()})
                    now = time.perf_counter()
                    record = {"step": self.step, "epoch": (self.step - 1) // self.steps_per_epoch,
                              "phase": self.phase(self.step - 1),
                              "steps_per_s": window_steps / max(now - window_start, 1e-9),
                              "elapsed_s": now - started, **means}
                    window, window_start, window_steps = {}, now, 0
                    history.append(record)
                    if main:
                        log_file.write(json.dumps(record) + "\n")
                        log_file.flush()
                        if writer is not None:
                            for k, v in means.items():
                                writer.add_scalar(f"train/{k}", v, self.step)
                        bar.set_postfix(loss=f"{record['loss']:.4f}", photo=f"{record.get('photometric', 0):.4f}",
                                        phase=record["phase"], refresh=False)
                if want_images and main:
                    self._images(writer, extras, batch)
                if main and self.step % self.cfg.checkpoint_every == 0 and not last:
                    self.save()
                bar.update(1)
                if out_of_time and self.step < self.total_steps:
                    self.stopped_early = True
                    break
        finally:
            bar.close()
            if log_file is not None:
                log_file.close()
            if writer is not None:
                writer.close()
        model_id = self.save() if main else None
        if self.dist.world_size > 1:
            dist.barrier()
        elapsed = time.perf_counter() - started
        done = self.step - first_step
        return {
            "steps": self.step, "steps_this_run": done, "seconds": elapsed, "stopped_early": self.stopped_early,
            "steps_per_s": done / max(elapsed, 1e-9),
            "first": history[0] if history else None, "last": history[-1] if history else None,
            "checkpoint": str(self.out / "last.ckpt"), "model_id": model_id,
        }


def close_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
