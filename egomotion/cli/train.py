"""``egomotion train``, ``train-recipe``, ``adapt``, ``ship-model``, ``model-info`` and ``export-onnx``."""
from __future__ import annotations

import argparse
import json
import sys

from . import CommandParsers, UserError, output_folder


def _size(text: str) -> tuple[int, int]:
    from ..estimator_options import parse_size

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
        ransac_threshold=args.threshold, loss=loss, teacher=args.teacher, teacher_weight=args.teacher_weight,
        photometric_from_step=args.photometric_from_step, disparity_input=args.disparity_input,
        geometric_augment=args.geometric_augment, flow_sequences=parse_sequences(args.flow_sequences) or [],
        mirrored=args.mirrored, synthetic=args.synthetic, guided_inputs=args.guided_inputs,
    )


def cmd_train(args: argparse.Namespace) -> int:
    from ..data.kitti import DatasetError
    from ..train.trainer import ResumeError, Trainer, close_distributed

    try:
        trainer = Trainer(config_from_args(args))
    except (DatasetError, ResumeError, ValueError) as exc:  # the trainer's ValueErrors name a bad setting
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


def cmd_train_recipe(args: argparse.Namespace) -> int:
    from ..data.kitti import DatasetError
    from ..train.config import TrainConfig
    from ..train.recipe import run_recipe
    from ..train.splits import parse_sequences
    from ..train.trainer import ResumeError

    base = TrainConfig(data=list(args.data), out=args.out, sequences=parse_sequences(args.sequences), channels=1,
                       flow_sequences=parse_sequences(args.flow_sequences) or [],
                       disparity_input="stereo", seed=args.seed, threads=args.threads, tensorboard=False,
                       progress=not args.quiet, log_every=50, checkpoint_every=250, max_gap=args.max_gap,
                       mirrored=args.mirrored, synthetic=args.synthetic)
    try:
        result = run_recipe(base, time_limit_s=args.time_limit)
    except (DatasetError, ResumeError, ValueError) as exc:
        raise UserError(str(exc)) from None
    print(json.dumps(result))
    if not result["finished"]:
        print("time limit reached: run the same command again to continue", file=sys.stderr)
    return 0


def cmd_adapt(args: argparse.Namespace) -> int:
    from ..data.kitti import DatasetError
    from ..models.checkpoint import CheckpointError
    from ..train.adapt import adapt

    try:
        result = adapt(args.data, args.sequence, args.out, args.minutes, init=args.init,
                       teacher_weight=args.teacher_weight, threads=args.threads, seed=args.seed,
                       progress=not args.quiet)
    except (DatasetError, CheckpointError, ValueError) as exc:
        raise UserError(str(exc)) from None
    change = result.photometric_after / result.photometric_before - 1.0
    print(f"photometric loss {result.photometric_before:.4f} -> {result.photometric_after:.4f} ({change:+.1%}) "
          f"after {result.steps} steps in {result.seconds:.0f} s", file=sys.stderr)
    print(f"wrote {result.checkpoint} (model_id {result.model_id}, from {result.initial_model_id}); "
          f"use it with: egomotion run --frontend learned --checkpoint {result.checkpoint}", file=sys.stderr)
    print(json.dumps(result.to_dict()))
    return 0


def _load_weights(path: str):
    """A checkpoint's networks (no optimizer state), or a one-line ``UserError`` naming what is wrong with the file."""
    from ..models.checkpoint import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(path, with_optimizer=False)
    except CheckpointError as exc:
        raise UserError(str(exc)) from None


def cmd_ship_model(args: argparse.Namespace) -> int:
    import torch

    from ..models.checkpoint import save_checkpoint
    from ..models.default_model import DEFAULT_MODEL_PATH

    ckpt = _load_weights(args.checkpoint)
    out = args.out or DEFAULT_MODEL_PATH
    record = {"shipped_from": ckpt.model_id, "source_step": ckpt.step, "recipe": ckpt.train.get("config", {})}
    model_id = save_checkpoint(out, ckpt.networks, step=ckpt.step, train=record,
                               dtype=None if args.fp32 else torch.float16)
    print(json.dumps({"model_id": model_id, "path": str(out), "from": ckpt.model_id}))
    return 0


def cmd_model_info(args: argparse.Namespace) -> int:
    """JSON: the networks of ``--checkpoint``, of the model that ships (no flag), or of an untrained network
    with ``--channels`` inputs (the architecture against the paper's)."""
    from ..models.checkpoint import CheckpointError, read_header
    from ..models.default_model import default_checkpoint
    from ..models.networks import NetworkConfig, model_info

    if args.channels is not None:
        if args.checkpoint:
            raise UserError("give --checkpoint or --channels, not both (--channels describes an untrained network)")
        print(json.dumps({"model_id": None, "checkpoint": None,
                          **model_info(NetworkConfig(image_channels=args.channels))}))
        return 0
    try:
        path = args.checkpoint or default_checkpoint()
        header = read_header(path)
    except CheckpointError as exc:
        raise UserError(str(exc)) from None
    info = model_info(NetworkConfig.from_dict(header["network"]))
    print(json.dumps({"model_id": header.get("model_id"), "checkpoint": str(path), "shipped": not args.checkpoint,
                      "step": header.get("step"), "image_channels": info["config"]["image_channels"], **info}))
    return 0


def cmd_export_onnx(args: argparse.Namespace) -> int:
    from ..models.onnx_export import write_onnx

    ckpt = _load_weights(args.checkpoint)
    paths = write_onnx(ckpt.networks, args.out, ckpt.model_id)
    print(json.dumps({"model_id": ckpt.model_id, **{k: str(v) for k, v in paths.items()}}))
    return 0


def _add_pair_options(parser: argparse.ArgumentParser, max_gap: int = 1, mirrored: bool = False,
                      synthetic: int = 0) -> None:
    """The options that widen the training pairs: frame gaps, mirrored sequences, synthetic streets."""
    parser.add_argument("--max-gap", type=int, default=max_gap,
                        help=f"t1 - t0 in frames is 1..MAX_GAP (default {max_gap})")
    mirror = parser.add_mutually_exclusive_group()
    mirror.add_argument("--mirrored", dest="mirrored", action="store_true", default=mirrored,
                        help="also play every stereo sequence mirrored (cameras swapped, images flipped)"
                             + (" (the default)" if mirrored else ""))
    mirror.add_argument("--no-mirrored", dest="mirrored", action="store_false", help="no mirrored sequences")
    parser.add_argument("--synthetic", type=int, default=synthetic, metavar="N",
                        help=f"mix in N rendered synthetic streets labelled with their exact flow and disparity "
                             f"(needs the teacher; default {synthetic})")


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    """The options every training command beside ``train`` takes: threads, seed, progress bar, output folder."""
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--out", type=output_folder, required=True, help="output folder")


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
    _add_pair_options(train)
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
    train.add_argument("--teacher", action="store_true",
                       help="also fit the classical front end's pseudo-labels (FB-checked DIS flow, SGBM disparity; "
                            "no ground truth): the warm start that makes training converge on a CPU")
    train.add_argument("--teacher-weight", type=float, default=1.0, help="weight of the pseudo-label loss (default 1)")
    train.add_argument("--photometric-from-step", type=int, default=0,
                       help="with --teacher: the pseudo-label loss alone before this step, then the paper's losses too")
    train.add_argument("--flow-sequences", default=None,
                       help="left-only sequences (e.g. 07) whose temporal pairs train the flow network on the "
                            "teacher's labels; teacher-only runs (--photometric-from-step = --steps)")
    train.add_argument("--geometric-augment", action="store_true",
                       help="teacher phase: random zoom-and-crop and mirrored flow pairs, labels moved with them")
    train.add_argument("--guided-inputs", type=float, default=0.0, metavar="P",
                       help="teacher phase: this fraction of the flow samples with the t+1 image pre-warped by a "
                            "guess of the flow and the residual as label, as the pipeline's guided flow (default 0)")
    train.add_argument("--disparity-input", default="left", choices=["left", "stereo"],
                       help="a new model's disparity network sees the left image (the paper) or the stereo pair")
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

    recipe = parsers.root.add_parser(
        "train-recipe", help="train the default model's recipe (pseudo-label warm start, then the paper's losses)",
        description="The stages that made the shipped model (egomotion/train/recipe.py, docs/training.md): "
                    "OUT/<stage>/last.ckpt each; a rerun skips finished stages and resumes an unfinished one.")
    recipe.add_argument("--data", action="append", required=True, metavar="ROOT", help="dataset root; repeatable")
    recipe.add_argument("--sequences", default=None, help="comma-separated sequence names, or a file of names")
    recipe.add_argument("--flow-sequences", default=None,
                        help="left-only sequences (e.g. 07) for the flow network in the teacher stages")
    recipe.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="training time of this call at most; run again to continue")
    _add_pair_options(recipe, max_gap=3, mirrored=True, synthetic=9)
    _add_run_options(recipe)
    recipe.set_defaults(func=cmd_train_recipe)

    adapt = parsers.root.add_parser(
        "adapt", help="fine-tune the learned model on your own unlabelled stereo sequence (self-supervised)",
        description="The paper's losses and RANSAC refinement losses on the sequence's own stereo pairs, from the "
                    "shipped model (or --from), for --minutes of training; no ground truth is read. Writes "
                    "OUT/model.ckpt (for egomotion run --checkpoint) and OUT/adapt.json, and prints the "
                    "photometric loss before and after.")
    adapt.add_argument("--data", required=True, metavar="PATH",
                       help="the recording: a KITTI odometry root, a ROS bag with one pair of image topics, a EuRoC "
                            "folder or a stereo folder with its calibration file in it (docs/your-camera.md)")
    adapt.add_argument("--sequence", default=None, help="a KITTI root's sequence (may be left out where it holds one)")
    adapt.add_argument("--minutes", type=float, default=5.0, help="training minutes (default 5)")
    adapt.add_argument("--from", dest="init", default=None, metavar="CKPT",
                       help="the checkpoint to start from (default: the model shipped in the package)")
    adapt.add_argument("--teacher-weight", type=float, default=0.1,
                       help="weight of the classical front end's pseudo-labels beside the paper's losses "
                            "(default 0.1, as the recipe's last stage; 0: the paper's losses alone)")
    _add_run_options(adapt)
    adapt.set_defaults(func=cmd_adapt)

    ship = parsers.root.add_parser(
        "ship-model", help="write a checkpoint's weights (float16, no optimizer state) as the package's default model")
    ship.add_argument("--checkpoint", required=True,
                      help="the trained checkpoint (e.g. OUT/guided-448/last.ckpt, the recipe's last stage)")
    ship.add_argument("--out", default=None, help="where to write it (default: the package's default model file)")
    ship.add_argument("--fp32", action="store_true", help="keep float32 weights")
    ship.set_defaults(func=cmd_ship_model)

    info = parsers.root.add_parser("model-info", help="model_id, input channels, parameter counts and bottleneck "
                                                      "of the model that ships, or of a checkpoint (JSON)")
    info.add_argument("--checkpoint", default=None, help="describe this checkpoint's networks (default: the model "
                                                         "that ships, egomotion/models/default)")
    info.add_argument("--channels", type=int, choices=[1, 3], default=None,
                      help="describe an untrained network with this many input channels instead (the architecture "
                           "against the paper's)")
    info.set_defaults(func=cmd_model_info)

    export = parsers.root.add_parser("export-onnx", help="write flow.onnx and disparity.onnx from a checkpoint")
    export.add_argument("--checkpoint", required=True)
    export.add_argument("--out", type=output_folder, required=True, help="output folder")
    export.set_defaults(func=cmd_export_onnx)
