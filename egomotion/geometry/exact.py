"""Exact rigid refinement of the RANSAC pose (beyond the paper).

The motion field is the first-order expansion of a rigid motion; at KITTI speeds (~1 m per frame) it
biases the translation. Starting from the linear estimate, this module minimises the exact
reprojection error of the inlier pixels:

    X  = (fx b / d) [(u - cx)/fx, (v - cy)/fy, 1]          back-projection at t (disparity d)
    X' = R^T (X - t)                                        into camera t+1, T(t->t+1) = [R | t]
    r  = pi(X') - (u + flow_u, v + flow_v)                  pi(X) = (fx X/Z + cx, fy Y/Z + cy)

by Levenberg-Marquardt on SE(3). The unknown is the inverse pose ``P = T^-1 = [Rp | tp]`` (so that
``X' = Rp X + tp``) with the left perturbation ``X' <- exp([phi]x) X' + rho``, whose Jacobian
``dX'/d(rho, phi) = [I, -[X']x]`` is the simplest possible. Residuals are robustly weighted (IRLS,
Huber or Cauchy) and, by default, whitened by a per-point noise model: a disparity error ``sigma_d``
moves the reprojection by ``sigma_d * |d pi / d d|``, which is large where the parallax is large
(near the image border for forward motion) and, in pixels, *not* larger for far points -- depth noise
grows with Z^2, but a far point's reprojection depends on depth only through ``t / Z``. See
docs/geometry.md for the measurements behind the defaults.

Optionally the inliers are re-selected with the exact model (a threshold on the exact residual over
all valid pixels) and the pose refined again on them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from .arrays import as_array
from .so3 import so3_exp


@dataclass
class ExactRefinementConfig:
    """Settings of :func:`refine_pose_exact`."""

    # Defaults measured on KITTI 06 and 00 with the classical front end (docs/geometry.md, "Exact refinement").
    iterations: int = 10  # LM iterations per round (each is one linear solve); 4-6 are typical
    loss: str = "huber"  # "huber", "cauchy" or "l2"
    loss_scale_px: float = 1.0  # robust-loss scale on the (whitened) residual, pixels
    max_points: int | None = 2000  # random subsample of the inliers per round (None: all); 10k or all: same t_rel
    reselect_threshold_px: float | None = 1.0  # re-select inliers by exact residual < this; None keeps the mask
    # re-select + refine rounds after the first refinement: the re-selection keeps converging over the rounds, most
    # for large motions, so 4 rounds (with 2000 points a round and 10000 probes, the time of 2) give a lower t_rel at
    # both sizes and on faster drives (docs/benchmarks.md, "Tuning log")
    reselect_rounds: int = 4
    # Adaptive re-selection: the threshold is min(reselect_threshold_px, max(reselect_min_px, k * sigma)), sigma a
    # robust estimate of the residual noise of the current inliers (median |r| / 1.1774, the Rayleigh median).
    # 3 sigma lowers r_rel at 448x128 for the same t_rel and leaves native unchanged (its noise puts 3 sigma near
    # 1 px; docs/benchmarks.md, "Tuning log"). None: the fixed reselect_threshold_px.
    reselect_sigmas: float | None = 3.0
    reselect_min_px: float = 0.25
    # The re-selections between rounds only choose where the next round's max_points come from, so they test a
    # random subset of this many usable pixels (None: all); the final mask always tests every usable pixel.
    reselect_points: int | None = 10000
    weighting: str = "disparity_noise"  # "disparity_noise" (whiten by the noise model) or "uniform"
    flow_noise_px: float = 0.5  # sigma of the flow, pixels (noise model)
    disparity_noise_px: float = 0.5  # sigma of the disparity, pixels (noise model)
    max_depth_m: float | None = None  # ignore points farther than this (None: no cap; caps cost rotation accuracy)
    min_disparity: float = 0.0  # pixels with disparity <= this are invalid
    min_points: int = 20  # fewer usable inliers: not ok (keep the linear estimate)
    tolerance: float = 1e-7  # stop when the update's norm (m, rad) is below this (0.1 um, 0.1 urad)
    seed: int | None = 0  # subsampling seed; None: nondeterministic

    def __post_init__(self) -> None:
        if self.loss not in ("huber", "cauchy", "l2"):
            raise ValueError(f"loss must be 'huber', 'cauchy' or 'l2', got {self.loss!r}")
        if self.weighting not in ("disparity_noise", "uniform"):
            raise ValueError(f"weighting must be 'disparity_noise' or 'uniform', got {self.weighting!r}")
        if not self.loss_scale_px > 0:
            raise ValueError(f"loss_scale_px must be > 0, got {self.loss_scale_px}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.reselect_sigmas is not None and not self.reselect_sigmas > 0:
            raise ValueError(f"reselect_sigmas must be > 0 or None, got {self.reselect_sigmas}")


@dataclass
class ExactResult:
    """Outcome of :func:`refine_pose_exact`; when not ``ok``, ``rotation``/``translation`` are the input pose."""

    ok: bool
    rotation: np.ndarray  # (3, 3) float64, R of T(t->t+1)
    translation: np.ndarray  # (3,) float64, t of T(t->t+1), metres
    inlier_mask: np.ndarray  # (H, W) bool
    reason: str | None = None
    iterations: int = 0  # LM iterations run, all rounds together
    num_inliers: int = 0
    rms_px: float = float("nan")  # RMS exact residual of the final inliers, pixels


class _Problem:
    """Back-projected points (3, N) and their matched pixels, numpy, in the dtype of the inputs.

    Numpy: the refinement is a CPU loop of ~30 small vector ops per iteration on a few thousand points. Those
    points are float64 (:meth:`subset`); the pool of every usable pixel, which is only thresholded (re-selection
    and the final mask), is float32: at native size it holds ~200k points, and float32 halves its traffic.
    """

    def __init__(self, camera: Camera, u: np.ndarray, v: np.ndarray, d: np.ndarray,
                 fu: np.ndarray, fv: np.ndarray) -> None:
        c = camera
        self.fx, self.fy, self.cx, self.cy = c.fx, c.fy, c.cx, c.cy
        z = (c.fx * c.baseline) / d
        self.X = np.stack(((u - c.cx) / c.fx * z, (v - c.cy) / c.fy * z, z))  # (3, N)
        self.d = d
        self.tu = u + fu - c.cx  # matched pixel, relative to the principal point
        self.tv = v + fv - c.cy

    def __len__(self) -> int:
        return self.d.shape[0]

    def subset(self, positions: np.ndarray, dtype: type = np.float64) -> "_Problem":
        """The same problem restricted to some of its points, as ``dtype`` (no recomputation from the images)."""
        sub = object.__new__(_Problem)
        sub.fx, sub.fy, sub.cx, sub.cy = self.fx, self.fy, self.cx, self.cy
        sub.X = self.X[:, positions].astype(dtype, copy=False)
        sub.d, sub.tu, sub.tv = (a[positions].astype(dtype, copy=False) for a in (self.d, self.tu, self.tv))
        return sub

    def transform(self, Rp: np.ndarray, tp: np.ndarray) -> np.ndarray:
        """``Rp X + tp`` (3, N) in the points' dtype. One BLAS matmul: 2.6x faster than the per-row form with
        numpy 2 (7.8 against 20 us at 3000 points, 25 against 64 us at 18000; the results differ by ~1e-15 m)."""
        dtype = self.X.dtype
        out = Rp.astype(dtype, copy=False) @ self.X
        out += tp.astype(dtype, copy=False)[:, None]
        return out

    def residuals(self, Xp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Residuals ru, rv (N,), normalised coordinates xn, yn, inverse depth iz of X' (3, N)."""
        z = Xp[2]
        iz = 1.0 / np.where(z > 1e-3, z, np.inf)  # behind the camera: iz = 0 (masked by the caller)
        xn, yn = Xp[0] * iz, Xp[1] * iz
        return self.fx * xn - self.tu, self.fy * yn - self.tv, xn, yn, iz

    def jacobian(self, xn: np.ndarray, yn: np.ndarray, iz: np.ndarray) -> np.ndarray:
        """d(ru, rv)/d(rho, phi) for the left perturbation X' <- X' + rho + phi x X': (6, 2N)."""
        n = xn.shape[0]
        J = np.empty((6, 2 * n))
        fx, fy = self.fx, self.fy
        Ju, Jv = J[:, :n], J[:, n:]
        Ju[0] = fx * iz
        Ju[1] = 0.0
        Ju[2] = -fx * xn * iz
        Ju[3] = -fx * xn * yn
        Ju[4] = fx * (1.0 + xn * xn)
        Ju[5] = -fx * yn
        Jv[0] = 0.0
        Jv[1] = fy * iz
        Jv[2] = -fy * yn * iz
        Jv[3] = -fy * (1.0 + yn * yn)
        Jv[4] = -Ju[3] * (fy / fx)
        Jv[5] = fy * xn
        return J


def _robust_weights(norm: np.ndarray, loss: str, k: float) -> np.ndarray:
    if loss == "huber":
        return np.minimum(1.0, k / np.maximum(norm, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (norm / k) ** 2)
    return np.ones_like(norm)


def _robust_cost(norm: np.ndarray, loss: str, k: float) -> float:
    if loss == "huber":
        return float(np.where(norm <= k, 0.5 * norm * norm, k * (norm - 0.5 * k)).sum())
    if loss == "cauchy":
        return float((0.5 * k * k * np.log1p((norm / k) ** 2)).sum())
    return float(0.5 * (norm * norm).sum())


def _noise_whitening(problem: _Problem, Rp: np.ndarray, tp: np.ndarray, config: ExactRefinementConfig
                     ) -> np.ndarray:
    """Per-point factor s_i so that s_i * |r_i| is in units of the flow noise (1 for a zero-parallax point).

    A disparity error moves X along its ray (X is proportional to 1/d): dX'/dd = -Rp X / d, so the
    reprojection moves by (d pi/d X') dX'/dd per pixel of disparity error.
    """
    if config.weighting == "uniform":
        return np.ones(len(problem))
    Xp = problem.transform(Rp, tp)
    _, _, xn, yn, iz = problem.residuals(Xp)
    dX = -(problem.transform(Rp, np.zeros(3))) / problem.d  # (3, N)
    su = problem.fx * iz * (dX[0] - xn * dX[2])
    sv = problem.fy * iz * (dX[1] - yn * dX[2])
    sf2, sd2 = config.flow_noise_px ** 2, config.disparity_noise_px ** 2
    return np.sqrt(sf2 / (sf2 + sd2 * (su * su + sv * sv)))


def _levenberg_marquardt(problem: _Problem, Rp: np.ndarray, tp: np.ndarray, config: ExactRefinementConfig
                         ) -> tuple[np.ndarray, np.ndarray, int]:
    """Minimise the robust whitened reprojection cost over the inverse pose; returns (Rp, tp, iterations)."""
    scale = _noise_whitening(problem, Rp, tp, config)
    scale2 = np.concatenate((scale, scale)) ** 2
    k = config.loss_scale_px

    def evaluate(R: np.ndarray, t: np.ndarray):
        ru, rv, xn, yn, iz = problem.residuals(problem.transform(R, t))
        front = iz > 0
        norm = np.where(front, np.sqrt(ru * ru + rv * rv) * scale, 0.0)
        # A point pushed behind the camera costs as much as a gross outlier instead of vanishing.
        cost = _robust_cost(norm, config.loss, k) + float((~front).sum()) * 1e3 * k * k
        return cost, ru, rv, xn, yn, iz, front, norm

    cost, ru, rv, xn, yn, iz, front, norm = evaluate(Rp, tp)
    lam = 1e-4
    iterations = 0
    rebuild = True
    while iterations < config.iterations:
        if rebuild:
            w = _robust_weights(norm, config.loss, k) * front  # IRLS weight on the whitened residual
            w2 = np.concatenate((w, w)) * scale2
            J = problem.jacobian(xn, yn, iz)
            Jw = J * w2
            H = Jw @ J.T
            g = Jw @ np.concatenate((ru, rv))
            diag = np.diag(np.maximum(np.diagonal(H), 1e-12))
        iterations += 1
        try:
            delta = np.linalg.solve(H + lam * diag, -g)
        except np.linalg.LinAlgError:
            break
        if not np.isfinite(delta).all():
            break
        dR = so3_exp(delta[3:])
        R_new, t_new = dR @ Rp, dR @ tp + delta[:3]
        if float(np.linalg.norm(delta)) < config.tolerance:
            # Converged: a step this small is taken without testing it. Its cost change is rounding noise, and
            # testing it used to reject such steps over and over (up to 7 more iterations in a third of the
            # rounds on KITTI) for a pose change below the tolerance.
            Rp, tp = R_new, t_new
            break
        candidate = evaluate(R_new, t_new)
        rebuild = candidate[0] <= cost
        if rebuild:  # accepted: move, trust the quadratic model more
            Rp, tp = R_new, t_new
            cost, ru, rv, xn, yn, iz, front, norm = candidate
            lam = max(lam / 3.0, 1e-9)
        else:  # rejected: damp more and retry from the same linearisation
            lam *= 4.0
            if lam > 1e8:
                break
    return Rp, tp, iterations


def _subsample(positions: np.ndarray, max_points: int | None, rng: np.random.Generator) -> np.ndarray:
    """About ``max_points`` random entries of ``positions`` (draws with replacement, duplicates dropped: O(k))."""
    if max_points is None or positions.shape[0] <= max_points:
        return positions
    # A bool mask instead of np.unique: the same sorted distinct draws, without a hash or sort (~0.3 ms a call).
    drawn = np.zeros(positions.shape[0], dtype=bool)
    drawn[rng.integers(0, positions.shape[0], max_points)] = True
    return positions[np.flatnonzero(drawn)]


def refine_pose_exact(flow, disparity, mask, camera: Camera, R0, t0, config: ExactRefinementConfig | None = None,
                      valid=None) -> ExactResult:
    """Refine ``T(t->t+1) = [R0 | t0]`` on the pixels of ``mask`` by exact reprojection (see module doc).

    ``flow`` (2, H, W) pixels t->t+1, ``disparity`` (H, W) left at t, ``mask`` (H, W) bool (the RANSAC
    inliers), ``valid`` (H, W) bool or None; numpy arrays (or CPU tensors, converted). Never raises on bad
    values: too few usable points or a non-finite solution give ``ok=False`` with the input pose and a reason.
    """
    config = config or ExactRefinementConfig()
    flow = as_array(flow, "flow", (2, None, None))
    height, width = flow.shape[1:]
    disparity = as_array(disparity, "disparity", (height, width))
    mask = as_array(mask, "mask", (height, width), dtype=bool)
    if valid is not None:
        valid = as_array(valid, "valid", (height, width), dtype=bool)
    if (camera.height, camera.width) != (height, width):
        raise ValueError(f"camera is {camera.width}x{camera.height} but the flow is {width}x{height}")
    R0 = as_array(R0, "R0", (3, 3), dtype=np.float64)
    t0 = as_array(t0, "t0", (3,), dtype=np.float64)

    def failure(reason: str) -> ExactResult:
        return ExactResult(False, R0.copy(), t0.copy(), mask.copy(), reason)

    if not (np.isfinite(R0).all() and np.isfinite(t0).all()):
        return failure("initial pose is not finite")
    flow_np = flow.reshape(2, -1)
    disp_np = disparity.reshape(-1)
    # One isfinite on the sum (a NaN or inf in any input survives it), before any float64 copy: the
    # refinement converts only the pixels it uses.
    with np.errstate(invalid="ignore", over="ignore"):
        usable = np.isfinite(flow_np[0] + flow_np[1] + disp_np) & (disp_np > config.min_disparity)
        if config.max_depth_m is not None:
            usable &= disp_np >= camera.fx * camera.baseline / config.max_depth_m
    if valid is not None:
        usable &= valid.reshape(-1)
    usable_index = np.flatnonzero(usable)
    mask_np = mask.reshape(-1)
    selected = np.flatnonzero(usable & mask_np)
    if selected.shape[0] < config.min_points:
        return failure(f"only {selected.shape[0]} usable inlier pixels (need {config.min_points})")

    rng = np.random.default_rng(config.seed)
    reselect = config.reselect_threshold_px is not None and config.reselect_rounds > 0
    # All usable pixels are back-projected once when inliers may be re-selected, else only the inliers.
    pool = usable_index if reselect else selected
    f32 = np.float32  # the pool is only thresholded; the points each LM round fits are float64 subsets
    base = _Problem(camera, (pool % width).astype(f32), (pool // width).astype(f32), disp_np[pool],
                    flow_np[0, pool], flow_np[1, pool])
    chosen = np.flatnonzero(mask_np[pool]) if reselect else np.arange(pool.shape[0])  # positions in pool

    probe = None  # positions in pool tested by the intermediate re-selections (None: all)
    if reselect and config.reselect_points is not None and pool.shape[0] > config.reselect_points:
        probe = _subsample(np.arange(pool.shape[0]), config.reselect_points, rng)
        probe_problem = base.subset(probe, np.float32)
        probe_index = np.full(pool.shape[0], -1)  # pool position -> index in probe
        probe_index[probe] = np.arange(probe.shape[0])

    def exact_inliers(Rp: np.ndarray, tp: np.ndarray, final: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions in pool of the exact inliers at (Rp, tp) among all pool points (``final``) or the probe,
        with the squared residual and inverse depth of each point tested."""
        tested = None if final or probe is None else probe
        problem = base if tested is None else probe_problem
        ru, rv, _, _, iz = problem.residuals(problem.transform(Rp, tp))
        r2 = ru * ru + rv * rv
        threshold = config.reselect_threshold_px
        if config.reselect_sigmas is not None:  # robust noise of the current inliers (chosen: read at call time)
            current_at = chosen if tested is None else probe_index[chosen]
            if tested is not None:
                current_at = current_at[current_at >= 0]
            # the median of an evenly strided sample of at most 8192 inliers: a robust noise estimate does
            # not need all 150k of them (3 ms of median at native size)
            sample = current_at[::max(1, current_at.shape[0] // 8192)]
            current = r2[sample][iz[sample] > 0]
            if current.size:
                sigma = math.sqrt(float(np.median(current))) / 1.1774
                threshold = min(threshold, max(config.reselect_min_px, config.reselect_sigmas * sigma))
        passed = np.flatnonzero((iz > 0) & (r2 < threshold * threshold))
        return (passed if tested is None else tested[passed]), r2, iz

    Rp, tp = R0.T.copy(), -(R0.T @ t0)  # the inverse pose maps X (frame t) to X' (frame t+1)
    total_iterations = 0
    for round_ in range(1 + (config.reselect_rounds if reselect else 0)):
        if round_ > 0:
            candidate = exact_inliers(Rp, tp, final=False)[0]
            if candidate.shape[0] < config.min_points:
                break
            chosen = candidate
        Rp, tp, its = _levenberg_marquardt(base.subset(_subsample(chosen, config.max_points, rng)), Rp, tp, config)
        total_iterations += its
        if not (np.isfinite(Rp).all() and np.isfinite(tp).all()):
            return failure("exact refinement diverged (non-finite pose)")
    if reselect:  # the mask that goes with the final pose, and its residuals
        candidate, r2_pool, iz_pool = exact_inliers(Rp, tp, final=True)
        if candidate.shape[0] >= config.min_points:
            chosen = candidate
        r2, iz = r2_pool[chosen], iz_pool[chosen]
    else:
        final = base.subset(chosen)
        ru, rv, _, _, iz = final.residuals(final.transform(Rp, tp))
        r2 = ru * ru + rv * rv
    front = iz > 0  # an inlier the refined motion puts behind camera t+1 is no inlier
    if int(front.sum()) < config.min_points:
        return failure(f"the refined pose puts all but {int(front.sum())} inliers behind the camera")
    rms = float(np.sqrt(np.mean(r2[front])))
    if not math.isfinite(rms):
        return failure("exact refinement gave non-finite residuals")
    selected = pool[chosen[front]]
    R = Rp.T
    t = -(R @ tp)
    out_mask = np.zeros(height * width, dtype=bool)
    out_mask[selected] = True
    return ExactResult(True, R.copy(), t.copy(), out_mask.reshape(height, width), None, total_iterations,
                       int(selected.shape[0]), rms)
