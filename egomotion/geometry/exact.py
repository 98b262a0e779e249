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

Symmetric disparity (``ExactRefinementConfig.symmetric_disparity``, where the caller gives the t+1 frame's
disparity map): each inlier whose flow ends on valid t+1 disparity also gets a third residual, the disparity the
moved point predicts against the one observed there (bilinear):

    r_d = fx b / Z' - d1(u + flow_u, v + flow_v)

so that both frames' stereo depth enter the pose, as a stereo SLAM's (uL, v, uR) observation does. It is whitened
by the same disparity noise (d1's own, and d's as it reaches fx b / Z') and the robust loss acts on the norm of
all three whitened residuals of a point; the re-selection and the reported residuals stay the reprojection's.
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
    # The t+1 frame's disparity at each inlier's flow end point as a third residual (module doc), where
    # refine_pose_exact is given that map (a sequence's next frame's prepared disparity); without it, or False,
    # only frame t's disparity enters, as in the paper's geometry. Off: on the wide protocol it lowers the forward
    # conditions' t_rel and raises the reversed ones' about as much (docs/benchmarks.md, "A lever measured and not
    # kept: the symmetric disparity").
    symmetric_disparity: bool = False
    # the four t+1 disparities a bilinear sample reads may differ by at most this (pixels); more is a depth edge
    # between them, and the point gets no third residual
    symmetric_max_step_px: float = 1.0
    # sigma of the t+1 disparity in the third residual (pixels); None: disparity_noise_px. Larger trusts it less:
    # on KITTI 06 at 448x128 and the ground-truth pose the residual's median differs by up to 0.2 px between depth
    # ranges and pairs, a bias shared by neighbouring pixels that a per-pixel sigma does not describe
    symmetric_noise_px: float | None = None
    # Other starting poses (the pose the pair's flow was guided by, where the caller gives one): the refinement
    # starts from one when it fits more than (1 + start_margin) times as many pixels within reselect_threshold_px
    # by the exact model as the RANSAC pose does. RANSAC fits the first-order motion field, which fits a small
    # motion (a lead vehicle's, nearly still in the image) better than a metre-a-pair drive whose near points its
    # linearisation misplaces, so where those compete the linear consensus can prefer the vehicle. None (off): on
    # the wide protocol a chain that follows a vehicle is held by it too (docs/benchmarks.md, "Other streets").
    start_margin: float | None = None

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
        if self.start_margin is not None and not self.start_margin >= 0:
            raise ValueError(f"start_margin must be >= 0 or None, got {self.start_margin}")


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
                 fu: np.ndarray, fv: np.ndarray, disparity_t1: np.ndarray | None = None,
                 t1_max_step: float = math.inf) -> None:
        c = camera
        self.fx, self.fy, self.cx, self.cy = c.fx, c.fy, c.cx, c.cy
        self.fb = c.fx * c.baseline
        z = self.fb / d
        self.X = np.stack(((u - c.cx) / c.fx * z, (v - c.cy) / c.fy * z, z))  # (3, N)
        self.d = d
        self.tu = u + fu - c.cx  # matched pixel, relative to the principal point
        self.tv = v + fv - c.cy
        # the t+1 disparity map (NaN where invalid), sampled only for the float64 subsets the LM fits
        self._map_t1, self._t1_max_step = disparity_t1, t1_max_step
        self.t1_at: np.ndarray | None = None  # positions (in this problem) of the points with a t+1 disparity
        self.d1: np.ndarray | None = None  # their observed t+1 disparity

    def __len__(self) -> int:
        return self.d.shape[0]

    def subset(self, positions: np.ndarray, dtype: type = np.float64) -> "_Problem":
        """The same problem restricted to some of its points, as ``dtype`` (no recomputation from the images)."""
        sub = object.__new__(_Problem)
        sub.fx, sub.fy, sub.cx, sub.cy = self.fx, self.fy, self.cx, self.cy
        sub.X = self.X[:, positions].astype(dtype, copy=False)
        sub.d, sub.tu, sub.tv = (a[positions].astype(dtype, copy=False) for a in (self.d, self.tu, self.tv))
        sub.fb, sub._map_t1, sub._t1_max_step, sub.t1_at, sub.d1 = self.fb, None, self._t1_max_step, None, None
        if self._map_t1 is not None and dtype == np.float64:
            d1 = _bilinear(self._map_t1, sub.tu + self.cx, sub.tv + self.cy, self._t1_max_step)
            sub.t1_at = np.flatnonzero(np.isfinite(d1))
            sub.d1 = d1[sub.t1_at]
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

    def disparity_residuals(self, iz: np.ndarray) -> np.ndarray:
        """``fx b / Z' - d1`` of the points with a t+1 disparity (``t1_at``), from :meth:`residuals`' ``iz``."""
        return self.fb * iz[self.t1_at] - self.d1

    def disparity_jacobian(self, xn: np.ndarray, yn: np.ndarray, iz: np.ndarray) -> np.ndarray:
        """d(fx b / Z')/d(rho, phi) of the points ``t1_at`` (6, M): -fx b / Z'^2 dZ', dZ' = (0, 0, 1, Y', -X', 0)."""
        at = self.t1_at
        a = -self.fb * iz[at]
        J = np.zeros((6, at.shape[0]))
        J[2] = a * iz[at]
        J[3] = a * yn[at]
        J[4] = -a * xn[at]
        return J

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


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray, max_step: float) -> np.ndarray:
    """``image`` (H, W, NaN where invalid) bilinearly at (x, y); NaN where any of the four pixels is invalid or
    outside, or they differ by more than ``max_step``: a depth edge between them, whose blend is neither surface
    (on exactly rendered frames such blends kept the pose 0.4 mm off)."""
    height, width = image.shape
    x0, y0 = np.floor(x), np.floor(y)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 <= width - 2) & (y0 <= height - 2)
    ax, ay = x - x0, y - y0
    i = np.where(inside, y0 * width + x0, 0).astype(np.intp)
    flat = image.reshape(-1)
    corners = flat[i], flat[i + 1], flat[i + width], flat[i + width + 1]
    top = corners[0] * (1.0 - ax) + corners[1] * ax
    bottom = corners[2] * (1.0 - ax) + corners[3] * ax
    with np.errstate(invalid="ignore"):  # NaN corners compare False: NaN out, as they should
        smooth = (np.maximum(np.maximum(corners[0], corners[1]), np.maximum(corners[2], corners[3]))
                  - np.minimum(np.minimum(corners[0], corners[1]), np.minimum(corners[2], corners[3]))) <= max_step
    return np.where(inside & smooth, top * (1.0 - ay) + bottom * ay, np.nan)


def _disparity_gains(problem: _Problem, Rp: np.ndarray, tp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far the reprojection (u, v) of each point moves per pixel of disparity error at t (2 x (N,)).

    A disparity error moves X along its ray (X is proportional to 1/d): dX'/dd = -Rp X / d, so the
    reprojection moves by (d pi/d X') dX'/dd per pixel of disparity error.
    """
    Xp = problem.transform(Rp, tp)
    _, _, xn, yn, iz = problem.residuals(Xp)
    dX = -(problem.transform(Rp, np.zeros(3))) / problem.d  # (3, N)
    return problem.fx * iz * (dX[0] - xn * dX[2]), problem.fy * iz * (dX[1] - yn * dX[2])


def _noise_whitening(problem: _Problem, Rp: np.ndarray, tp: np.ndarray, config: ExactRefinementConfig
                     ) -> np.ndarray:
    """Per-point factor s_i so that s_i * |r_i| is in units of the flow noise (1 for a zero-parallax point): the
    reprojection's variance is taken as isotropic, sigma_f^2 + sigma_d^2 |d pi / d d|^2 (:func:`_disparity_gains`).
    """
    if config.weighting == "uniform":
        return np.ones(len(problem))
    su, sv = _disparity_gains(problem, Rp, tp)
    sf2, sd2 = config.flow_noise_px ** 2, config.disparity_noise_px ** 2
    return np.sqrt(sf2 / (sf2 + sd2 * (su * su + sv * sv)))


@dataclass
class _SymmetricNoise:
    """The whitened squared norm of a point's three residuals (ru, rv, rd), in units of the flow noise:

        m^2 = ru^2 + rv^2 + disparity rd^2 - cross (bu ru + bv rv + bd rd)^2

    With the noise model this is sigma_f^2 r^T C^-1 r for C = D + sigma_d^2 a a^T, D = diag(sigma_f^2, sigma_f^2,
    sigma_1^2) (sigma_1: ``symmetric_noise_px``, the t+1 disparity's), a = d(ru, rv, rd)/dd the three residuals'
    sensitivity to frame t's disparity error, which they share (the inverse by Sherman-Morrison: b = D^-1 a,
    cross = sigma_f^2 sigma_d^2 / (1 + sigma_d^2 a^T D^-1 a)). Treating the shared error as independent would count
    it twice (on exactly rendered frames with noisy disparity: a translation error 10 % lower than without the third
    residual, against 50 % lower with the shared error); uniform weighting: m^2 = ru^2 + rv^2 + rd^2."""

    disparity: float
    cross: float | np.ndarray
    b: tuple[np.ndarray, np.ndarray, np.ndarray] | None

    @classmethod
    def of(cls, problem: _Problem, Rp: np.ndarray, tp: np.ndarray, config: ExactRefinementConfig) -> "_SymmetricNoise":
        """The noise of the points ``problem.t1_at`` at the pose (Rp, tp)."""
        if config.weighting == "uniform":
            return cls(1.0, 0.0, None)
        at = problem.t1_at
        su, sv = (g[at] for g in _disparity_gains(problem, Rp, tp))
        Xp = problem.transform(Rp, tp)[:, at]
        # d(fx b / Z')/dd, with dZ'/dd = -(Rp X)_z / d
        sd_gain = problem.fb * (Rp[2] @ problem.X[:, at]) / (Xp[2] * Xp[2] * problem.d[at])
        sf2, sd2 = config.flow_noise_px ** 2, config.disparity_noise_px ** 2
        s12 = sd2 if config.symmetric_noise_px is None else config.symmetric_noise_px ** 2
        b = (su / sf2, sv / sf2, sd_gain / s12)
        cross = sf2 * sd2 / (1.0 + sd2 * (su * b[0] + sv * b[1] + sd_gain * b[2]))
        return cls(sf2 / s12, cross, b)

    def squared(self, ru: np.ndarray, rv: np.ndarray, rd: np.ndarray) -> np.ndarray:
        """m^2 of each point from its three residuals."""
        m2 = ru * ru + rv * rv + self.disparity * rd * rd
        if self.b is not None:
            shared = self.b[0] * ru + self.b[1] * rv + self.b[2] * rd
            m2 = m2 - self.cross * shared * shared
        return np.maximum(m2, 0.0)  # C^-1 is positive definite: only rounding takes it below 0

    def normal_equations(self, w: np.ndarray, Ju: np.ndarray, Jv: np.ndarray, Jd: np.ndarray, ru: np.ndarray,
                         rv: np.ndarray, rd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton's (H, g) of sum_i w_i m_i^2 / 2 over these points; Ju, Jv, Jd (6, M) their Jacobians."""
        Jdw = Jd * (w * self.disparity)
        Jf = np.concatenate((Ju, Jv), axis=1)
        Jfw = Jf * np.concatenate((w, w))
        H = Jfw @ Jf.T + Jdw @ Jd.T
        g = Jfw @ np.concatenate((ru, rv)) + Jdw @ rd
        if self.b is not None:
            q = Ju * self.b[0] + Jv * self.b[1] + Jd * self.b[2]  # d(b . r)/d(rho, phi)
            qw = q * (w * self.cross)
            H -= qw @ q.T
            g -= qw @ (self.b[0] * ru + self.b[1] * rv + self.b[2] * rd)
        return H, g


def _levenberg_marquardt(problem: _Problem, Rp: np.ndarray, tp: np.ndarray, config: ExactRefinementConfig
                         ) -> tuple[np.ndarray, np.ndarray, int]:
    """Minimise the robust whitened cost over the inverse pose: the reprojection of every point, and for the
    points with a t+1 disparity (``problem.t1_at``) the norm of all three residuals (:class:`_SymmetricNoise`);
    returns (Rp, tp, iterations)."""
    scale = _noise_whitening(problem, Rp, tp, config)
    symmetric = problem.t1_at is not None and problem.t1_at.shape[0] > 0
    if symmetric:
        at = problem.t1_at
        noise = _SymmetricNoise.of(problem, Rp, tp, config)
        alone = np.ones(len(problem), dtype=bool)  # the points with the reprojection alone
        alone[at] = False
        scale = scale * alone  # their (isotropic) whitening; the others' is the noise's
    scale2 = np.concatenate((scale, scale)) ** 2
    k = config.loss_scale_px

    def evaluate(R: np.ndarray, t: np.ndarray):
        ru, rv, xn, yn, iz = problem.residuals(problem.transform(R, t))
        front = iz > 0
        squared = (ru * ru + rv * rv) * (scale * scale)
        rd = None
        if symmetric:
            rd = problem.disparity_residuals(iz)
            squared[at] = noise.squared(ru[at], rv[at], rd)  # one robust norm over a point's three residuals
        norm = np.where(front, np.sqrt(squared), 0.0)
        # A point pushed behind the camera costs as much as a gross outlier instead of vanishing.
        cost = _robust_cost(norm, config.loss, k) + float((~front).sum()) * 1e3 * k * k
        return cost, ru, rv, rd, xn, yn, iz, front, norm

    cost, ru, rv, rd, xn, yn, iz, front, norm = evaluate(Rp, tp)
    lam = 1e-4
    iterations = 0
    rebuild = True
    n = len(problem)
    while iterations < config.iterations:
        if rebuild:
            w = _robust_weights(norm, config.loss, k) * front  # IRLS weight on the whitened residual
            w2 = np.concatenate((w, w)) * scale2
            J = problem.jacobian(xn, yn, iz)
            Jw = J * w2
            H = Jw @ J.T
            g = Jw @ np.concatenate((ru, rv))
            if symmetric:
                H_t1, g_t1 = noise.normal_equations(w[at], J[:, at], J[:, n + at],
                                                    problem.disparity_jacobian(xn, yn, iz), ru[at], rv[at], rd)
                H += H_t1
                g += g_t1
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
            cost, ru, rv, rd, xn, yn, iz, front, norm = candidate
            lam = max(lam / 3.0, 1e-9)
        else:  # rejected: damp more and retry from the same linearisation
            lam *= 4.0
            if lam > 1e8:
                break
    return Rp, tp, iterations


# A start is a rival to the RANSAC pose only where their translations differ by this share of the longer one: a
# start near it would only seed the rounds with its own inliers, which hold the pose near the start
START_MIN_DIFFERENCE = 0.25


def _best_start(problem: _Problem, probe: np.ndarray | None, Rp: np.ndarray, tp: np.ndarray, chosen: np.ndarray,
                starts, config: ExactRefinementConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Rp, tp, chosen) to start from: the RANSAC pose and its inliers, or the one of ``starts`` (4x4 T(t->t+1);
    only those whose translation is ``START_MIN_DIFFERENCE`` away from the pose's) whose exact residual is below
    ``reselect_threshold_px`` on more than (1 + ``start_margin``) times as many of ``problem``'s points (the
    probe, at positions ``probe`` in the pool, or the whole pool), with the points it fits as the inliers."""
    threshold2 = config.reselect_threshold_px ** 2

    def fitting(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        ru, rv, _, _, iz = problem.residuals(problem.transform(R, t))
        return (iz > 0) & (ru * ru + rv * rv < threshold2)

    best = int(fitting(Rp, tp).sum()) * (1.0 + config.start_margin)
    picked = None
    translation = -(Rp.T @ tp)  # of T(t->t+1)
    for start in starts:
        start = np.asarray(start, dtype=np.float64)
        if start.shape != (4, 4) or not np.isfinite(start).all():
            continue
        if (np.linalg.norm(start[:3, 3] - translation)
                < START_MIN_DIFFERENCE * max(np.linalg.norm(start[:3, 3]), np.linalg.norm(translation))):
            continue  # the same motion, which the rounds refine anyway: no rival to start from
        R, t = start[:3, :3].T, -(start[:3, :3].T @ start[:3, 3])
        fits = fitting(R, t)
        if fits.sum() > best and fits.sum() >= config.min_points:
            best, picked = float(fits.sum()), (R, t, fits)
    if picked is None:
        return Rp, tp, chosen
    R, t, fits = picked
    passed = np.flatnonzero(fits)
    return R, t, (passed if probe is None else probe[passed])


def _disparity_map(disparity: np.ndarray, min_disparity: float, valid: np.ndarray | None) -> np.ndarray:
    """The t+1 disparity (float32, a copy) with NaN wherever it may not be observed (invalid, <= ``min_disparity``,
    not finite), which :func:`_bilinear` then never blends in."""
    out = disparity.astype(np.float32)
    with np.errstate(invalid="ignore"):
        bad = ~(np.isfinite(out) & (out > min_disparity))
    if valid is not None:
        bad |= ~valid
    out[bad] = np.nan
    return out


def _subsample(positions: np.ndarray, max_points: int | None, rng: np.random.Generator) -> np.ndarray:
    """About ``max_points`` random entries of ``positions`` (draws with replacement, duplicates dropped: O(k))."""
    if max_points is None or positions.shape[0] <= max_points:
        return positions
    # A bool mask instead of np.unique: the same sorted distinct draws, without a hash or sort (~0.3 ms a call).
    drawn = np.zeros(positions.shape[0], dtype=bool)
    drawn[rng.integers(0, positions.shape[0], max_points)] = True
    return positions[np.flatnonzero(drawn)]


def refine_pose_exact(flow, disparity, mask, camera: Camera, R0, t0, config: ExactRefinementConfig | None = None,
                      valid=None, disparity_t1=None, valid_t1=None, starts=()) -> ExactResult:
    """Refine ``T(t->t+1) = [R0 | t0]`` on the pixels of ``mask`` by exact reprojection (see module doc).

    ``flow`` (2, H, W) pixels t->t+1, ``disparity`` (H, W) left at t, ``mask`` (H, W) bool (the RANSAC
    inliers), ``valid`` (H, W) bool or None; numpy arrays (or CPU tensors, converted). ``disparity_t1`` (H, W):
    the left disparity at t+1 (``valid_t1``: its validity, or None), used only with
    ``config.symmetric_disparity`` (the module doc's third residual); without it the result is exactly that of
    a call without ``disparity_t1``. ``starts``: other 4x4 ``T(t->t+1)`` to start from instead of ``[R0 | t0]``
    where they fit clearly more pixels (``config.start_margin``; ignored when that is None, when the inliers are
    not re-selected, and where not finite). Never raises on bad values: too few usable points or a non-finite
    solution give ``ok=False`` with the input pose and a reason.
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
    map_t1 = None
    if config.symmetric_disparity and disparity_t1 is not None:
        map_t1 = _disparity_map(as_array(disparity_t1, "disparity_t1", (height, width)), config.min_disparity,
                                None if valid_t1 is None else as_array(valid_t1, "valid_t1", (height, width),
                                                                       dtype=bool))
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
                    flow_np[0, pool], flow_np[1, pool], map_t1, config.symmetric_max_step_px)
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
    if reselect and config.start_margin is not None and len(starts):
        Rp, tp, chosen = _best_start(base if probe is None else probe_problem, probe, Rp, tp, chosen, starts,
                                     config)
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
