"""Speed of the learned front end: a training step, each network's inference, the learned pipeline end to end;
with ``--eval``, its accuracy beside the classical front end instead (:mod:`benchmarks.learned_eval`).

    python -m benchmarks.learned [--repeats 10] [--threads N] [--frames 30]
    python -m benchmarks.learned --eval [--checkpoint C] [--loco 06=C,...] [--ablation NAME=C ...]

At 448x128 on real KITTI 06 frames:

* training step, batch 4 samples (each two stereo pairs: 16 flow pairs and 8 disparity images through the
  networks), both networks, refinement on: the whole ``Trainer.train_step``, and its parts (networks
  forward + backward alone, the base loss, RANSAC + refinement). Also batch 1 (4 flow pairs, 2 images).
  Target: <= 1.2 s for batch 4 on this 2-core CPU.
* inference per network, batch 1: eager torch, eager channels-last, onnxruntime.
* end to end: ``Estimator.step`` with ``LearnedFrontend`` (onnxruntime) over the extract's frames, with and
  without the exact SE(3) refinement. Target: >= 25 frames/s.

The networks are untrained (fresh weights): speed does not depend on the weights, except RANSAC, whose
work is fixed (100 hypotheses, all valid pixels scored). On a shared machine the figures are noisy: the
load average is printed first; compare medians and minima.
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from benchmarks.common import SHARED_DATA, machine_description
from egomotion.odometry import default_processes


def _time(fn: Callable[[], object], repeats: int, warmup: int = 2) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times), min(times)


def _row(name: str, figures: tuple[float, float], note: str = "") -> None:
    print(f"  {name:<58s} median {figures[0]:8.1f} ms   min {figures[1]:8.1f} ms  {note}", flush=True)


def bench_training(data: Path, repeats: int) -> None:
    from egomotion.losses.refinement import refinement_loss
    from egomotion.losses.unsupervised import StereoPairs, base_loss
    from egomotion.train.config import TrainConfig
    from egomotion.train.trainer import Trainer

    print("training step at 448x128 (real KITTI 06 pairs, refinement on; bf16 autocast of the networks where the "
          "trainer uses it)")
    with tempfile.TemporaryDirectory() as out:
        for batch_size in (4, 1):
            trainer = Trainer(TrainConfig(data=[str(data)], out=out, batch_size=batch_size, steps=10 ** 6,
                                          refine_from_step=0, tensorboard=False, progress=False,
                                          threads=torch.get_num_threads()))
            batch = next(iter(trainer.loader()))
            what = f"batch {batch_size} ({4 * batch_size} flow pairs, {2 * batch_size} disparity images)"
            _row(f"train_step, {what}", _time(lambda: trainer.train_step(batch), repeats, warmup=1),
                 "target <= 1200 ms" if batch_size == 4 else "")
            pairs = StereoPairs(*(batch[k] for k in ("left0", "right0", "left1", "right1")))
            nets = trainer.networks

            fmt = trainer.memory_format  # as the trainer feeds them

            def networks_only():
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=trainer.amp):  # as train_step runs them
                    flows = nets.flow(pairs.flow_inputs().contiguous(memory_format=fmt))
                    disps = nets.disparity(pairs.disparity_inputs().contiguous(memory_format=fmt))
                (flows[0].mean() + disps[0].mean() + sum(f.mean() for f in flows[1:] + disps[1:])).backward()

            _row(f"  networks forward + backward alone, batch {batch_size}", _time(networks_only, repeats, 1))
            with torch.no_grad():
                flows = nets.flow(pairs.flow_inputs())
                disps = nets.disparity(pairs.disparity_inputs())
            flows = [f.float().contiguous().requires_grad_() for f in flows]
            disps = [d.float().contiguous().requires_grad_() for d in disps]

            def base():
                base_loss(pairs, flows, disps, trainer.cfg.loss)[0].backward()

            def refine():
                out = refinement_loss(pairs.left0, pairs.right0, pairs.left1, flows[0][:batch_size],
                                      disps[0][:batch_size, :1], batch["intrinsics"], trainer.ransac_config(),
                                      trainer.cfg.loss)
                (out.flow_loss + out.disparity_loss).backward()

            _row(f"  base loss forward + backward, batch {batch_size}", _time(base, repeats, 1))
            _row(f"  RANSAC + refinement losses fwd + bwd, batch {batch_size}", _time(refine, repeats, 1))


def bench_inference(repeats: int) -> None:
    from egomotion.models import NetworkConfig, Networks
    from egomotion.models.onnx_export import export_onnx
    from egomotion.models.onnx_runner import OnnxNetworks

    print("inference per network at 448x128, batch 1 (3-channel input)")
    nets = Networks.build(NetworkConfig(image_channels=3)).eval()
    x = torch.rand(1, 3, 128, 448)
    pair = torch.cat((x, x.roll(2, -1)), dim=1)
    with torch.inference_mode():
        _row("flow, eager torch", _time(lambda: nets.flow(pair), repeats))
        _row("disparity, eager torch", _time(lambda: nets.disparity(x), repeats))
        nets.flow.to(memory_format=torch.channels_last)
        nets.disparity.to(memory_format=torch.channels_last)
        pair_cl, x_cl = pair.contiguous(memory_format=torch.channels_last), x.contiguous(memory_format=torch.channels_last)
        _row("flow, eager torch channels_last", _time(lambda: nets.flow(pair_cl), repeats))
        _row("disparity, eager torch channels_last", _time(lambda: nets.disparity(x_cl), repeats))
    nets.flow.to(memory_format=torch.contiguous_format)
    nets.disparity.to(memory_format=torch.contiguous_format)
    runner = OnnxNetworks(export_onnx(nets), threads=torch.get_num_threads())
    a, b = x.numpy(), x.roll(2, -1).numpy()
    _row(f"flow, onnxruntime ({torch.get_num_threads()} threads)", _time(lambda: runner.flow(a, b), repeats))
    _row(f"disparity, onnxruntime ({torch.get_num_threads()} threads)", _time(lambda: runner.disparity(a), repeats))


def bench_pipeline(data: Path, frames: int, processes: int = 1) -> None:
    """Frames/s of ``egomotion run --frontend learned --processes N`` (estimate_sequence: frames read from disk,
    stages overlapped, the pairs shared by ``processes`` processes), with the shipped model (untrained weights
    where the package has none: the networks cost the same, the geometry's time depends on what they predict)."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.models import NetworkConfig, Networks, save_checkpoint
    from egomotion.odometry import estimate_sequence

    sequence = open_kitti_sequence(data, "06").truncated(frames + 1)
    print(f"learned pipeline end to end at 448x128 ({len(sequence) - 1} frame pairs of KITTI 06, read from disk, "
          f"{processes} process(es))")
    from egomotion.models.default_model import DEFAULT_MODEL_PATH

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.ckpt"
        if DEFAULT_MODEL_PATH.is_file():  # the shipped model: the geometry's time depends on what it predicts
            path = DEFAULT_MODEL_PATH
        else:  # the same untrained weights every run
            torch.manual_seed(0)
            save_checkpoint(path, Networks.build(NetworkConfig(image_channels=1)))
        print(f"  model {path.name}")
        runs = [("learned", False), ("learned", True), ("classical", False)]  # classical: the same frames, beside
        for frontend, linear_only in runs:
            checkpoint = str(path) if frontend == "learned" else None
            estimator = EstimatorOptions(frontend=frontend, checkpoint=checkpoint, linear_only=linear_only).build()
            estimate_sequence(sequence.truncated(3), estimator)  # warm-up
            stages: dict[str, list[float]] = {}
            start = time.perf_counter()
            motions = estimate_sequence(sequence, estimator, processes=processes)
            fps = len(motions) / (time.perf_counter() - start)
            for motion in motions:
                for k, v in motion.timings_ms.items():
                    stages.setdefault(k, []).append(v)
            detail = ", ".join(f"{k} {np.median(v):.1f}" for k, v in stages.items())
            label = f"{frontend}, " + ("linear only (paper)" if linear_only else "exact SE(3) refinement (default)")
            print(f"  {label:<40s} {fps:6.1f} frames/s   (target >= 25)   median ms: {detail}", flush=True)
    print(f"  (stage threads: {machine_description()})")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.learned", description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None, help="torch / onnxruntime threads (default: torch's)")
    parser.add_argument("--frames", type=int, default=30, help="frame pairs for the end-to-end figure")
    parser.add_argument("--skip-train", action="store_true")
    parser.add_argument("--data-root", default=str(SHARED_DATA))
    parser.add_argument("--processes", type=int, default=default_processes(),
                        help="processes sharing the pipeline's pairs, as `egomotion run --processes` (default: one "
                             "per core up to 8, here %(default)s)")
    parser.add_argument("--eval", action="store_true", help="accuracy instead of speed (benchmarks.learned_eval)")
    from benchmarks.learned_eval import add_arguments, run_eval

    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.eval:
        run_eval(args)
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    data = Path(args.data_root) / "kitti_odom_06_stereo_f000-050"
    print(f"{machine_description()}; load average {os.getloadavg()[0]:.2f}")
    bench_inference(args.repeats)
    if not args.skip_train:  # before the pipeline, whose EstimatorOptions set one thread per stage
        bench_training(data, max(3, args.repeats // 2))
    bench_pipeline(data, args.frames, args.processes)


if __name__ == "__main__":
    main()
