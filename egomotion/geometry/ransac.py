"""3-point RANSAC on the motion-field equation (paper, RANSAC Outlier Rejection), batched, in numpy.

Each pixel gives two linear equations in ``theta = [v; w]`` (the rows of :func:`~.refit.motion_rows`), so
three pixels give a square 6x6 system: a minimal hypothesis. All hypotheses are solved in one batched
``linalg.solve`` and scored together, without a Python loop over hypotheses or pixels:

* the squared flow residual of point ``i`` under ``theta`` is a quadratic form
  ``||R_i theta - f_i||^2 = phi(theta) . c_i`` with ``phi(theta) = [theta~_j theta~_k]_{j<=k}``,
  ``theta~ = [theta; 1]`` (28 monomials) and ``c_i`` the point's 28 coefficients, precomputed once;
* so the residuals of every (hypothesis, point) pair are one float32 matmul ``Phi (K, 28) @ C (28, N)``,
  reduced on the fly in cache-sized chunks of points (count of ``r^2 < t^2``, or MSAC's truncated cost).

The best hypothesis's inliers are refit by float64 least squares and re-thresholded a couple of times
(``refit_iterations``); the final inlier mask covers every valid input pixel even when the search used a
random subsample (``max_points``). Numpy, not torch: inference needs no gradients here, numpy's per-call
overhead is a fraction of torch's on these small arrays, and the classical pipeline then starts without
importing torch. Training takes the mask and refits differentiably with :func:`~.refit.refit_motion`.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from .arrays import as_array

_IU, _JU = np.triu_indices(7)  # the 28 monomials of the quadratic form, row-major triu order


@dataclass
class RansacConfig:
    """RANSAC settings; defaults follow the paper (100 hypotheses, 1 px threshold)."""

    hypotheses: int = 100
    threshold_px: float = 1.0  # inlier iff ||flow_model - flow||_2 < threshold (pixels)
    seed: int | None = 0  # None: nondeterministic
    max_points: int | None = None  # random subsample of valid pixels for the search (None: all)
    min_valid_points: int = 50  # fewer valid pixels: no estimate
    min_inliers: int = 20  # fewer final inliers: no estimate
    min_disparity: float = 0.0  # pixels with disparity <= this are invalid
    refit_iterations: int = 2  # least-squares refit -> re-threshold rounds after the search
    scoring: str = "count"  # "count" (paper: most inliers) or "msac" (least truncated squared error)
    max_condition: float = 1e6  # minimal 6x6 systems worse conditioned (after column scaling) are skipped
    oversample: float = 1.5  # draw this many times `hypotheses` samples so skipped ones are replaced
    chunk_points: int = 4096  # points per scoring block (keeps the K x chunk block in cache)
    # False (with max_points): the final inliers are tested on the searched points only, and the mask marks the
    # inliers among them. For a caller that re-selects inliers itself (the estimator before exact refinement).
    test_all_points: bool = True

    def __post_init__(self) -> None:
        if self.hypotheses < 1:
            raise ValueError(f"hypotheses must be >= 1, got {self.hypotheses}")
        if not self.threshold_px > 0:
            raise ValueError(f"threshold_px must be > 0, got {self.threshold_px}")
        if self.scoring not in ("count", "msac"):
            raise ValueError(f"scoring must be 'count' or 'msac', got {self.scoring!r}")
        if self.max_points is not None and self.max_points < 3:
            raise ValueError(f"max_points must be >= 3 or None, got {self.max_points}")


@dataclass
class RansacResult:
    """Outcome of :func:`ransac_motion_field`. When ``ok`` is False, ``reason`` says why and v, w are zero."""

    ok: bool
    reason: str | None
    v: np.ndarray  # (3,) float64, metres over one frame
    w: np.ndarray  # (3,) float64, radians over one frame
    inlier_mask: np.ndarray  # (H, W) bool, at the input resolution
    num_inliers: int
    num_valid: int
    hypotheses_scored: int = 0

    @classmethod
    def failure(cls, reason: str, shape: tuple[int, int], num_valid: int, hypotheses_scored: int = 0) -> "RansacResult":
        return cls(False, reason, np.zeros(3), np.zeros(3), np.zeros(shape, dtype=bool), 0, num_valid,
                   hypotheses_scored)


def _check_inputs(flow, disparity, camera: Camera, valid) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    flow = as_array(flow, "flow", (2, None, None))
    height, width = flow.shape[1:]
    disparity = as_array(disparity, "disparity", (height, width))
    if valid is not None:
        valid = as_array(valid, "valid", (height, width), dtype=bool)
    if (camera.height, camera.width) != (height, width):
        raise ValueError(f"camera is {camera.width}x{camera.height} but the flow is {width}x{height}; "
                         "use camera.scaled(width, height)")
    return flow, disparity, valid


@functools.lru_cache(maxsize=8)
def _normalized_grid(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Normalised coordinates ``x = (u - cx) / fx``, ``y = (v - cy) / fy`` of every pixel, flat float32
    (read-only, cached per camera: one gather per point instead of an index split and two conversions)."""
    u = np.arange(camera.width, dtype=np.float32)
    v = np.arange(camera.height, dtype=np.float32)
    x = np.broadcast_to((u - np.float32(camera.cx)) * np.float32(1.0 / camera.fx), (camera.height, camera.width))
    y = np.broadcast_to(((v - np.float32(camera.cy)) * np.float32(1.0 / camera.fy))[:, None],
                        (camera.height, camera.width))
    x, y = x.reshape(-1).copy(), y.reshape(-1).copy()
    x.flags.writeable = y.flags.writeable = False
    return x, y


def _augmented_rows(index: np.ndarray, flow: np.ndarray, disparity: np.ndarray, camera: Camera,
                    dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Motion-field rows of the pixels at flat ``index``, augmented with ``-flow``: (7, N) each for u and v,
    so that ``residual_u = a_u . [theta; 1]``. The same rows as :func:`~.refit.motion_rows`, written straight
    into the (7, N) layout that makes every later step a row gather or a matmul. float32 for the search
    (from the cached grid); float64 for least squares (the forward-driving 6x6 system is ill-conditioned)."""
    c = camera
    if dtype == np.float32:
        grid_x, grid_y = _normalized_grid(c)
        x, y = grid_x[index], grid_y[index]
    else:
        x = (index % c.width - c.cx) / c.fx
        y = (index // c.width - c.cy) / c.fy
    one = dtype(1.0)
    sd = disparity.reshape(-1)[index].astype(dtype, copy=False) * dtype(1.0 / c.baseline)
    r, fx, fy = dtype(c.fy / c.fx), dtype(c.fx), dtype(c.fy)
    au = np.empty((7, index.shape[0]), dtype=dtype)
    av = np.empty_like(au)
    np.negative(sd, out=au[0])
    au[1] = 0.0
    np.multiply(x, sd, out=au[2])
    xy = x * y
    np.multiply(xy, fx, out=au[3])
    np.multiply(x, x, out=au[4])
    au[4] += one
    au[4] *= -fx
    np.multiply(y, fx, out=au[5])
    np.negative(flow[0].reshape(-1)[index], out=au[6])
    av[0] = 0.0
    np.multiply(sd, -r, out=av[1])
    np.multiply(y, sd, out=av[2])
    av[2] *= r
    np.multiply(y, y, out=av[3])
    av[3] += one
    av[3] *= fy
    np.multiply(xy, -fy, out=av[4])
    np.multiply(x, -fy, out=av[5])
    np.negative(flow[1].reshape(-1)[index], out=av[6])
    return au, av


class _Points:
    """Pixels as augmented float32 motion-field rows ``au, av`` (7, N) (:func:`_augmented_rows`)."""

    def __init__(self, index: np.ndarray, flow: np.ndarray, disparity: np.ndarray, camera: Camera) -> None:
        self.au, self.av = _augmented_rows(index, flow, disparity, camera)

    def __len__(self) -> int:
        return self.au.shape[1]

    def squared_residuals(self, theta: np.ndarray) -> np.ndarray:
        """||flow_model(theta) - flow||^2 per point (float32), for one theta (6,)."""
        t1 = np.append(theta.astype(np.float32), np.float32(1.0))
        ru, rv = t1 @ self.au, t1 @ self.av
        ru *= ru
        rv *= rv
        ru += rv
        return ru

    def coefficients(self, threshold: float) -> np.ndarray:
        """Quadratic-form coefficients (28, N) float32 of the points.

        ``threshold**2`` is subtracted from the constant term, so ``phi(theta) @ coeff`` is directly
        ``r^2 - threshold^2`` (negative for inliers), saving a pass over the (K, N) block.
        """
        au, av = self.au, self.av
        coeff = np.empty((28, au.shape[1]), dtype=np.float32)
        scratch = np.empty_like(coeff[:7])
        row = 0
        for i in range(7):  # monomials theta~_i theta~_j, j >= i, in triu order (7 row blocks, no gathers)
            block = coeff[row:row + 7 - i]
            np.multiply(au[i:i + 1], au[i:], out=block)
            block += np.multiply(av[i:i + 1], av[i:], out=scratch[:7 - i])
            block[1:] *= 2.0  # off-diagonal monomials appear twice in the quadratic form
            row += 7 - i
        coeff[27] -= np.float32(threshold * threshold)  # the constant monomial 1 * 1
        return coeff


class _ValidPixels:
    """Every pixel the final inlier test covers, for the squared residuals of one theta at a time.

    When the search scores a subsample, building the rows of all valid pixels at once would cost more
    than the search itself (200k pixels at native size); they are built in cache-sized chunks instead.
    """

    def __init__(self, index: np.ndarray, flow: np.ndarray, disparity: np.ndarray, camera: Camera,
                 chunk: int = 16384, points: _Points | None = None) -> None:
        self.index, self.flow, self.disparity, self.camera, self.chunk = index, flow, disparity, camera, chunk
        self.points = points  # the rows of all of them, when already built for the search

    def squared_residuals(self, theta: np.ndarray) -> np.ndarray:
        if self.points is not None:
            return self.points.squared_residuals(theta)
        return np.concatenate([
            _Points(self.index[start:start + self.chunk], self.flow, self.disparity, self.camera).squared_residuals(theta)
            for start in range(0, self.index.shape[0], self.chunk)])

    def least_squares(self, inliers: np.ndarray) -> np.ndarray:
        """float64 ``theta`` (6,) minimising the flow residual over the tested pixels where ``inliers``."""
        au, av = _augmented_rows(self.index[inliers], self.flow, self.disparity, self.camera, np.float64)
        G = au[:6] @ au[:6].T + av[:6] @ av[:6].T
        h = -(au[:6] @ au[6] + av[:6] @ av[6])
        return solve_scaled(G, h)


def solve_scaled(G: np.ndarray, h: np.ndarray, damping: float = 1e-12) -> np.ndarray:
    """Solve the normal equations ``G theta = h`` (6x6 SPD) after scaling to unit diagonal, slightly damped so
    a rank-deficient set of points gives a finite answer (the numpy twin of ``refit.solve_normal_equations``,
    which training differentiates through)."""
    scale = 1.0 / np.sqrt(np.maximum(np.diagonal(G), np.finfo(np.float64).tiny ** 0.5))
    Gs = G * scale[:, None] * scale[None, :] + damping * np.eye(G.shape[0])
    return np.linalg.solve(Gs, h * scale) * scale


def _minimal_solutions(points: _Points, samples: np.ndarray, max_condition: float) -> tuple[np.ndarray, np.ndarray]:
    """Solve the 6x6 systems of 3-point samples (S, 3) in float64; returns theta (S, 6) and a usable mask (S,)."""
    n = samples.shape[0]
    flat = samples.reshape(-1)
    rows = np.stack((points.au[:, flat].T, points.av[:, flat].T), axis=1).reshape(n, 6, 7).astype(np.float64)
    M, rhs = rows[..., :6], -rows[..., 6]  # rows u1, v1, u2, v2, u3, v3
    # Condition number after column scaling: ignores the arbitrary units of v (m) and w (rad).
    colnorm = np.linalg.norm(M, axis=1, keepdims=True)  # (S, 1, 6)
    usable = (colnorm[:, 0] > 0).all(axis=1)
    Ms = M / np.maximum(colnorm, 1e-300)
    sv = np.linalg.svd(Ms, compute_uv=False)
    usable &= sv[:, -1] * max_condition > sv[:, 0]
    usable &= (samples[:, 0] != samples[:, 1]) & (samples[:, 0] != samples[:, 2]) & (samples[:, 1] != samples[:, 2])
    # Unusable systems are replaced by the identity so the batched solve never sees a singular matrix.
    Msafe = np.where(usable[:, None, None], Ms, np.eye(6))
    theta = np.linalg.solve(Msafe, rhs[..., None])[..., 0] / np.maximum(colnorm[:, 0], 1e-300)
    usable &= np.isfinite(theta).all(axis=1)
    return theta, usable


def _score(coeff: np.ndarray, theta: np.ndarray, scoring: str, chunk: int) -> np.ndarray:
    """Score of each hypothesis theta (K, 6) over points with coefficients (28, N): higher is better.

    ``count``: number of inliers (paper). ``msac``: minus the truncated squared error sum(min(r^2, t^2)),
    shifted by the constant N t^2.
    """
    k = theta.shape[0]
    t1 = np.concatenate((theta.astype(np.float32), np.ones((k, 1), dtype=np.float32)), axis=1)
    phi = t1[:, _IU] * t1[:, _JU]  # (K, 28)
    total = np.zeros(k, dtype=np.float64)
    for start in range(0, coeff.shape[1], chunk):  # a handful of cache-sized point blocks, not a loop over points
        q = phi @ coeff[:, start:start + chunk]  # r^2 - t^2 for every (hypothesis, point)
        if scoring == "count":
            total += np.count_nonzero(q < 0.0, axis=1)
        else:
            total -= np.minimum(q, 0.0).sum(axis=1, dtype=np.float64)
    return total


def ransac_motion_field(flow, disparity, camera: Camera, valid=None, config: RansacConfig | None = None) -> RansacResult:
    """Robust ``v, w`` from dense ``flow`` (2, H, W, pixels, t->t+1) and left ``disparity`` (H, W, pixels).

    Arrays are numpy (or CPU tensors, converted). ``valid`` (H, W) bool marks usable pixels; non-finite
    flow/disparity and disparity <= ``config.min_disparity`` are excluded as well. Never raises on bad
    *values* (NaN, no valid pixels, degenerate samples): returns ``ok=False`` with a reason. Raises
    ``ValueError`` for wrong shapes or a camera at another resolution.
    """
    config = config or RansacConfig()
    flow, disparity, valid = _check_inputs(flow, disparity, camera, valid)
    shape = disparity.shape
    # One isfinite on the sum (a NaN or inf in any of the three survives it).
    with np.errstate(invalid="ignore", over="ignore"):
        usable = np.isfinite(flow[0] + flow[1] + disparity) & (disparity > config.min_disparity)
    if valid is not None:
        usable &= valid
    index = np.flatnonzero(usable)
    num_valid = index.shape[0]
    need = max(config.min_valid_points, 3)
    if num_valid < need:
        return RansacResult.failure(
            f"only {num_valid} valid pixels (finite flow and disparity > {config.min_disparity}); need {need}",
            shape, num_valid)

    rng = np.random.default_rng(config.seed)
    tested = index  # the pixels whose final inlier test the mask holds
    if config.max_points is not None and num_valid > config.max_points:
        # max_points draws with replacement, duplicates dropped (a bool mask: no full permutation), so about
        # max_points distinct points in image order
        drawn = np.zeros(num_valid, dtype=bool)
        drawn[rng.integers(0, num_valid, config.max_points)] = True
        searched = index[np.flatnonzero(drawn)]
        points = _Points(searched, flow, disparity, camera)
        if config.test_all_points:
            pixels = _ValidPixels(index, flow, disparity, camera)
        else:
            tested = searched
            pixels = _ValidPixels(searched, flow, disparity, camera, points=points)
    else:
        points = _Points(index, flow, disparity, camera)
        pixels = _ValidPixels(index, flow, disparity, camera, points=points)

    draws = max(config.hypotheses, math.ceil(config.hypotheses * config.oversample))
    samples = rng.integers(0, len(points), (draws, 3))
    theta, ok = _minimal_solutions(points, samples, config.max_condition)
    theta = theta[ok][:config.hypotheses]
    if theta.shape[0] == 0:
        return RansacResult.failure(
            f"all {draws} sampled 3-point systems were degenerate (ill-conditioned or repeated points); "
            "the valid pixels may be too few or too clustered", shape, num_valid)

    scores = _score(points.coefficients(config.threshold_px), theta, config.scoring, config.chunk_points)
    best = theta[int(np.argmax(scores))]

    thr2 = config.threshold_px ** 2
    inliers = pixels.squared_residuals(best) < thr2
    if int(inliers.sum()) < config.min_inliers:
        return RansacResult.failure(
            f"best hypothesis has only {int(inliers.sum())} inliers of {tested.shape[0]} valid pixels tested "
            f"(need {config.min_inliers}); flow and disparity disagree with any rigid motion",
            shape, num_valid, theta.shape[0])
    for _ in range(config.refit_iterations):
        refit = pixels.least_squares(inliers)
        if not np.isfinite(refit).all():
            break
        new_inliers = pixels.squared_residuals(refit) < thr2
        if int(new_inliers.sum()) < config.min_inliers:
            break
        converged = np.array_equal(new_inliers, inliers)
        best, inliers = refit, new_inliers
        if converged:
            break

    mask = np.zeros(shape[0] * shape[1], dtype=bool)
    mask[tested[inliers]] = True
    best = best.astype(np.float64)
    return RansacResult(True, None, best[:3].copy(), best[3:].copy(), mask.reshape(shape), int(inliers.sum()),
                        num_valid, theta.shape[0])
