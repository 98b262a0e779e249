"""Geometry speed: RANSAC (57k points x 100 hypotheses), the batched refit, exact refinement, synthetic rendering.

    python -m benchmarks.ransac [--repeats 30] [--threads N]
    python -m benchmarks.ransac --exact-study [--size 448x128|native]

Prints median and best wall time per call. Target: RANSAC <= 15 ms for 57k points x 100
hypotheses at 448x128 on the 2-core CPU. On a shared machine the wall-clock figures are noisy: compare
the best ("min") column and the CPU-time column; the load average is printed at the top. RANSAC and the exact
refinement are numpy; ``--threads`` sets torch's threads for the batched refit (training's).

``--exact-study`` measures the exact refinement's options (weighting, depth caps, robust loss,
re-selection, subsample size) on real KITTI: the bundled 06 sample and, when ``../shared/data`` is
there, the 00 extract, with the classical front end; it prints t_rel / r_rel over 10-50 m segments and
the mean per-frame translation error for each option (docs/geometry.md quotes its output).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Callable

import numpy as np
import torch

from egomotion.data.synthetic import render_sequence
from egomotion.geometry import (ExactRefinementConfig, RansacConfig, ransac_motion_field, refine_pose_exact,
                                refit_motion, so3_exp)
from egomotion.geometry import ransac as ransac_module

from .common import REPO, SHARED_DATA

SAMPLE = REPO / "egomotion" / "sample" / "kitti"


def _time(fn: Callable[[], object], repeats: int) -> tuple[float, float, float]:
    """(median wall, best wall, median CPU) in ms. CPU time (all threads of this process) is not
    inflated by waiting for a core, so on a shared machine it is the closer estimate of an idle run
    when torch runs single-threaded."""
    fn()  # warm-up (allocations, lazy init)
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
    return statistics.median(wall), min(wall), statistics.median(cpu)


def _row(name: str, figures: tuple[float, float, float], note: str = "") -> None:
    print(f"  {name:<54s} median {figures[0]:7.2f} ms  min {figures[1]:7.2f} ms  cpu {figures[2]:7.2f} ms  {note}")


def _arrays(frame):
    flow = np.ascontiguousarray(frame.flow.transpose(2, 0, 1), dtype=np.float32)
    return flow, frame.disparity.astype(np.float32), frame.flow_valid & frame.disparity_valid


def _study_configs() -> list[tuple[str, ExactRefinementConfig | None]]:
    E = ExactRefinementConfig
    return [
        ("linear only (motion field)", None),
        ("exact, defaults", E()),
        ("  uniform weights", E(weighting="uniform")),
        ("  uniform weights, max depth 40 m", E(weighting="uniform", max_depth_m=40.0)),
        ("  uniform weights, max depth 25 m", E(weighting="uniform", max_depth_m=25.0)),
        ("  max depth 40 m", E(max_depth_m=40.0)),
        ("  disparity sigma 1.0 px", E(disparity_noise_px=1.0)),
        ("  disparity sigma 0.25 px", E(disparity_noise_px=0.25)),
        ("  Cauchy loss", E(loss="cauchy")),
        ("  Huber 0.5 px", E(loss_scale_px=0.5)),
        ("  Huber 2.0 px", E(loss_scale_px=2.0)),
        ("  no re-selection", E(reselect_threshold_px=None)),
        ("  re-select at 0.5 px", E(reselect_threshold_px=0.5)),
        ("  re-select at 2.0 px", E(reselect_threshold_px=2.0)),
        ("  10000 points", E(max_points=10000)),
        ("  all points", E(max_points=None)),
    ]


def exact_study(size: str) -> None:
    """Exact refinement options on real KITTI clips with the classical front end (see the module doc)."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.evaluation.odometry import segment_errors
    from egomotion.estimator import map_camera
    from egomotion.frontends.classical import ClassicalFrontend
    from egomotion.images import resize
    from egomotion.poses import accumulate

    clips = [(SAMPLE, "06")]
    extract = SHARED_DATA / "kitti_odom_00_stereo_f000-099"
    if extract.is_dir():
        clips.append((extract, "00"))
    frontend = ClassicalFrontend()
    for root, name in clips:
        sequence = open_kitti_sequence(root, name)
        gt = np.asarray(sequence.gt_poses)
        cam = sequence.camera if size == "native" else sequence.camera.scaled(*map(int, size.split("x")))
        steps = []
        for i in range(len(gt) - 1):
            a, b = sequence.frame(i), sequence.frame(i + 1)
            images = [a.left, a.right, b.left]
            if size != "native":
                images = [resize(image, cam.width, cam.height) for image in images]
            out = frontend.predict(*images, cam)
            flow = np.ascontiguousarray(out.flow.transpose(2, 0, 1), dtype=np.float32)
            disparity, valid = out.disparity.astype(np.float32), out.valid_mask()
            steps.append((flow, disparity, valid, ransac_motion_field(flow, disparity, map_camera(cam, disparity),
                                                                      valid=valid)))
        print(f"\nKITTI {name}, {len(steps)} steps at {cam.width}x{cam.height}, classical front end; "
              "t_rel/r_rel over 10-50 m segments (step 1)")
        for label, config in _study_configs():
            poses, t_err, ms = [], [], []
            for (flow, disparity, valid, linear), k in zip(steps, range(len(steps))):
                T = np.eye(4)
                if config is None:
                    T[:3, :3], T[:3, 3] = so3_exp(linear.w), linear.v
                else:
                    start = time.perf_counter()
                    e = refine_pose_exact(flow, disparity, linear.inlier_mask, map_camera(cam, disparity),
                                          so3_exp(linear.w), linear.v, config, valid=valid)
                    ms.append((time.perf_counter() - start) * 1e3)
                    T[:3, :3], T[:3, 3] = e.rotation, e.translation
                poses.append(T)
                t_err.append(np.linalg.norm(T[:3, 3] - (np.linalg.inv(gt[k]) @ gt[k + 1])[:3, 3]))
            seg = segment_errors(gt, accumulate(poses), lengths=[10, 20, 30, 40, 50], step=1)
            print(f"  {label:<36s} t_rel {np.mean(seg.t_err) * 100:5.2f} %  r_rel {np.degrees(np.mean(seg.r_err)) * 100:5.2f}"
                  f" deg/100m  step error {np.mean(t_err) * 100:5.2f} cm  {statistics.median(ms) if ms else 0:6.1f} ms")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--exact-study", action="store_true", help="accuracy of the exact refinement's options")
    parser.add_argument("--size", default="448x128", help="processing size for --exact-study (WxH or native)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.exact_study:
        exact_study(args.size)
        return
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} (shared machine: figures are noisy)")

    start = time.perf_counter()
    frames = render_sequence(2, 448, 128, seed=0)
    print(f"synthetic render 448x128: {(time.perf_counter() - start) / 2 * 1e3:.0f} ms/frame (incl. GT and occlusion casts)")
    frame = frames[0]
    cam = frame.camera
    flow, disparity, valid = _arrays(frame)
    # Every pixel valid (57344 points) with 30 % gross outliers, as in the speed target above.
    rng = np.random.default_rng(0)
    dense_disp = np.where(disparity > 0, disparity, np.float32(1.0))
    dense_flow = np.where(rng.random(disparity.shape) < 0.3, flow + np.float32(15.0), flow)
    n = dense_disp.size

    print(f"\nRANSAC, {n} points x 100 hypotheses (448x128, all pixels valid)")
    _row("ransac_motion_field (count, 2 refits)", _time(lambda: ransac_motion_field(dense_flow, dense_disp, cam),
                                                         args.repeats), "target <= 15 ms")
    _row("ransac_motion_field (msac)", _time(lambda: ransac_motion_field(
        dense_flow, dense_disp, cam, config=RansacConfig(scoring="msac")), args.repeats))
    _row("ransac_motion_field (max_points=20000)", _time(lambda: ransac_motion_field(
        dense_flow, dense_disp, cam, config=RansacConfig(max_points=20000)), args.repeats))

    # Stage breakdown, calling the same internal steps ransac_motion_field runs.
    index = np.arange(n)
    _row("  stage: per-point rows", _time(lambda: ransac_module._Points(index, dense_flow, dense_disp, cam),
                                          args.repeats))
    points = ransac_module._Points(index, dense_flow, dense_disp, cam)
    samples = rng.integers(0, n, (150, 3))
    _row("  stage: 150 minimal 6x6 solves + conditioning", _time(
        lambda: ransac_module._minimal_solutions(points, samples, 1e6), args.repeats))
    theta, ok = ransac_module._minimal_solutions(points, samples, 1e6)
    theta = theta[ok][:100]
    _row("  stage: quadratic-form coefficients", _time(lambda: points.coefficients(1.0), args.repeats))
    coeff = points.coefficients(1.0)
    _row("  stage: scoring 100 hypotheses (fused matmul)", _time(
        lambda: ransac_module._score(coeff, theta, "count", 4096), args.repeats))
    inliers = points.squared_residuals(theta[0]) < 1.0
    pixels = ransac_module._ValidPixels(index, dense_flow, dense_disp, cam, points=points)
    _row("  stage: one least-squares refit + re-threshold", _time(
        lambda: points.squared_residuals(pixels.least_squares(inliers)) < 1.0, args.repeats))

    print("\nrefit_motion, batch 4 at 128x448 (the trainer's refinement loss)")
    flow4 = torch.from_numpy(flow).expand(4, 2, 128, 448).contiguous()
    disp4 = torch.from_numpy(disparity).expand(4, 1, 128, 448).contiguous()
    mask4 = torch.from_numpy(valid).expand(4, 1, 128, 448).contiguous()
    k = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline]).expand(4, 5)
    with torch.no_grad():
        _row("float32 forward", _time(lambda: refit_motion(flow4, disp4, mask4, k), args.repeats))

    def forward_backward():
        f = flow4.clone().requires_grad_(True)
        d = disp4.clone().requires_grad_(True)
        v, w = refit_motion(f, d, mask4, k)
        (v.sum() + w.sum()).backward()

    _row("float32 forward + backward", _time(forward_backward, args.repeats))

    print("\nexact refinement (448x128 synthetic, rendered rigid flow)")
    linear = ransac_motion_field(flow, disparity, cam, valid=valid)
    R0, t0 = so3_exp(linear.w), linear.v
    n_in = int(linear.inlier_mask.sum())
    default = ExactRefinementConfig()

    def label(config: ExactRefinementConfig) -> str:  # from the values, so the rows stay true to the defaults
        selection = (f"{config.reselect_rounds} re-selection rounds" if config.reselect_threshold_px is not None
                     else "no re-selection")
        return f"{'defaults: ' if config == default else ''}{config.max_points or 'all'} points a round, {selection}"

    for config in (default, ExactRefinementConfig(max_points=10000), ExactRefinementConfig(reselect_threshold_px=None),
                   ExactRefinementConfig(reselect_threshold_px=None, max_points=10000)):
        name = label(config)
        result = refine_pose_exact(flow, disparity, linear.inlier_mask, cam, R0, t0, config, valid=valid)
        err = float(np.linalg.norm(result.translation - frame.pose[:3, 3]))
        _row(name, _time(lambda: refine_pose_exact(flow, disparity, linear.inlier_mask, cam, R0, t0, config,
                                                   valid=valid), args.repeats),
             f"{result.iterations} it, t err {err:.1e} m ({n_in} linear inliers)")
    t_lin = float(np.linalg.norm(linear.v - frame.pose[:3, 3]))
    print(f"  linear (motion-field) translation error on the same frame: {t_lin:.3f} m of {frame.pose[2, 3]:.2f} m")


if __name__ == "__main__":
    main()
