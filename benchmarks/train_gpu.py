"""One command: train on the stereo extracts, then evaluate the learned front end against the classical one.

    python -m benchmarks.train_gpu [--out runs/train_gpu] [--steps N] [--time-limit S] [--data-root DIR]

Sized for one H100 in under 8 minutes: on CUDA the defaults are 448x128, batch 16, bf16 autocast, at most
6000 steps or 330 s of training (whichever comes first), refinement from 16 % of the steps (the paper's
8/50), then the evaluation (about a minute on the CPU side). On a CPU the defaults shrink to 20 steps at
224x64, batch 2, so the same command finishes in a minute or two (tests/train/test_train.py runs it with 2 steps).

It prints the device, steps/s and the loss curve, saves ``OUT/last.ckpt`` (+ ``train_log.jsonl``), runs
``egomotion run``'s pipeline with the learned front end (onnxruntime on the CPU) and the classical one on
every stereo extract with ground truth under the data root (``../shared/data``: KITTI 00 f0-99, 06 f0-50),
prints t_rel / r_rel / ATE side by side and writes ``OUT/summary.json``.

Note: the networks are trained and evaluated on the same extracts (no labels are used in training, but
it is still test-time training); docs/training.md says how to read the numbers.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from benchmarks.common import SHARED_DATA, discover_stereo_clips, format_table, machine_description


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.train_gpu", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/train_gpu")
    parser.add_argument("--data-root", default=str(SHARED_DATA), help="folder holding the KITTI extracts")
    parser.add_argument("--steps", type=int, default=None, help="training steps (CUDA 6000, CPU 20)")
    parser.add_argument("--time-limit", type=float, default=None, help="training seconds at most (CUDA 330)")
    parser.add_argument("--batch-size", type=int, default=None, help="samples per step (CUDA 16, CPU 2)")
    parser.add_argument("--size", default=None, help="training size WxH (CUDA 448x128, CPU 224x64)")
    parser.add_argument("--lr", type=float, default=1e-3,
                        help="Adam learning rate (default 1e-3: a short run; the trainer's own default is 1e-4)")
    parser.add_argument("--no-refinement", action="store_true")
    parser.add_argument("--from", dest="init", default=None, metavar="CKPT",
                        help="start from these weights ('default': the model shipped in the package); default: new ones")
    parser.add_argument("--eval-frames", type=int, default=None, help="frames per extract to evaluate (all)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    return parser.parse_args(argv)


def evaluate(checkpoint: Path, clips, out: Path, max_frames: int | None) -> list[dict]:
    """Both front ends on every clip through the real pipeline at 448x128 with the exact refinement; one row per
    (clip, front end) (benchmarks.learned_eval's rows)."""
    from benchmarks.learned_eval import odometry_row

    return [odometry_row(clip, frontend, str(checkpoint) if frontend == "learned" else None, "448x128", False,
                         out / "eval", max_frames)
            for clip in clips for frontend in ("learned", "classical")]


def beats_classical(rows: list[dict]) -> list[str]:
    """Clips where the learned front end has the lower ATE (and a t_rel no worse)."""
    wins = []
    for clip in sorted({r["clip"] for r in rows}):
        by = {r["frontend"]: r for r in rows if r["clip"] == clip}
        a, b = by.get("learned"), by.get("classical")
        if a and b and a["ate_rmse_m"] is not None and b["ate_rmse_m"] is not None:
            t_ok = a["t_rel_percent"] is None or b["t_rel_percent"] is None or a["t_rel_percent"] <= b["t_rel_percent"]
            if a["ate_rmse_m"] < b["ate_rmse_m"] and t_ok:
                wins.append(clip)
    return wins


def resolve_init(value: str | None) -> str | None:
    """``--from``: a checkpoint path, ``default`` for the shipped model, or None (new weights)."""
    if value == "default":
        from egomotion.models.default_model import default_checkpoint

        return str(default_checkpoint())
    return value


def main(argv: list[str] | None = None) -> dict:
    from egomotion.estimator_options import parse_size
    from egomotion.train.config import TrainConfig
    from egomotion.train.trainer import Trainer, choose_device

    args = parse_args(argv)
    device = choose_device(args.device)
    cuda = device.type == "cuda"
    if args.threads:
        torch.set_num_threads(args.threads)
    steps = args.steps or (6000 if cuda else 20)
    limit = args.time_limit if args.time_limit is not None else (330.0 if cuda else None)
    size = parse_size(args.size or ("448x128" if cuda else "224x64"))
    batch = args.batch_size or (16 if cuda else 2)
    clips = discover_stereo_clips(args.data_root)
    if not clips:
        raise SystemExit(f"no stereo extracts with ground truth under {args.data_root}")
    out = Path(args.out)
    print(f"device {device} ({torch.cuda.get_device_name(device) if cuda else machine_description()})")
    print(f"training on {', '.join(c.name for c in clips)}: {steps} steps max"
          f"{f' / {limit:.0f} s' if limit else ''}, {size[0]}x{size[1]}, batch {batch}, "
          f"refinement {'off' if args.no_refinement else 'from 16 % of the steps'}")
    sys.stdout.flush()
    config = TrainConfig(data=sorted({str(c.root) for c in clips}), sequences=sorted({c.sequence for c in clips}),
                         out=str(out), size=size, batch_size=batch, steps=steps, time_limit_s=limit, lr=args.lr,
                         refinement=not args.no_refinement, device=str(device), log_every=max(1, steps // 40),
                         image_every=max(1, steps // 10), checkpoint_every=10 ** 9, progress=False,
                         threads=args.threads, init=resolve_init(args.init))
    started = time.perf_counter()
    trainer = Trainer(config)
    summary = trainer.run()
    train_s = time.perf_counter() - started
    print(f"trained {summary['steps']} steps in {summary['seconds']:.1f} s: {summary['steps_per_s']:.2f} steps/s"
          f"{' (time limit reached)' if summary['stopped_early'] else ''}")
    curve = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    print(format_table(["step", "phase", "loss", "photometric", "inliers"],
                       [[r["step"], r["phase"], r["loss"], r.get("photometric"), r.get("inlier_fraction")] for r in curve]))
    print(f"checkpoint {summary['checkpoint']} (model_id {summary['model_id']})")
    sys.stdout.flush()

    t0 = time.perf_counter()
    rows = evaluate(Path(summary["checkpoint"]), clips, out, args.eval_frames)
    eval_s = time.perf_counter() - t0
    print(format_table(["clip", "frontend", "frames", "t_rel %", "r_rel deg/100m", "ATE m", "no est.", "fps"],
                       [[r["clip"], r["frontend"], r["frames"], r["t_rel_percent"], r["r_rel_deg_per_100m"],
                         r["ate_rmse_m"], r["no_estimate"], r["fps"]] for r in rows]))
    wins = beats_classical(rows)
    print(f"learned beats classical on: {', '.join(wins) if wins else 'no extract'}")
    result = {"device": str(device), "steps": summary["steps"], "steps_per_s": summary["steps_per_s"],
              "train_seconds": train_s, "eval_seconds": eval_s, "model_id": summary["model_id"],
              "checkpoint": summary["checkpoint"], "loss_curve": curve, "evaluation": rows,
              "beats_classical_on": wins, "config": trainer.describe()}
    (out / "summary.json").write_text(json.dumps(result, indent=2))
    print(f"total {time.perf_counter() - started:.1f} s; summary {out / 'summary.json'}")
    return result


if __name__ == "__main__":
    main()
