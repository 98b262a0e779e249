"""Windowed refinement: the poses of the last few frames refined together over the dense inliers' tracks.

A two-frame estimate sees each point twice. Chained through the flow over a window of ``N`` pairs, the same
point is seen ``N + 1`` times, with its disparity at every frame but the newest, so each pose of the window is
constrained by every frame that saw its points (what local bundle adjustment gives keyframe systems).

Tracks start at the window's oldest frame, on inlier pixels of its pair spread over a grid
(:func:`chain_tracks`), and follow the flow of each pair in turn (bilinear lookup) while they stay in the image,
on valid pixels, and on the inliers of the pair that moves them: the inlier masks decide what enters. The
unknowns are the poses of the window's frames after the first (which is fixed: the gauge) and each track's
disparity at the oldest frame (its ray is the pixel it started from). The cost, minimised by
``scipy.optimize.least_squares`` (trust-region reflective on a sparse Jacobian, a robust loss), is the
stereo reprojection error of every observation:

    X   = (fx b / d) [(u0 - cx)/fx, (v0 - cy)/fy, 1]         the track's point in the oldest frame
    X_k = R_k X + t_k                                        into frame k (camera-from-oldest)
    r   = [(pi(X_k) - pi(X_k-1)) - (p_k - p_k-1)] / sigma_f   each pair's displacement (the flow chained)
          [fx b / Z_k - d_k] / sigma_d                       the disparity wherever the track has one

(``pi(X_0)`` is the start pixel ``p_0``). Residuals on the displacements rather than on the chained positions:
a chain's position errors add up from pair to pair, its displacements' errors do not. See
docs/geometry.md ("Windowed refinement") for the choice of solver and docs/benchmarks.md for its measurements.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..camera import Camera
from .so3 import hat, so3_exp

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix


@dataclass(frozen=True)
class WindowConfig:
    """Settings of the windowed refinement (:func:`chain_tracks`, :func:`refine_window`)."""

    tracks: int = 400  # tracks started at the oldest frame, one per grid cell that holds an inlier
    loss: str = "huber"  # scipy's robust loss: "huber", "soft_l1", "cauchy", "linear"
    loss_scale: float = 1.5  # robust-loss scale on the whitened residual (in sigmas)
    flow_noise_px: float = 0.5  # sigma of one pair's flow, pixels
    disparity_noise_px: float = 0.5  # sigma of the disparity, pixels
    max_disparity_step_px: float = 1.0  # a track stops where its 4 disparity neighbours differ more (an edge)
    min_disparity: float = 0.5  # disparity at or below this: no usable depth
    border_px: float = 1.0  # a track stops this close to the image border
    min_tracks: int = 30  # fewer tracks reaching the second frame: keep the two-frame poses
    max_iterations: int = 30  # least_squares' max_nfev (evaluations of the residuals)
    # least_squares' ftol: stop when a step lowers the cost by less than this fraction. At native size the cost is
    # flat along a depth-and-translation direction, where scipy's default spent many evaluations on
    # sub-millimetre moves (docs/geometry.md)
    cost_tolerance: float = 1e-5
    seed: int = 0  # the choice of pixel in each grid cell

    def __post_init__(self) -> None:
        if self.loss not in ("huber", "soft_l1", "cauchy", "linear", "arctan"):
            raise ValueError(f"loss must be one of scipy's robust losses, got {self.loss!r}")
        if self.tracks < 1 or self.min_tracks < 1:
            raise ValueError("tracks and min_tracks must be >= 1")


@dataclass
class Tracks:
    """Observations of tracks over a window of frames 0..N (0 = the oldest), one row per observation."""

    track: np.ndarray  # (K,) int, the track's number (0..M-1)
    frame: np.ndarray  # (K,) int, frame in the window
    u: np.ndarray  # (K,) float64, pixel
    v: np.ndarray  # (K,) float64
    disparity: np.ndarray  # (K,) float64, NaN where the frame has no disparity
    count: int  # M tracks
    frames: int  # N + 1

    def __len__(self) -> int:
        return self.track.shape[0]


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear values (..., K) of ``image`` (H, W) or (H, W, C) at (u, v), and each point's 4 neighbours
    (4, K, ...), for points with 0 <= u < W-1, 0 <= v < H-1."""
    u0, v0 = np.floor(u).astype(np.intp), np.floor(v).astype(np.intp)
    au, av = u - u0, v - v0
    # the corners gathered first, then float64: converting the whole map cost more than the lookups at native size
    corners = np.stack((image[v0, u0], image[v0, u0 + 1], image[v0 + 1, u0], image[v0 + 1, u0 + 1])).astype(np.float64)
    weights = np.stack(((1 - au) * (1 - av), au * (1 - av), (1 - au) * av, au * av))
    if corners.ndim == 3:
        weights = weights[..., None]
    return (corners * weights).sum(axis=0), corners


def _spread_pixels(mask: np.ndarray, count: int, seed: int) -> np.ndarray:
    """Flat indices of at most ``count`` pixels of ``mask``, one random one per cell of a grid of about ``count``
    cells shaped like the image (spread: every part of the image that has inliers gets its share)."""
    height, width = mask.shape
    columns = max(1, int(round(np.sqrt(count * width / height))))
    rows = max(1, int(round(count / columns)))
    candidates = np.flatnonzero(mask)
    if candidates.size == 0:
        return candidates
    rng = np.random.default_rng(seed)
    candidates = candidates[rng.permutation(candidates.size)]
    cell = ((candidates // width) * rows // height) * columns + (candidates % width) * columns // width
    _, first = np.unique(cell, return_index=True)
    return np.sort(candidates[first])


def chain_tracks(flows: Sequence[np.ndarray], disparities: Sequence[np.ndarray], inliers: Sequence[np.ndarray],
                 valids: Sequence[np.ndarray | None], config: WindowConfig = WindowConfig()) -> Tracks:
    """Tracks over a window of ``N`` pairs: ``flows[k]`` (H, W, 2) frame k -> k+1, ``disparities[k]`` (H, W) at
    frame k, ``inliers[k]`` / ``valids[k]`` (H, W) bool of pair k (``valids[k]`` None: every pixel).

    Tracks start on a grid-spread choice of pair 0's inliers and move by each pair's flow while they land
    inside the image, on valid pixels that are inliers of the pair that moves them next; a track's
    disparity at frame k is read (bilinear) where its 4 neighbours agree within ``max_disparity_step_px``
    (else the track stops after that frame's position). The newest frame N has positions only."""
    pairs = len(flows)
    height, width = disparities[0].shape
    start = _spread_pixels(inliers[0] & (disparities[0] > config.min_disparity)
                           & (True if valids[0] is None else valids[0]), config.tracks, config.seed)
    ids = np.arange(start.size)
    u = (start % width).astype(np.float64)
    v = (start // width).astype(np.float64)
    d = disparities[0].reshape(-1)[start].astype(np.float64)
    parts = [(ids, np.zeros_like(ids), u, v, d)]
    flow_uv = flows[0].reshape(-1, 2)[start].astype(np.float64)
    for k in range(1, pairs + 1):
        u, v = u + flow_uv[:, 0], v + flow_uv[:, 1]
        b = config.border_px
        inside = (u >= b) & (u < width - 1 - b) & (v >= b) & (v < height - 1 - b)
        ids, u, v = ids[inside], u[inside], v[inside]
        if k == pairs or ids.size == 0:
            parts.append((ids, np.full_like(ids, k), u, v, np.full(ids.size, np.nan)))
            break
        d, corners = _bilinear(disparities[k], u, v)
        ui, vi = np.rint(u).astype(np.intp), np.rint(v).astype(np.intp)
        usable = inliers[k][vi, ui] & (corners.min(axis=0) > config.min_disparity)
        usable &= (corners.max(axis=0) - corners.min(axis=0)) <= config.max_disparity_step_px
        if valids[k] is not None:
            usable &= valids[k][vi, ui]
        # the position at k came from a trusted flow: it is kept; the disparity and what follows only where usable
        parts.append((ids, np.full_like(ids, k), u, v, np.where(usable, d, np.nan)))
        ids, u, v = ids[usable], u[usable], v[usable]
        flow_uv, _ = _bilinear(flows[k], u, v)
    track, frame, uu, vv, dd = (np.concatenate(column) for column in zip(*parts))
    return Tracks(track, frame, uu, vv, dd, int(start.size), pairs + 1)


@dataclass
class WindowResult:
    """Outcome of :func:`refine_window`; when not ``ok``, ``relative`` are the input poses."""

    ok: bool
    relative: np.ndarray  # (N, 4, 4) T(k -> k+1) for the window's pairs
    reason: str | None = None
    tracks: int = 0  # tracks that reached the second frame
    observations: int = 0
    evaluations: int = 0  # least_squares' evaluations of the residuals


def _chain(relative: np.ndarray) -> np.ndarray:
    """Poses of frames 0..N in frame 0 (``W_k``, camera k -> frame 0) from the N relative poses."""
    poses = [np.eye(4)]
    for pose in relative:
        poses.append(poses[-1] @ pose)
    return np.stack(poses)


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """SO(3)'s left Jacobians (K, 3, 3) of rotation vectors (K, 3): ``d exp(phi) Y / d phi = -[exp(phi) Y]x J``."""
    theta2 = (phi * phi).sum(axis=1)[:, None, None]
    small = theta2 < 1e-10
    theta = np.sqrt(np.where(small, 1.0, theta2))
    a = np.where(small, 0.5, (1 - np.cos(theta)) / np.where(small, 1.0, theta2))
    b = np.where(small, 1.0 / 6.0, (theta - np.sin(theta)) / (theta * np.where(small, 1.0, theta2)))
    K = hat(phi)
    return np.eye(3) + a * K + b * (K @ K)


class _Window:
    """The least-squares problem of one window: residuals and their sparse Jacobian in the unknowns
    ``x = [rho (N, 3), phi (N, 3), d (M)]``, frame k's pose ``X_k = exp(phi_k) (R0_k X + t0_k) + rho_k``."""

    def __init__(self, tracks: Tracks, relative: np.ndarray, camera: Camera, config: WindowConfig) -> None:
        self.pairs = pairs = relative.shape[0]
        seen_later = np.zeros(tracks.count, dtype=bool)
        seen_later[tracks.track[tracks.frame > 0]] = True  # only tracks seen again constrain a pose
        keep = seen_later[tracks.track]
        self.count = count = int(seen_later.sum())
        track = (np.cumsum(seen_later) - 1)[tracks.track[keep]]
        frame = tracks.frame[keep]
        u, v, d_obs = tracks.u[keep], tracks.v[keep], tracks.disparity[keep]
        c = camera
        self.fx, self.fy, self.cx, self.cy, self.fb = c.fx, c.fy, c.cx, c.cy, c.fx * c.baseline
        origin = frame == 0
        self.ray = np.ones((count, 3))
        self.ray[track[origin], 0] = (u[origin] - c.cx) / c.fx
        self.ray[track[origin], 1] = (v[origin] - c.cy) / c.fy
        self.d0 = np.zeros(count)
        self.d0[track[origin]] = d_obs[origin]
        later = ~origin
        self.frame_l, self.track_l = frame[later] - 1, track[later]  # pose index (0 = frame 1) and track
        self.u_l, self.v_l = u[later], v[later]
        # each later observation's predecessor, the same track one frame earlier: its index among the later
        # observations, or -1 where it is the start pixel (frame 0, fixed)
        key = track.astype(np.int64) * tracks.frames + frame
        order = np.argsort(key)
        previous = order[np.searchsorted(key[order], key[later] - 1)]
        self.prev = np.where(frame[previous] > 0, np.searchsorted(np.flatnonzero(later), previous), -1)
        self.step_u, self.step_v = self.u_l - u[previous], self.v_l - v[previous]  # each pair's flow
        self.start_u, self.start_v = u[previous], v[previous]
        self.at_d = np.flatnonzero(~np.isnan(d_obs[later]))  # later observations with a disparity
        self.d_l = d_obs[later][self.at_d]
        self.sigma_f, self.sigma_d = config.flow_noise_px, config.disparity_noise_px
        self.min_disparity = config.min_disparity * 0.5  # a point's disparity stays positive: in front of frame 0
        inverse = np.linalg.inv(_chain(relative))  # camera-from-oldest: the initial guess
        self.R0, self.t0 = inverse[1:, :3, :3], inverse[1:, :3, 3]
        self.observations = len(track)

    @property
    def unknowns(self) -> int:
        return 6 * self.pairs + self.count

    def poses(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``R_k, t_k`` (camera-from-oldest) of frames 1..N and the rotation vectors at ``x``."""
        rho, phi = x[:3 * self.pairs].reshape(-1, 3), x[3 * self.pairs:6 * self.pairs].reshape(-1, 3)
        rotation = so3_exp(phi)
        return rotation @ self.R0, np.einsum("kij,kj->ki", rotation, self.t0) + rho, phi

    def _points(self, x: np.ndarray):
        R, t, phi = self.poses(x)
        disparity = np.maximum(x[6 * self.pairs:], self.min_disparity)
        X = self.ray[self.track_l] * (self.fb / disparity[self.track_l])[:, None]  # in the oldest frame
        Xk = np.einsum("nij,nj->ni", R[self.frame_l], X) + t[self.frame_l]
        return R, t, phi, disparity, X, Xk, np.maximum(Xk[:, 2], 1e-3)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        _, _, _, disparity, _, Xk, z = self._points(x)
        pu, pv = self.fx * Xk[:, 0] / z + self.cx, self.fy * Xk[:, 1] / z + self.cy
        linked = self.prev >= 0
        before_u = np.where(linked, pu[self.prev], self.start_u)
        before_v = np.where(linked, pv[self.prev], self.start_v)
        return np.concatenate(((disparity - self.d0) / self.sigma_d,
                               (pu - before_u - self.step_u) / self.sigma_f,
                               (pv - before_v - self.step_v) / self.sigma_f,
                               (self.fb / z[self.at_d] - self.d_l) / self.sigma_d))

    def jacobian(self, x: np.ndarray) -> "csr_matrix":
        from scipy.sparse import coo_matrix

        R, t, phi, disparity, X, Xk, z = self._points(x)
        n, count, pairs = Xk.shape[0], self.count, self.pairs
        fx, fy = self.fx, self.fy
        # d(pu, pv) / dXk and dXk / d(rho, phi, d) of every later observation
        dpu = np.stack((fx / z, np.zeros(n), -fx * Xk[:, 0] / z ** 2), axis=1)
        dpv = np.stack((np.zeros(n), fy / z, -fy * Xk[:, 1] / z ** 2), axis=1)
        rho = x[:3 * pairs].reshape(-1, 3)
        dphi = -hat(Xk - rho[self.frame_l]) @ _left_jacobian(phi)[self.frame_l]  # (n, 3, 3)
        dd = -np.einsum("nij,nj->ni", R[self.frame_l], X) / disparity[self.track_l][:, None]  # (n, 3)
        rows, cols, vals = [np.arange(count)], [6 * pairs + np.arange(count)], [np.full(count, 1 / self.sigma_d)]

        def add(row: np.ndarray, at: np.ndarray, gradient: np.ndarray, sign: float, scale: float) -> None:
            """Entries of residual rows ``row`` for a term ``sign * g . Xk`` of the observations ``at``."""
            g = gradient[at] * (sign / scale)
            frame, trk = self.frame_l[at], self.track_l[at]
            for axis in range(3):
                rows.extend((row, row))
                cols.extend((3 * frame + axis, 3 * pairs + 3 * frame + axis))
                vals.extend((g[:, axis], np.einsum("ni,ni->n", g, dphi[at, :, axis])))
            rows.append(row)
            cols.append(6 * pairs + trk)
            vals.append(np.einsum("ni,ni->n", g, dd[at]))

        every = np.arange(n)
        linked = np.flatnonzero(self.prev >= 0)
        for block, gradient in enumerate((dpu, dpv)):
            first = count + block * n
            add(first + every, every, gradient, 1.0, self.sigma_f)
            add(first + linked, self.prev[linked], gradient, -1.0, self.sigma_f)
        dz = np.stack((np.zeros(n), np.zeros(n), -self.fb / z ** 2), axis=1)
        add(count + 2 * n + np.arange(self.at_d.size), self.at_d, dz, 1.0, self.sigma_d)
        shape = (count + 2 * n + self.at_d.size, self.unknowns)
        return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape).tocsr()


def refine_window(tracks: Tracks, relative: np.ndarray, camera: Camera,
                  config: WindowConfig = WindowConfig()) -> WindowResult:
    """Refine the window's relative poses ``relative`` (N, 4, 4) (``T(k -> k+1)``, the two-frame estimates, the
    initial guess) over ``tracks`` (:func:`chain_tracks`) by robust stereo reprojection (see the module doc)."""
    from scipy.optimize import least_squares  # here: importing it costs a start-up the window-less runs skip

    relative = np.asarray(relative, dtype=np.float64)
    pairs = relative.shape[0]
    if tracks.frames != pairs + 1:
        raise ValueError(f"tracks span {tracks.frames} frames but there are {pairs} relative poses")
    problem = _Window(tracks, relative, camera, config)
    if problem.count < config.min_tracks:
        return WindowResult(False, relative.copy(), f"only {problem.count} tracks reach a second frame",
                            problem.count, problem.observations)
    x0 = np.concatenate((np.zeros(6 * pairs), problem.d0))
    # No bounds (a point stays in front of the cameras through the residuals' clamps): bounds switch trf to its
    # reflective variant, whose steps converged too slowly here. lsmr's tolerances tight: its inexact steps were
    # the other cause of slow convergence.
    solution = least_squares(problem.residuals, x0, jac=problem.jacobian, loss=config.loss,
                             f_scale=config.loss_scale, x_scale="jac", method="trf", tr_solver="lsmr",
                             tr_options={"atol": 1e-10, "btol": 1e-10}, ftol=config.cost_tolerance,
                             max_nfev=config.max_iterations)
    if not np.isfinite(solution.x).all():
        return WindowResult(False, relative.copy(), "the window refinement diverged", problem.count,
                            problem.observations)
    R, t, _ = problem.poses(solution.x)
    inverse = np.tile(np.eye(4), (pairs + 1, 1, 1))
    inverse[1:, :3, :3], inverse[1:, :3, 3] = R, t
    poses = np.linalg.inv(inverse)  # camera k -> oldest
    refined = np.linalg.inv(poses[:-1]) @ poses[1:]
    return WindowResult(True, refined, None, problem.count, problem.observations, int(solution.nfev))
