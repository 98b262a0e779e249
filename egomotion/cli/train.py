"""``egomotion train``, ``egomotion model-info`` and ``egomotion export-onnx``."""
from __future__ import annotations

import argparse
import json
import sys

from . import CommandParsers, UserError, output_folder


def _size(text: str) -> tuple[int, int]:
    from ..estimator import parse_size

    size = parse_size(text)
    if size is None:
        raise UserError("--size must be WIDTHxHEIGHT for training (e.g. 448x128), not 'native'")
    return size


def config_from_args(args: argparse.Namespace):
    """The :class:`TrainConfig` the ``train`` flags describe."""
    from ..losses.unsupervised import LossConfig
    from ..train.config import TrainConfig
    from ..train.splits import parse_sequences

    if args.steps is not None and args.epochs is not None:
        raise UserError("give --steps or --epochs, not both")
    loss = LossConfig(alpha=args.alpha, lambda1=args.lambda1, lambda2=args.lambda2)
    return TrainConfig(
        data=list(args.data), out=args.out, sequences=parse_sequences(args.sequences), exclude=list(args.exclude),
        paper_exclusions=not args.no_paper_exclusions, exclude_radius=args.exclude_radius, cameras=args.cameras,
        size=_size(args.size), channels=args.channels, resize=args.resize, max_gap=args.max_gap,
        batch_size=args.batch_size, epochs=args.epochs if args.epochs is not None else 50, steps=args.steps,
        time_limit_s=args.time_limit,
        refine_from_epoch=args.refine_from_epoch, refine_from_step=args.refine_from_step,
        refinement=not args.no_refinement, lr=args.lr, augment=not args.no_augment, seed=args.seed,
        device=args.device, amp=args.amp, workers=args.workers, threads=args.threads, log_every=args.log_every,
        image_every=args.image_every, checkpoint_every=args.checkpoint_every, resume=args.resume, init=args.init,
        tensorboard=not args.no_tensorboard, progress=not args.quiet, ransac_hypotheses=args.hypotheses,
        ransac_threshold=args.threshold, loss=loss,
    )


def cmd_train(args: argparse.Namespace) -> int:
    from ..data.kitti import DatasetError
    from ..train.trainer import Trainer, close_distributed

    try:
        trainer = Trainer(config_from_args(args))
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    try:
        if trainer.dist.main:
            d = trainer.describe()
            print(f"training on {d['pairs']} pairs from {len(d['sources'])} sequence(s), {d['total_steps']} steps "
                  f"({d['steps_per_epoch']} a epoch), refinement from step {d['refine_from_step']}, "
                  f"device {d['device']}{' (bf16 AMP)' if d['amp'] else ''}, world size {d['world_size']}",
                  file=sys.stderr)
            if trainer.resumed is not None:
                print(f"resumed from {trainer.resumed.path} at step {trainer.step}", file=sys.stderr)
        summary = trainer.run()
    finally:
        close_distributed()
    if trainer.dist.main:
        print(json.dumps({k: summary[k] for k in ("steps", "steps_per_s", "checkpoint", "model_id")}))
    return 0


def cmd_model_info(args: argparse.Namespace) -> int:
    from ..models.checkpoint import CheckpointError, read_header
    from ..models.networks import NetworkConfig, model_info

    if args.checkpoint:
        try:
            header = read_header(args.checkpoint)
        except CheckpointError as exc:
            raise UserError(str(exc)) from None
        config = NetworkConfig.from_dict(header["network"])
        info = model_info(config)
        info["model_id"] = header.get("model_id")
        info["step"] = header.get("step")
    else:
        info = model_info(NetworkConfig(image_channels=args.channels))
    print(json.dumps(info))
    return 0


def cmd_export_onnx(args: argparse.Namespace) -> int:
    from ..models.checkpoint import CheckpointError, load_checkpoint
    from ..models.onnx_export import write_onnx

    try:
        ckpt = load_checkpoint(args.checkpoint, with_optimizer=False)
    except CheckpointError as exc:
        raise UserError(str(exc)) from None
    paths = write_onnx(ckpt.networks, args.out, ckpt.model_id)
    print(json.dumps({"model_id": ckpt.model_id, **{k: str(v) for k, v in paths.items()}}))
    return 0


def register(parsers: CommandParsers) -> None:
    train = parsers.root.add_parser(
        "train", help="train the flow and disparity networks without labels (paper's losses + RANSAC refinement)",
        description="Unsupervised training on rectified stereo sequences (KITTI odometry or raw layout). "
                    "Writes OUT/train_log.jsonl, OUT/last.ckpt, OUT/config.json and OUT/tensorboard/. "
                    "Multi-GPU / multi-process: run under torchrun.")
    train.add_argument("--data", action="append", required=True, metavar="ROOT",
                       help="dataset root (KITTI odometry: ROOT/sequences/SS; raw: ROOT/YYYY_MM_DD/...); repeatable")
    train.add_argument("--sequences", default=None,
                       help="comma-separated sequence/drive names, or a file of names (default: all found)")
    train.add_argument("--exclude", action="append", default=[], metavar="FILE",
                       help="frames to leave out (Eigen / KITTI 2012-2015 / 'SEQ FRAME' lines); repeatable")
    train.add_argument("--no-paper-exclusions", action="store_true",
                       help="KITTI raw: do not drop the Eigen test split and KITTI 2012/2015 frames")
    train.add_argument("--exclude-radius", type=int, default=0, help="also drop frames this close to excluded ones")
    train.add_argument("--cameras", default="auto", choices=["auto", "gray", "color"])
    train.add_argument("--size", default="448x128", help="training size WIDTHxHEIGHT, multiples of 16 (default 448x128)")
    train.add_argument("--channels", type=int, choices=[1, 3], default=None,
                       help="network input channels (default: 1 if all images are grey, else 3)")
    train.add_argument("--resize", default="area", choices=["area", "bilinear"],
                       help="area (as the estimator does at inference; default) or bilinear (the paper)")
    train.add_argument("--max-gap", type=int, default=1, help="t1 - t0 in frames is 1..MAX_GAP (default 1)")
    train.add_argument("--batch-size", type=int, default=4, help="samples (two stereo pairs each) per rank")
    length = train.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, default=None, help="optimizer steps in all")
    length.add_argument("--epochs", type=int, default=None, help="passes over the pairs (default 50, the paper)")
    train.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                       help="stop (and save) after this much training time")
    train.add_argument("--refine-from-epoch", type=int, default=8,
                       help="refinement losses from this epoch (default 8, the paper); with --steps the same 8/50 fraction")
    train.add_argument("--refine-from-step", type=int, default=None, help="refinement losses from this step")
    train.add_argument("--no-refinement", action="store_true", help="base losses only (the paper's ablation)")
    train.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (halved at 60%% and 80%% of the run)")
    train.add_argument("--alpha", type=float, default=0.15, help="photometric weight; SSIM gets 1-alpha (default 0.15)")
    train.add_argument("--lambda1", type=float, default=0.01, help="consistency weight (default 0.01)")
    train.add_argument("--lambda2", type=float, default=0.05, help="smoothness weight (default 0.05)")
    train.add_argument("--hypotheses", type=int, default=100, help="RANSAC hypotheses per step (default 100)")
    train.add_argument("--threshold", type=float, default=1.0, help="RANSAC inlier threshold, px (default 1)")
    train.add_argument("--no-augment", action="store_true", help="no photometric augmentation")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--device", default="auto", help="auto (CUDA if present), cpu, cuda, cuda:N")
    train.add_argument("--amp", default="auto", choices=["auto", "on", "off"], help="bf16 autocast of the networks (auto: on CUDA and on CPUs with AVX512-BF16 / AMX)")
    train.add_argument("--workers", type=int, default=None, help="data loader workers (default 0 on CPU, 8 on CUDA)")
    train.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    train.add_argument("--log-every", type=int, default=10, help="steps per train_log.jsonl line")
    train.add_argument("--image-every", type=int, default=200, help="steps between TensorBoard images")
    train.add_argument("--checkpoint-every", type=int, default=500, help="steps between OUT/last.ckpt saves")
    train.add_argument("--resume", action="store_true", help="continue from OUT/last.ckpt (step, weights, optimizer)")
    train.add_argument("--init", default=None, metavar="CKPT", help="start from these weights (fresh optimizer)")
    train.add_argument("--no-tensorboard", action="store_true")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.add_argument("--out", type=output_folder, required=True, help="output folder")
    train.set_defaults(func=cmd_train)

    info = parsers.root.add_parser("model-info", help="parameter counts and bottleneck of the networks (JSON)")
    info.add_argument("--checkpoint", default=None, help="describe this checkpoint's networks")
    info.add_argument("--channels", type=int, choices=[1, 3], default=3, help="input channels without a checkpoint")
    info.set_defaults(func=cmd_model_info)

    export = parsers.root.add_parser("export-onnx", help="write flow.onnx and disparity.onnx from a checkpoint")
    export.add_argument("--checkpoint", required=True)
    export.add_argument("--out", type=output_folder, required=True, help="output folder")
    export.set_defaults(func=cmd_export_onnx)
