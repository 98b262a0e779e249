"""``egomotion eval flow | depth | inliers`` (JSON on stdout) and ``egomotion report``.

Protocols and file formats: ``docs/evaluation.md``. (``eval odometry`` is in ``egomotion.cli.evaluate``.)
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import CommandParsers, UserError, output_folder

# ------------------------------------------------------------------------------------------ helpers


def _kitti_flow_dirs(gt: Path, gt_noc: str | None) -> tuple[Path, Path | None]:
    """A KITTI training folder (with flow_occ / flow_noc) stands for both ground truths."""
    if gt.is_dir() and (gt / "flow_occ").is_dir():
        noc = gt / "flow_noc"
        return gt / "flow_occ", Path(gt_noc) if gt_noc else (noc if noc.is_dir() else None)
    return gt, Path(gt_noc) if gt_noc else None


def _flow_tally(args: argparse.Namespace, mask_source: str | None):
    from ..evaluation.prediction_files import FLOW_EXTS, MASK_EXTS, pair_sources, read_flow_any, read_mask
    from ..evaluation.scoring import FlowTally

    gt_all, gt_noc = _kitti_flow_dirs(Path(args.gt), args.gt_noc)
    tally = FlowTally()
    sources = {"prediction": args.pred, "noc ground truth": gt_noc, "mask": mask_source}
    exts = {"prediction": FLOW_EXTS, "noc ground truth": FLOW_EXTS, "mask": MASK_EXTS}
    for name, gt_file, files in pair_sources(gt_all, sources, FLOW_EXTS, exts):
        pred, pred_valid = read_flow_any(files["prediction"])
        gt, valid = read_flow_any(gt_file)
        noc, noc_valid = read_flow_any(files["noc ground truth"]) if "noc ground truth" in files else (None, None)
        mask = read_mask(files["mask"]) if "mask" in files else None
        try:
            tally.add(name, pred, pred_valid, gt, valid, noc, noc_valid, mask=mask, resize=args.resize)
        except ValueError as exc:
            raise UserError(f"{files['prediction']}: {exc}") from None
    return tally, gt_all, gt_noc


def _calib_conversion(args: argparse.Namespace, name: str, width: int, height: int) -> dict:
    """Focal length and baseline of one image from a KITTI ``calib_cam_to_cam`` file (or a folder of
    them named by the image's first six characters, as KITTI 2015's ``000000.txt`` for ``000000_10``)."""
    from ..data.eigen import EigenSplitError, camera_from_cam_to_cam

    calib = Path(args.calib)
    path = calib / f"{name.split('_')[0]}.txt" if calib.is_dir() else calib
    try:
        camera = camera_from_cam_to_cam(path, width, height)
    except EigenSplitError as exc:
        raise UserError(f"--calib: {exc}") from None
    return {"focal": camera.fx, "baseline": camera.baseline, "doffs": float(args.doffs),
            "focal_from": str(path), "baseline_from": str(path)}


def _conversion(args: argparse.Namespace, width: int) -> dict:
    from ..evaluation.depth import KITTI_BASELINE_M, kitti_focal_for_width

    focal = args.focal
    if focal is None:
        try:
            focal = kitti_focal_for_width(width)
        except ValueError as exc:
            raise UserError(f"{exc} (--focal)") from None
    baseline = KITTI_BASELINE_M if args.baseline is None else args.baseline
    return {"focal": float(focal), "baseline": float(baseline), "doffs": float(args.doffs),
            "focal_from": "--focal" if args.focal is not None else f"KITTI focal for width {width}",
            "baseline_from": "--baseline" if args.baseline is not None else "KITTI 0.54 m"}


def _kind(explicit: str | None, path: Path) -> str:
    if explicit:
        return explicit
    return "disparity" if path.suffix.lower() == ".png" or path.is_dir() else "depth"


def _map_pairs(args: argparse.Namespace, mask_source: str | None):
    """Yield ``(name, pred_map, gt_map, mask)`` for single files, N-map files or folders."""
    from ..evaluation.prediction_files import MAP_EXTS, MASK_EXTS, pair_sources, read_mask, read_maps, read_masks

    gt_path, pred_path = Path(args.gt), Path(args.pred)
    if gt_path.is_file() and pred_path.is_file():
        gts = read_maps(gt_path, args.allow_pickle)
        preds = read_maps(pred_path, args.allow_pickle)
        if len(gts) != len(preds):
            raise UserError(f"{pred_path} has {len(preds)} maps but {gt_path} has {len(gts)}")
        masks = read_masks(mask_source) if mask_source else [None] * len(gts)
        if len(masks) != len(gts):
            raise UserError(f"{mask_source} has {len(masks)} masks but {gt_path} has {len(gts)} maps")
        for i, (p, g, m) in enumerate(zip(preds, gts, masks)):
            yield (gt_path.stem if len(gts) == 1 else f"{i:03d}"), p, g, m
        return
    exts = {"prediction": MAP_EXTS, "mask": MASK_EXTS}
    for name, gt_file, files in pair_sources(gt_path, {"prediction": pred_path, "mask": mask_source}, MAP_EXTS, exts):
        gts, preds = read_maps(gt_file, args.allow_pickle), read_maps(files["prediction"], args.allow_pickle)
        if len(gts) != 1 or len(preds) != 1:
            raise UserError(f"{gt_file.name}: in folders, every file must hold one map")
        yield name, preds[0], gts[0], (read_mask(files["mask"]) if "mask" in files else None)


def _depth_tally(args: argparse.Namespace, settings, mask_source: str | None):
    import numpy as np

    from ..evaluation.depth import disparity_to_depth
    from ..evaluation.scoring import DepthTally, prepare_depth, prepare_disparity, prepare_mask

    tally = DepthTally(tuple(settings), median_scaling=args.median_scaling)
    pred_kind, gt_kind = _kind(args.pred_kind, Path(args.pred)), _kind(args.gt_kind, Path(args.gt))
    conversion, conversions = None, {}
    for name, pred, gt, mask in _map_pairs(args, mask_source):
        height, width = gt.shape
        if (pred_kind, gt_kind) != ("depth", "depth"):
            if args.calib:
                conversion = _calib_conversion(args, name, width, height)
                conversions[name] = conversion
            elif conversion is None:
                conversion = _conversion(args, width)
        try:
            if mask is not None:
                mask = prepare_mask(mask, height, width, resize=args.resize)
            if pred_kind == "disparity":
                pred_disp, _ = prepare_disparity(pred, height, width, args.resize, name)
                if gt_kind == "disparity":
                    tally.add_disparity(name, pred_disp, gt, conversion["focal"], conversion["baseline"],
                                        conversion["doffs"], mask)
                    continue
                pred_depth = disparity_to_depth(pred_disp, conversion["focal"], conversion["baseline"],
                                                conversion["doffs"])
            else:
                pred_depth = prepare_depth(pred, height, width, name)
            if gt_kind == "disparity":
                gt_depth = disparity_to_depth(np.nan_to_num(gt), conversion["focal"], conversion["baseline"],
                                              conversion["doffs"])
            else:
                gt_depth = np.nan_to_num(gt)
            tally.add_depth(name, pred_depth, gt_depth, mask)
        except ValueError as exc:  # the scoring helpers often name the image already: say it once
            message = str(exc)
            raise UserError(message if message.startswith(f"{name}:") else f"{name}: {message}") from None
    return tally, {"pred_kind": pred_kind, "gt_kind": gt_kind,
                   "conversion": conversions if args.calib else conversion}


def _settings(args: argparse.Namespace):
    from ..evaluation.scoring import DepthSetting

    try:
        caps = [float(v) for v in str(args.cap).split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--cap must be metres, comma-separated, got {args.cap!r}") from None
    if not caps or any(c <= args.min_depth for c in caps):
        raise UserError(f"--cap must be above --min-depth ({args.min_depth}), got {args.cap!r}")
    crop = None if args.crop == "none" else args.crop
    return [DepthSetting(crop, cap, args.min_depth) for cap in caps]


def _print(out: dict) -> None:
    print(json.dumps(out, indent=2))


# ----------------------------------------------------------------------------------------- commands


def cmd_eval_flow(args: argparse.Namespace) -> int:
    tally, gt_all, gt_noc = _flow_tally(args, None)
    _print({"pred": str(args.pred), "gt": str(gt_all), "gt_noc": str(gt_noc) if gt_noc else None,
            **tally.summary(per_image=args.per_image)})
    return 0


def cmd_eval_depth(args: argparse.Namespace) -> int:
    tally, kinds = _depth_tally(args, _settings(args), None)
    _print({"pred": str(args.pred), "gt": str(args.gt), **kinds, **tally.summary(per_image=args.per_image)})
    return 0


def cmd_eval_inliers(args: argparse.Namespace) -> int:
    if args.kind == "flow":
        tally, gt_all, gt_noc = _flow_tally(args, args.mask)
        out = {"kind": "flow", "pred": str(args.pred), "gt": str(gt_all), "gt_noc": str(gt_noc) if gt_noc else None,
               "mask": str(args.mask), **tally.summary(per_image=args.per_image)}
    else:
        tally, kinds = _depth_tally(args, _settings(args), args.mask)
        out = {"kind": args.kind, "pred": str(args.pred), "gt": str(args.gt), "mask": str(args.mask), **kinds,
               **tally.summary(per_image=args.per_image)}
    _print(out)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from ..estimator_options import EstimatorOptions
    from ..report import ReportOptions, build_report

    if args.checkpoint_no_refinement and args.frontend != "learned":
        raise UserError("--checkpoint-no-refinement needs --frontend learned (it is the ablation's second model)")
    options = ReportOptions(
        data=Path(args.data), out=Path(args.out), frontend=args.frontend, checkpoint=args.checkpoint,
        checkpoint_no_refinement=args.checkpoint_no_refinement, max_frames=args.max_frames,
        max_images=args.max_images if args.max_images is not None else args.max_frames,
        lengths=tuple(float(v) for v in args.lengths.split(",") if v.strip()),
        estimator=EstimatorOptions.from_args(args),
        eigen_gt=Path(args.eigen_gt) if args.eigen_gt else None, allow_pickle=args.allow_pickle,
        panels=args.panels, quiet=args.quiet,
    )
    report = build_report(options)
    print(f"wrote {options.out / 'report.md'} and {options.out / 'report.json'}", file=sys.stderr)
    for name, reason in report["skipped"].items():
        print(f"  skipped {name}: {reason}", file=sys.stderr)
    if not (report["odometry"] or report["flow"] or report["depth"]):  # a wrong --data is not a success
        raise UserError(f"nothing under {args.data} could be evaluated (reasons above): the report has the "
                        "paper's tables only")
    return 0


# --------------------------------------------------------------------------------------- registration


def _add_depth_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred-kind", choices=["disparity", "depth"], default=None,
                   help="what --pred holds (default: disparity for .png and folders, depth for .npy/.npz)")
    p.add_argument("--gt-kind", choices=["disparity", "depth"], default=None,
                   help="what --gt holds (default as for --pred-kind; Middlebury's .npz is a disparity)")
    p.add_argument("--focal", type=float, default=None,
                   help="focal length in px for disparity <-> depth (default: KITTI's for the GT width)")
    p.add_argument("--baseline", type=float, default=None, help="stereo baseline in m (default 0.54, KITTI)")
    p.add_argument("--calib", default=None,
                   help="KITTI calib_cam_to_cam file, or a folder of them (000000.txt for 000000_10): focal length "
                        "and baseline per image from P_rect_02 / P_rect_03 (instead of --focal / --baseline)")
    p.add_argument("--doffs", type=float, default=0.0,
                   help="principal-point offset cx_right - cx_left in px (Middlebury), Z = f b / (d + doffs)")
    p.add_argument("--cap", default="80", help="depth cap(s) in m, comma-separated (default 80; Eigen uses 50 and 80)")
    p.add_argument("--min-depth", type=float, default=1e-3, help="minimum GT depth in m (default 0.001)")
    p.add_argument("--median-scaling", action="store_true",
                   help="scale predictions by median(gt)/median(pred) (monocular baselines only; stereo is metric)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="allow object arrays in .npz GT (monodepth2's gt_depths.npz); only for files you trust")


def register(parsers: CommandParsers) -> None:
    from .run import add_estimator_options

    flow = parsers.eval.add_parser("flow", help="flow EPE and Fl (KITTI 2015 protocol) of predictions (JSON)",
                                   description="EPE and Fl outliers (EPE > 3 px and > 5 %% of |gt|) over all valid "
                                               "GT pixels and, with noc GT, the non-occluded ones.")
    flow.add_argument("--pred", required=True, help="predicted flow: file (.png KITTI, .flo, .npy) or folder")
    flow.add_argument("--gt", required=True,
                      help="GT flow file or folder (flow_occ), or a KITTI training folder with flow_occ/flow_noc")
    flow.add_argument("--gt-noc", default=None, help="non-occluded GT (file or folder; KITTI flow_noc)")
    flow.add_argument("--resize", action="store_true", help="rescale predictions of another size to the GT's")
    flow.add_argument("--per-image", action="store_true", help="also print every image's errors")
    flow.set_defaults(func=cmd_eval_flow)

    depth = parsers.eval.add_parser("depth", help="Eigen depth metrics and disparity D1 of predictions (JSON)",
                                    description="abs rel, sq rel, RMSE, RMSE log, delta < 1.25^k with the Garg crop "
                                                "and a depth cap (metric: no median scaling); disparity EPE and D1 "
                                                "when prediction and GT are disparities.")
    depth.add_argument("--pred", required=True, help="predicted disparity or depth: file or folder")
    depth.add_argument("--gt", required=True, help="GT disparity or depth: file (.png, .npy, .npz) or folder")
    depth.add_argument("--crop", choices=["garg", "none"], default="garg", help="evaluation crop (default garg)")
    depth.add_argument("--resize", action="store_true", help="rescale disparity predictions of another size")
    depth.add_argument("--per-image", action="store_true", help="also print every image's errors")
    _add_depth_options(depth)
    depth.set_defaults(func=cmd_eval_depth)

    inl = parsers.eval.add_parser("inliers", help="flow / depth errors over RANSAC inliers only, with the inlier "
                                                  "fraction (JSON)",
                                  description="The paper's inlier-only tables: every metric over all pixels and over "
                                              "the inlier mask's pixels (masks are resized to the GT by nearest "
                                              "neighbour).")
    inl.add_argument("--kind", choices=["flow", "disparity", "depth"], required=True, help="what is evaluated")
    inl.add_argument("--mask", required=True, help="inlier mask(s): PNG (non-zero = inlier) or .npy, file or folder")
    inl.add_argument("--pred", required=True, help="prediction file or folder")
    inl.add_argument("--gt", required=True, help="ground-truth file or folder")
    inl.add_argument("--gt-noc", default=None, help="(flow) non-occluded GT")
    inl.add_argument("--crop", choices=["garg", "none"], default="none",
                     help="(depth) crop; default none, as the paper's inlier-only depth table")
    inl.add_argument("--resize", action="store_true", help="rescale predictions of another size")
    inl.add_argument("--per-image", action="store_true", help="also print every image's errors")
    _add_depth_options(inl)
    inl.set_defaults(func=cmd_eval_inliers)

    rep = parsers.root.add_parser(
        "report", help="run every evaluation the data allows and write report.md / report.json beside the paper's "
                       "tables",
        description="Odometry on ROOT/sequences/* with ground truth, KITTI 2015 flow / stereo depth / inlier "
                    "quality when ROOT holds KITTI 2015 training data, Eigen depth when ROOT holds KITTI raw "
                    "and the GT depths, the refinement ablation with two checkpoints, and model size. The "
                    "classical front end is always evaluated as its own rows.")
    rep.add_argument("--data", required=True, help="data ROOT (see docs/evaluation.md for the layouts found)")
    rep.add_argument("--out", type=output_folder, required=True, help="output folder")
    rep.add_argument("--checkpoint-no-refinement", default=None,
                     help="a second learned checkpoint trained without refinement losses (ablation rows)")
    rep.add_argument("--max-frames", type=int, default=None, help="at most N frames per odometry sequence")
    rep.add_argument("--max-images", type=int, default=None,
                     help="at most N images per KITTI 2015 / Eigen set, the first in split order "
                          "(default: --max-frames)")
    rep.add_argument("--lengths", default="10,20,30,40,50", help="t_rel segment lengths in metres")
    rep.add_argument("--eigen-gt", default=None, help="Eigen GT depth file (default: looked for under ROOT)")
    rep.add_argument("--allow-pickle", action="store_true", help="allow monodepth2's pickled gt_depths.npz")
    rep.add_argument("--panels", type=int, default=3, help="qualitative panels per front end (default 3)")
    rep.add_argument("--quiet", action="store_true", help="no progress output")
    add_estimator_options(rep)
    rep.set_defaults(func=cmd_report)
