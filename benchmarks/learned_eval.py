"""Accuracy of the learned front end beside the classical one, on the same frames (``python -m benchmarks.learned --eval``).

    python -m benchmarks.learned --eval [--checkpoint C] [--loco 00=C,06=C,...] [--ablation NAME=C ...]
                                        [--sizes 448x128,native] [--max-frames N] [--out runs/learned_eval]

Sections (each a table, all of them in ``OUT/summary.json``):

* odometry: every stereo clip with ground truth under the data root, at each size, with the exact refinement and
  with the paper's linear-only pipeline, learned (the shipped model, or ``--checkpoint``) and classical:
  t_rel / r_rel (10-50 m segments), ATE, path-length ratio, mean inlier ratio, frames/s (one process);
* leave-one-clip-out: for ``--loco CLIP=CKPT`` (a model trained without that clip's sequence), that model on that
  clip at 448x128, exact and linear, beside the same figures of the main model and of classical;
* ablations: each ``--ablation NAME=CKPT`` on every clip at 448x128 with the exact refinement, and pooled;
* dense accuracy: flow EPE / Fl (all ground-truth pixels) on Middlebury's "other" pairs, learned against DIS;
  disparity EPE / D1 (error > 3 px and > 5 %) on the KITTI 2015 pair at the model's size (448x128) and on Middlebury
  Motorcycle at its own size, learned against SGBM (SGBM's holes filled from the nearest valid pixel, as the KITTI
  devkit does for sparse methods; its density printed beside).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from benchmarks.common import StereoClip, discover_stereo_clips, format_table, machine_description, markdown_table
from egomotion.evaluation.odometry import DEFAULT_LENGTHS as LENGTHS  # 10-50 m: our extracts are 28-84 m long

SIZES = ("448x128", "native")


def odometry_row(clip: StereoClip, frontend: str, checkpoint: str | None, size: str, linear_only: bool, out: Path,
                 max_frames: int | None, label: str | None = None) -> dict:
    """One ``egomotion run`` (the real pipeline, one process) of ``clip``; its metrics as a row."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.pipeline import run_sequence

    sequence = open_kitti_sequence(clip.root, clip.sequence).truncated(max_frames)
    estimator = EstimatorOptions(frontend=frontend, checkpoint=checkpoint, size=size, linear_only=linear_only).build()
    mode = "linear" if linear_only else "exact"
    label = label or frontend
    result = run_sequence(sequence, estimator, out / clip.name / f"{label}-{size}-{mode}", lengths=LENGTHS,
                          overlays=1, plots=False)
    m = result.metrics or {}
    motions = result.motions
    return {"clip": clip.name, "model": label, "frontend": frontend, "model_id": estimator.frontend.model_id,
            "size": size, "mode": mode, "frames": len(sequence), "t_rel_percent": m.get("t_rel_percent"),
            "r_rel_deg_per_100m": m.get("r_rel_deg_per_100m"), "ate_rmse_m": m.get("ate_rmse_m"),
            "path_length_ratio": m.get("path_length_ratio"), "no_estimate": sum(not x.ok for x in motions),
            "inlier_ratio": float(np.mean([x.inlier_ratio for x in motions])) if motions else None,
            "fps": len(motions) / max(result.wall_s, 1e-9)}


def odometry_rows(clips: list[StereoClip], checkpoint: str | None, sizes: tuple[str, ...], out: Path,
                  max_frames: int | None, modes: tuple[bool, ...] = (False, True)) -> list[dict]:
    """Learned and classical on every clip, size and mode (exact refinement, linear only)."""
    rows = []
    for clip in clips:
        for size in sizes:
            for linear_only in modes:
                for frontend in ("learned", "classical"):
                    rows.append(odometry_row(clip, frontend, checkpoint if frontend == "learned" else None, size,
                                             linear_only, out, max_frames))
                    print_progress(rows[-1])
    return rows


def print_progress(row: dict) -> None:
    print(f"  {row['clip']} {row['model']} {row['size']} {row['mode']}: t_rel {row['t_rel_percent']} %, "
          f"path x{row['path_length_ratio']}, {row['fps']:.1f} frames/s", flush=True)


def pooled_t_rel(rows: list[dict]) -> float | None:
    """The mean t_rel over clips (each clip once; a simple summary for the ablation table)."""
    values = [r["t_rel_percent"] for r in rows if r["t_rel_percent"] is not None]
    return float(np.mean(values)) if values else None


# ----------------------------------------------------------------------------------------------- dense accuracy
@dataclass
class DensePredictor:
    """The learned networks run fully convolutionally at a chosen size (multiple of 16), in torch."""

    networks: object

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) the networks were trained at."""
        return tuple(self.networks.config.input_size)

    @classmethod
    def load(cls, checkpoint: str | None) -> "DensePredictor":
        from egomotion.models.checkpoint import load_checkpoint
        from egomotion.models.default_model import default_checkpoint

        networks = load_checkpoint(checkpoint or default_checkpoint(), with_optimizer=False).networks
        networks.eval()
        return cls(networks)

    def _tensor(self, image: np.ndarray, width: int, height: int) -> torch.Tensor:
        from egomotion.images import to_gray

        if self.networks.config.image_channels == 1:
            image = to_gray(image)
        elif image.ndim == 2:
            image = np.repeat(image[:, :, None], 3, axis=2)
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        if image.ndim == 2:
            image = image[:, :, None]
        return torch.from_numpy(image.transpose(2, 0, 1)[None].astype(np.float32) / 255.0)

    def flow(self, image0: np.ndarray, image1: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Flow at the images' resolution (HxWx2 px), the network run at ``size``."""
        height, width = image0.shape[:2]
        pair = torch.cat((self._tensor(image0, *size), self._tensor(image1, *size)), dim=1)
        with torch.inference_mode():
            flow = self.networks.flow(pair)[0][0].numpy().transpose(1, 2, 0)
        flow = cv2.resize(flow, (width, height), interpolation=cv2.INTER_LINEAR)
        return flow * np.array([width / size[0], height / size[1]], dtype=np.float32)

    def disparity(self, left: np.ndarray, right: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Left disparity at the images' resolution (HxW px), the network run at ``size``."""
        height, width = left.shape[:2]
        image = self._tensor(left, *size)
        if self.networks.config.disparity_input == "stereo":
            image = torch.cat((image, self._tensor(right, *size)), dim=1)
        with torch.inference_mode():
            disp = self.networks.disparity(image)[0][0, 0].numpy()
        return cv2.resize(disp, (width, height), interpolation=cv2.INTER_LINEAR) * (width / size[0])


def own_size(image: np.ndarray) -> tuple[int, int]:
    """The image's (width, height) rounded to the networks' multiple of 16."""
    height, width = image.shape[:2]
    return max(16, round(width / 16) * 16), max(16, round(height / 16) * 16)


def middlebury_flow_rows(data_root: Path, predictor: DensePredictor) -> list[dict]:
    """Flow EPE / Fl on every Middlebury "other" pair with ground truth, learned (at the image's own size) and DIS."""
    from egomotion.data.flo import read_flo
    from egomotion.evaluation.flow import flow_errors
    from egomotion.frontends.classical import ClassicalFrontend
    from egomotion.images import read_image, to_gray

    root = data_root / "middlebury_flow_other_gt"
    classical = ClassicalFrontend()
    rows = []
    for gt_file in sorted((root / "other-gt-flow").glob("*/flow10.flo")):
        scene = gt_file.parent.name
        images = [read_image(root / "other-data" / scene / f"frame{i}.png") for i in (10, 11)]
        gt, valid = read_flo(gt_file)
        learned = predictor.flow(images[0], images[1], own_size(images[0]))
        dis, _ = classical.flow(to_gray(images[0]), to_gray(images[1]))
        for name, pred in (("learned", learned), ("DIS (classical)", dis)):
            errors = flow_errors(pred, gt, valid)
            rows.append({"set": f"Middlebury {scene}", "method": name, "epe": errors.epe, "fl_percent": errors.fl_percent})
    return rows


def disparity_rows(data_root: Path, predictor: DensePredictor) -> list[dict]:
    """Disparity EPE / D1: the KITTI 2015 pair at the model's own input size (as the pipeline runs it: 448x128 for
    the shipped model) and Middlebury Motorcycle at its own size, learned against SGBM at the same size (holes
    filled from the nearest valid pixel; density beside)."""
    from egomotion.evaluation.depth import disparity_errors
    from egomotion.evaluation.flow import fill_invalid
    from egomotion.frontends.classical import ClassicalFrontend
    from egomotion.images import read_image, to_gray

    sets = []
    kitti = data_root / "kitti2015_stereo_000046" / "training"
    if kitti.is_dir():
        raw = cv2.imread(str(kitti / "disp_occ_0" / "000046_10.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
        gt = np.where(raw > 0, raw / 256.0, 0.0).astype(np.float32)
        sets.append(("KITTI 2015 000046", read_image(kitti / "image_2" / "000046_10.png"),
                     read_image(kitti / "image_3" / "000046_10.png"), gt, predictor.input_size))
    moto = data_root / "middlebury2014_motorcycle_quarter"
    if moto.is_dir():
        left = read_image(moto / "motorcycle_left.png")
        gt = np.load(moto / "motorcycle_disp.npz")["arr_0"].astype(np.float32)
        gt = np.where(np.isfinite(gt), gt, 0.0).astype(np.float32)
        sets.append(("Middlebury Motorcycle", left, read_image(moto / "motorcycle_right.png"), gt, own_size(left)))
    classical = ClassicalFrontend()
    rows = []
    for name, left, right, gt, size in sets:
        height, width = left.shape[:2]
        learned = predictor.disparity(left, right, size)
        small = [cv2.resize(to_gray(im), size, interpolation=cv2.INTER_AREA) for im in (left, right)]
        sgbm, valid = classical.disparity(*small)
        density = float(valid.mean())
        sgbm = fill_invalid(sgbm, valid) if valid.any() else sgbm
        sgbm = cv2.resize(sgbm.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR) * (width / size[0])
        for method, pred in (("learned", learned), ("SGBM (classical)", sgbm)):
            errors = disparity_errors(pred, gt)
            rows.append({"set": name, "size": f"{size[0]}x{size[1]}", "method": method, "epe": errors.epe,
                         "d1_percent": errors.d1_percent, "density": 1.0 if method == "learned" else density})
    return rows


# ----------------------------------------------------------------------------------------------------- driver
def parse_named(values: list[str] | None) -> list[tuple[str, str]]:
    """``NAME=PATH`` items (comma-separated or repeated), in order; a name may come more than once."""
    named: list[tuple[str, str]] = []
    for value in values or []:
        for item in value.split(","):
            if item.strip():
                name, sep, path = item.partition("=")
                if not sep or not path:
                    raise SystemExit(f"expected NAME=CHECKPOINT, got {item!r}")
                named.append((name.strip(), path.strip()))
    return named


def clip_for(name: str, clips: list[StereoClip]) -> StereoClip:
    """The clip whose sequence or folder name is ``name``."""
    for clip in clips:
        if name in (clip.sequence, clip.name):
            return clip
    raise SystemExit(f"no stereo clip {name!r} under the data root (have {', '.join(c.sequence for c in clips)})")


def run_eval(args) -> dict:
    """The whole evaluation (see the module docstring); prints each table and writes ``OUT/summary.json``."""
    data_root = Path(args.data_root)
    clips = discover_stereo_clips(data_root)
    out = Path(args.out)
    sizes = tuple(s for s in args.sizes.split(",") if s)
    print(f"{machine_description()}; checkpoint {args.checkpoint or 'the shipped model'}")
    summary: dict = {"machine": machine_description(), "checkpoint": args.checkpoint}
    format_table_ = markdown_table if args.markdown else format_table
    columns = ["clip", "model", "size", "mode", "t_rel %", "r_rel deg/100m", "ATE m", "path ratio", "inliers", "fps"]

    def table(rows: list[dict]) -> str:
        return format_table_(columns, [[r["clip"], r["model"], r["size"], r["mode"], r["t_rel_percent"],
                                       r["r_rel_deg_per_100m"], r["ate_rmse_m"], r["path_length_ratio"],
                                       r["inlier_ratio"], r["fps"]] for r in rows])

    if not args.skip_odometry:
        rows = odometry_rows(clips, args.checkpoint, sizes, out / "odometry", args.max_frames)
        summary["odometry"] = rows
        print("\nodometry (t_rel over 10-50 m segments)\n" + table(rows), flush=True)
    loco = parse_named(args.loco)
    if loco:
        rows = []
        for name, checkpoint in loco:
            clip = clip_for(name, clips)
            folder = Path(checkpoint).parent
            stage = f"{folder.parent.name}/{folder.name}"  # the run and the recipe's stage, e.g. loco06/paper-448
            for linear_only in (False, True):
                rows.append(odometry_row(clip, "learned", checkpoint, "448x128", linear_only, out / "loco",
                                         args.max_frames, label=f"without {clip.sequence} ({stage})"))
                print_progress(rows[-1])
        summary["leave_one_clip_out"] = rows
        print("\nleave-one-clip-out (each model trained without the clip it is run on)\n" + table(rows), flush=True)
    ablations = parse_named(args.ablation)
    if ablations:
        rows = []
        for name, checkpoint in ablations:
            for clip in clips:
                rows.append(odometry_row(clip, "learned", checkpoint, "448x128", False, out / "ablation",
                                         args.max_frames, label=name))
                print_progress(rows[-1])
        summary["ablation"] = rows
        pooled = {name: pooled_t_rel([r for r in rows if r["model"] == name]) for name, _ in ablations}
        summary["ablation_mean_t_rel"] = pooled
        print("\nablation (448x128, exact refinement)\n" + table(rows))
        print("mean t_rel over the clips: " + ", ".join(f"{k} {v:.2f} %" for k, v in pooled.items() if v is not None),
              flush=True)
    if not args.skip_dense:
        predictor = DensePredictor.load(args.checkpoint)
        flow = middlebury_flow_rows(data_root, predictor)
        disparity = disparity_rows(data_root, predictor)
        summary["flow"], summary["disparity"] = flow, disparity
        print("\nflow (Middlebury other, all ground-truth pixels)\n"
              + format_table_(["set", "method", "EPE px", "Fl %"],
                             [[r["set"], r["method"], r["epe"], r["fl_percent"]] for r in flow]))
        means = {m: float(np.mean([r["epe"] for r in flow if r["method"] == m])) for m in {r["method"] for r in flow}}
        summary["flow_mean_epe"] = means
        print("mean EPE: " + ", ".join(f"{k} {v:.3f} px" for k, v in sorted(means.items())))
        print("\ndisparity (all ground-truth pixels)\n"
              + format_table_(["set", "size", "method", "EPE px", "D1 %", "density"],
                             [[r["set"], r["size"], r["method"], r["epe"], r["d1_percent"], r["density"]]
                              for r in disparity]), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"\nsummary {out / 'summary.json'}")
    return summary


def add_arguments(parser) -> None:
    """``--eval``'s options on ``benchmarks.learned``'s parser."""
    parser.add_argument("--checkpoint", default=None, help="the learned model (default: the shipped one)")
    parser.add_argument("--loco", action="append", default=None, metavar="CLIP=CKPT",
                        help="leave-one-clip-out models: CLIP (sequence or folder name) = a model trained without it")
    parser.add_argument("--ablation", action="append", default=None, metavar="NAME=CKPT",
                        help="ablation models to run on every clip at 448x128")
    parser.add_argument("--sizes", default=",".join(SIZES), help="processing sizes for the odometry table")
    parser.add_argument("--max-frames", type=int, default=None, help="frames per clip (all)")
    parser.add_argument("--skip-odometry", action="store_true")
    parser.add_argument("--skip-dense", action="store_true")
    parser.add_argument("--out", default="runs/learned_eval")
    parser.add_argument("--markdown", action="store_true", help="print the tables as Markdown (for docs/)")
