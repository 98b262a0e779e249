"""3-point RANSAC on the motion-field equation (paper, RANSAC Outlier Rejection), batched.

Each pixel gives two linear equations in ``theta = [v; w]`` (:func:`~.refit.motion_rows`), so three
pixels give a square 6x6 system: a minimal hypothesis. All hypotheses are solved in one batched
``linalg.solve`` and scored together, without a Python loop over hypotheses or pixels:

* the squared flow residual of point ``i`` under ``theta`` is a quadratic form
  ``||R_i theta - f_i||^2 = phi(theta) . c_i`` with ``phi(theta) = [theta~_j theta~_k]_{j<=k}``,
  ``theta~ = [theta; 1]`` (28 monomials) and ``c_i`` the point's 28 coefficients, precomputed once;
* so the residuals of every (hypothesis, point) pair are one float32 matmul ``Phi (K, 28) @ C (28, N)``,
  reduced on the fly in cache-sized chunks of points (count of ``r^2 < t^2``, or MSAC's truncated cost).

The best hypothesis's inliers are refit by least squares (the float64 moment-form normal equations of
:mod:`.refit`, the same as ``refit_motion``) and re-thresholded
a couple of times (``refit_iterations``); the final inlier mask covers every valid input pixel even when
the search used a random subsample (``max_points``).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

from ..camera import Camera
from .refit import masked_least_squares

_IU, _JU = torch.triu_indices(7, 7)  # the 28 monomials of the quadratic form, row-major triu order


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
    # inliers among them. For a caller that re-selects inliers itself (the estimator before exact refinement):
    # testing all 200k pixels of a native frame cost 5 ms there for nothing.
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
    v: torch.Tensor  # (3,) float64, metres over one frame
    w: torch.Tensor  # (3,) float64, radians over one frame
    inlier_mask: torch.Tensor  # (H, W) bool, at the input resolution
    num_inliers: int
    num_valid: int
    hypotheses_scored: int = 0

    @classmethod
    def failure(cls, reason: str, shape: tuple[int, int], num_valid: int, hypotheses_scored: int = 0) -> "RansacResult":
        zeros = torch.zeros(3, dtype=torch.float64)
        return cls(False, reason, zeros, zeros.clone(), torch.zeros(shape, dtype=torch.bool), 0, num_valid,
                   hypotheses_scored)


def _check_inputs(flow: torch.Tensor, disparity: torch.Tensor, camera: Camera,
                  valid: torch.Tensor | None) -> tuple[int, int]:
    if not isinstance(flow, torch.Tensor) or flow.dim() != 3 or flow.shape[0] != 2:
        raise ValueError(f"flow must be a (2, H, W) tensor, got {getattr(flow, 'shape', type(flow))}")
    height, width = flow.shape[1:]
    if not isinstance(disparity, torch.Tensor) or tuple(disparity.shape) != (height, width):
        raise ValueError(f"disparity must be a ({height}, {width}) tensor, got {getattr(disparity, 'shape', type(disparity))}")
    if valid is not None and tuple(valid.shape) != (height, width):
        raise ValueError(f"valid must be ({height}, {width}), got {tuple(valid.shape)}")
    if (camera.height, camera.width) != (height, width):
        raise ValueError(f"camera is {camera.width}x{camera.height} but the flow is {width}x{height}; "
                         "use camera.scaled(width, height)")
    return height, width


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


class _Points:
    """Valid pixels as augmented motion-field rows: ``residual_u = a_u . [theta; 1]`` (and v).

    ``au, av`` are (7, N) float32 (rows ``r_u``/``r_v`` then ``-flow``), built in numpy (its per-call
    overhead is a fraction of torch's on these small vectors) and shared with torch without a copy. The
    (7, N) layout makes every later step a row gather or a matmul instead of a slow column gather. Least
    squares does not use them: it runs on the image through :func:`~.refit.masked_least_squares` in float64.
    """

    def __init__(self, index: np.ndarray, flow: np.ndarray, disparity: np.ndarray, camera: Camera,
                 width: int) -> None:
        c = camera
        grid_x, grid_y = _normalized_grid(c)
        x, y = grid_x[index], grid_y[index]
        sd = disparity.reshape(-1)[index] * np.float32(1.0 / c.baseline)
        r, fx, fy = np.float32(c.fy / c.fx), np.float32(c.fx), np.float32(c.fy)
        # Same rows as refit.motion_rows, written straight into the (7, N) layout.
        au = np.empty((7, index.shape[0]), dtype=np.float32)
        av = np.empty_like(au)
        np.negative(sd, out=au[0])
        au[1] = 0.0
        np.multiply(x, sd, out=au[2])
        xy = x * y
        np.multiply(xy, fx, out=au[3])
        np.multiply(x, x, out=au[4])
        au[4] += 1.0
        au[4] *= -fx
        np.multiply(y, fx, out=au[5])
        np.negative(flow[0].reshape(-1)[index], out=au[6])
        av[0] = 0.0
        np.multiply(sd, -r, out=av[1])
        np.multiply(y, sd, out=av[2])
        av[2] *= r
        np.multiply(y, y, out=av[3])
        av[3] += 1.0
        av[3] *= fy
        np.multiply(xy, -fy, out=av[4])
        np.multiply(x, -fy, out=av[5])
        np.negative(flow[1].reshape(-1)[index], out=av[6])
        self.au, self.av = torch.from_numpy(au), torch.from_numpy(av)

    def __len__(self) -> int:
        return self.au.shape[1]

    def squared_residuals(self, theta: torch.Tensor) -> torch.Tensor:
        """||flow_model(theta) - flow||^2 per point (float32), for one theta (6,)."""
        t1 = torch.cat((theta.float(), torch.ones(1)))
        return (t1 @ self.au).square_() + (t1 @ self.av).square_()

    def coefficients(self, threshold: float) -> torch.Tensor:
        """Quadratic-form coefficients (28, N) float32 of the points.

        ``threshold**2`` is subtracted from the constant term, so ``phi(theta) @ coeff`` is directly
        ``r^2 - threshold^2`` (negative for inliers), saving a pass over the (K, N) block.
        """
        au, av = self.au, self.av
        coeff = torch.empty(28, au.shape[1])
        row = 0
        for i in range(7):  # monomials theta~_i theta~_j, j >= i, in triu order (7 row blocks, no gathers)
            block = coeff[row:row + 7 - i]
            torch.mul(au[i:i + 1], au[i:], out=block)
            block.addcmul_(av[i:i + 1], av[i:])
            block[1:].mul_(2.0)  # off-diagonal monomials appear twice in the quadratic form
            row += 7 - i
        coeff[27].sub_(threshold * threshold)  # the constant monomial 1 * 1
        return coeff


class _ValidPixels:
    """Every valid pixel, for the squared residuals of one theta at a time (the final inlier test).

    When the search scores a subsample, building the rows of all valid pixels at once would cost more
    than the search itself (200k pixels at native size); they are built in cache-sized chunks instead.
    """

    def __init__(self, index: np.ndarray, flow: np.ndarray, disparity: np.ndarray, camera: Camera,
                 width: int, chunk: int = 16384, points: _Points | None = None) -> None:
        self.index, self.flow, self.disparity, self.camera, self.width, self.chunk = (
            index, flow, disparity, camera, width, chunk)
        self.points = points  # the rows of all of them, when already built for the search

    def squared_residuals(self, theta: torch.Tensor) -> torch.Tensor:
        if self.points is not None:
            return self.points.squared_residuals(theta)
        parts = [_Points(self.index[start:start + self.chunk], self.flow, self.disparity, self.camera,
                         self.width).squared_residuals(theta)
                 for start in range(0, self.index.shape[0], self.chunk)]
        return torch.cat(parts)


def _minimal_solutions(points: _Points, samples: torch.Tensor, max_condition: float
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve the 6x6 systems of 3-point samples (S, 3) in float64; returns theta (S, 6) and a usable mask (S,)."""
    n = samples.shape[0]
    flat = samples.reshape(-1)
    rows = torch.stack((points.au.index_select(1, flat).T, points.av.index_select(1, flat).T),
                       dim=1).reshape(n, 6, 7).double()  # u1, v1, u2, v2, u3, v3
    M, rhs = rows[..., :6], -rows[..., 6]
    # Condition number after column scaling: ignores the arbitrary units of v (m) and w (rad).
    colnorm = M.norm(dim=1, keepdim=True)
    usable = (colnorm.squeeze(1) > 0).all(dim=1)
    Ms = M / colnorm.clamp_min(1e-300)
    sv = torch.linalg.svdvals(Ms)
    usable &= sv[:, -1] * max_condition > sv[:, 0]
    distinct = (samples[:, 0] != samples[:, 1]) & (samples[:, 0] != samples[:, 2]) & (samples[:, 1] != samples[:, 2])
    usable &= distinct
    eye = torch.eye(6, dtype=torch.float64)
    # Unusable systems are replaced by the identity so the batched solve never sees a singular matrix.
    Msafe = torch.where(usable.view(-1, 1, 1), Ms, eye)
    theta = torch.linalg.solve(Msafe, rhs.unsqueeze(-1)).squeeze(-1) / colnorm.squeeze(1).clamp_min(1e-300)
    usable &= torch.isfinite(theta).all(dim=1)
    return theta, usable


def _score(coeff: torch.Tensor, theta: torch.Tensor, threshold: float, scoring: str, chunk: int) -> torch.Tensor:
    """Score of each hypothesis theta (K, 6) over points with coefficients (28, N): higher is better.

    ``count``: number of inliers (paper). ``msac``: minus the truncated squared error sum(min(r^2, t^2)),
    shifted by a constant.
    """
    k = theta.shape[0]
    t1 = torch.cat((theta.float(), torch.ones(k, 1)), dim=1)
    phi = t1[:, _IU] * t1[:, _JU]  # (K, 28)
    n = coeff.shape[1]
    total = torch.zeros(k, dtype=torch.float64)
    block = torch.empty(k, min(chunk, n))
    for start in range(0, n, chunk):  # a handful of cache-sized point blocks, not a loop over points
        c = coeff[:, start:start + chunk]
        q = torch.mm(phi, c, out=block[:, :c.shape[1]])  # r^2 - t^2 for every (hypothesis, point)
        if scoring == "count":
            # sum(sign(r^2 - t^2)) = #outliers - #inliers: cheaper than a bool tensor and a count.
            total -= q.sign_().sum(dim=1).double()
        else:
            total -= q.clamp_(max=0.0).sum(dim=1).double()
    if scoring == "count":
        total = (total + n) / 2  # the inlier count itself (ties at exactly t^2 count half)
    return total


@torch.no_grad()
def ransac_motion_field(flow: torch.Tensor, disparity: torch.Tensor, camera: Camera,
                        valid: torch.Tensor | None = None, config: RansacConfig | None = None) -> RansacResult:
    """Robust ``v, w`` from dense ``flow`` (2, H, W, pixels, t->t+1) and left ``disparity`` (H, W, pixels).

    ``valid`` (H, W) bool marks usable pixels; non-finite flow/disparity and disparity <=
    ``config.min_disparity`` are excluded as well. Never raises on bad *values* (NaN, no valid pixels,
    degenerate samples): returns ``ok=False`` with a reason. Raises ``ValueError`` for wrong shapes or a
    camera at another resolution.
    """
    config = config or RansacConfig()
    height, width = _check_inputs(flow, disparity, camera, valid)
    shape = (height, width)
    flow = flow.detach().to("cpu", torch.float32).contiguous()
    disparity = disparity.detach().to("cpu", torch.float32).contiguous()
    flow_np, disparity_np = flow.numpy(), disparity.numpy()
    # One isfinite on the sum (a NaN or inf in any of the three survives it), in numpy: 10x faster than
    # torch's isfinite per input here (0.5 against 4 ms for a native-size flow field).
    with np.errstate(invalid="ignore", over="ignore"):
        usable_np = np.isfinite(flow_np[0] + flow_np[1] + disparity_np) & (disparity_np > config.min_disparity)
    if valid is not None:
        usable_np &= valid.detach().to("cpu", torch.bool).numpy()
    usable = torch.from_numpy(usable_np)
    index_np = np.flatnonzero(usable_np)
    index = torch.from_numpy(index_np)
    num_valid = index_np.shape[0]
    need = max(config.min_valid_points, 3)
    if num_valid < need:
        return RansacResult.failure(
            f"only {num_valid} valid pixels (finite flow and disparity > {config.min_disparity}); need {need}",
            shape, num_valid)

    generator = torch.Generator()
    if config.seed is None:
        generator.seed()
    else:
        generator.manual_seed(config.seed)
    clean: list[torch.Tensor] = []  # finite copies (zero where unusable), made on the first refit only
    k = torch.tensor([[camera.fx, camera.fy, camera.cx, camera.cy, camera.baseline]], dtype=torch.float64)

    def least_squares(inliers: torch.Tensor) -> torch.Tensor:
        """float64 theta on the inlier pixels: the same moment-form normal equations as refit_motion."""
        if not clean:  # once per call instead of masked per refit; skipped entirely without refits
            clean.extend((torch.where(usable, flow, 0.0)[None], torch.where(usable, disparity, 0.0)[None, None]))
        clean_flow, clean_disparity = clean
        image_mask = torch.zeros(height * width, dtype=torch.bool)
        image_mask[tested[inliers]] = True
        return masked_least_squares(clean_flow, clean_disparity, image_mask.view(1, 1, height, width), k,
                                    finite=True)[0]

    n_search = num_valid
    tested = index  # the pixels whose final inlier test the mask holds
    if config.max_points is not None and num_valid > config.max_points:
        # max_points draws with replacement, duplicates dropped (a bool mask: no full permutation, which
        # costs 1.5 ms for 200k points), so about max_points distinct points in image order
        drawn = torch.zeros(num_valid, dtype=torch.bool)
        drawn[torch.randint(num_valid, (config.max_points,), generator=generator)] = True
        search = np.flatnonzero(drawn.numpy())
        n_search = search.shape[0]
        points = _Points(index_np[search], flow_np, disparity_np, camera, width)
        if config.test_all_points:
            pixels = _ValidPixels(index_np, flow_np, disparity_np, camera, width)
        else:
            tested = torch.from_numpy(index_np[search])
            pixels = _ValidPixels(index_np[search], flow_np, disparity_np, camera, width, points=points)
    else:
        points = _Points(index_np, flow_np, disparity_np, camera, width)
        pixels = _ValidPixels(index_np, flow_np, disparity_np, camera, width, points=points)

    draws = max(config.hypotheses, math.ceil(config.hypotheses * config.oversample))
    samples = torch.randint(n_search, (draws, 3), generator=generator)
    theta, ok = _minimal_solutions(points, samples, config.max_condition)
    theta = theta[ok][:config.hypotheses]
    if theta.shape[0] == 0:
        return RansacResult.failure(
            f"all {draws} sampled 3-point systems were degenerate (ill-conditioned or repeated points); "
            "the valid pixels may be too few or too clustered", shape, num_valid)

    scores = _score(points.coefficients(config.threshold_px), theta, config.threshold_px, config.scoring, config.chunk_points)
    best = theta[int(torch.argmax(scores))]

    thr2 = config.threshold_px ** 2
    inliers = pixels.squared_residuals(best) < thr2
    if int(inliers.sum()) < config.min_inliers:
        return RansacResult.failure(
            f"best hypothesis has only {int(inliers.sum())} inliers of {tested.numel()} valid pixels tested "
            f"(need {config.min_inliers}); flow and disparity disagree with any rigid motion",
            shape, num_valid, theta.shape[0])
    for _ in range(config.refit_iterations):
        refit = least_squares(inliers)
        if not bool(torch.isfinite(refit).all()):
            break
        new_inliers = pixels.squared_residuals(refit) < thr2
        if int(new_inliers.sum()) < config.min_inliers:
            break
        converged = torch.equal(new_inliers, inliers)
        best, inliers = refit, new_inliers
        if converged:
            break

    mask = torch.zeros(height * width, dtype=torch.bool)
    mask[tested[inliers]] = True
    best = best.double()
    return RansacResult(True, None, best[:3].clone(), best[3:].clone(), mask.reshape(shape), int(inliers.sum()),
                        num_valid, theta.shape[0])
