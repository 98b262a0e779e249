"""Synthetic stereo sequences with exact ground truth, for tests and benchmarks.

A KITTI-like street corridor is ray cast analytically (no rasteriser, no GPU): a ground plane, two
building walls, parked "cars" (axis-aligned boxes) along both kerbs, and one independently moving box
(a van that weaves and drives at its own speed). Every surface carries a procedural multi-scale
texture (a sum of rotated, bilinearly sampled random tiles, with the octaves finer than ~2 px faded
out per pixel, like mip-mapping) so OpenCV StereoSGBM and DIS optical flow work on the renders. The
rig moves ~1 m per frame forward with small yaw/pitch/roll oscillations and a lateral sway.

Ground truth per frame t (all at the render resolution, left camera):

* ``left``, ``right``: uint8 grey images at t (the right camera is ``baseline`` metres to the right);
* ``depth`` (m) and ``disparity`` (px, ``fx * b / Z``), 0 on the sky; ``disparity_valid`` also
  excludes pixels hidden from the right camera;
* ``flow`` (H, W, 2) t->t+1 in pixels, exact (rigid reprojection, with the van's own motion on the
  van); ``flow_valid``: a surface, in front of camera t+1, inside the image and not occluded at t+1;
* ``moving_mask``: pixels on the van; ``pose``: ``T(t->t+1)`` (4x4, pose of camera t+1 in camera
  t's frame); ``pose_world``: camera t in camera 0's frame (KITTI convention);
  ``object_motion``: the van's rigid motion t->t+1 expressed in camera t's frame.

Usage::

    frames = render_sequence(n_frames=5, width=448, height=128, seed=0)
    f = frames[0]   # f.left, f.right, frames[1].left, f.flow, f.disparity, f.pose, f.camera ...

Coordinates follow ARCHITECTURE.md (x right, y down, z forward; the ground is at y = +camera height).
Rendering costs ~0.1-0.3 s per frame at 448x128 on one core (two textured casts plus occlusion casts).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..camera import Camera

# KITTI odometry grey camera (sequence 00-02 calibration), native 1241x376.
KITTI_LIKE = Camera(fx=718.856, fy=718.856, cx=607.1928, cy=185.2157, baseline=0.5372, width=1241, height=376)

_SKY = -1
_TILE = 256  # texture tile size (lattice cells per period)


@dataclass(frozen=True)
class Box:
    """A box ``lo <= p <= hi`` in its own frame; ``surface`` indexes the texture/albedo tables."""

    lo: np.ndarray
    hi: np.ndarray
    surface: int


@dataclass(frozen=True)
class TurnPath:
    """The rig's path through a right turn: straight along +z to ``start_z``, an arc of ``radius`` through
    ``angle`` radians (yaw grows: the heading swings from +z towards +x), then straight on the new heading."""

    start_z: float
    radius: float
    angle: float

    def at(self, distance: float) -> tuple[np.ndarray, float]:
        """(position (3,), heading in radians) after ``distance`` metres along the path."""
        if distance <= self.start_z:
            return np.array([0.0, 0.0, distance]), 0.0
        arc = self.radius * self.angle
        theta = min(distance - self.start_z, arc) / self.radius
        position = np.array([self.radius * (1.0 - math.cos(theta)), 0.0, self.start_z + self.radius * math.sin(theta)])
        beyond = max(distance - self.start_z - arc, 0.0)
        position += beyond * np.array([math.sin(theta), 0.0, math.cos(theta)])
        return position, theta


@dataclass
class Scene:
    """A street corridor (or a turning street), the rig's trajectory and the moving van (see the module doc)."""

    seed: int
    ground_y: float  # the ground plane y (metres, world = camera 0 frame)
    walls_x: tuple[float, float] | None  # left and right wall x (None: no walls, the buildings are boxes)
    wall_top_y: float  # walls span wall_top_y <= y <= ground_y
    boxes: list[Box]  # static boxes, world axis-aligned
    van: Box  # the moving box, in its own frame (centred at the origin)
    speed: float  # rig speed, metres per frame
    rig_phase: np.ndarray  # phases of the sway/rotation oscillations
    van_start: np.ndarray  # (x, z) of the van at frame 0
    van_speed: float  # metres per frame along z
    tile: np.ndarray = field(repr=False)  # (TILE, TILE) float32 random texture tile
    offsets: np.ndarray = field(repr=False)  # (n_surfaces, 2) tile offsets per surface
    albedo: np.ndarray = field(repr=False)  # (n_surfaces,) base brightness per surface
    turn: TurnPath | None = None  # None: straight down the corridor
    van_weave: float = 1.4  # amplitude (metres) of the van's sideways weave; its heading follows it

    def camera_pose(self, i: float) -> np.ndarray:
        """4x4 pose of the left camera at frame ``i`` in the world (= camera 0) frame."""
        p = self.rig_phase
        sway = 0.6 if self.turn is None else 0.15  # a turning car keeps to its lane
        offset = np.array([
            sway * (math.sin(0.11 * i + p[0]) - math.sin(p[0])),  # lateral sway
            0.03 * (math.sin(0.7 * i + p[1]) - math.sin(p[1])),  # suspension bounce
            0.0,
        ])
        if self.turn is None:
            centre, heading = np.array([0.0, 0.0, self.speed * i]), 0.0
        else:
            centre, heading = self.turn.at(self.speed * i)
        yaw = 0.05 * (math.sin(0.13 * i + p[2]) - math.sin(p[2]))
        pitch = 0.01 * (math.sin(0.5 * i + p[3]) - math.sin(p[3]))
        roll = 0.006 * (math.sin(0.4 * i + p[4]) - math.sin(p[4]))
        pose = np.eye(4)
        pose[:3, :3] = _rot_y(heading + yaw) @ _rot_x(pitch) @ _rot_z(roll)
        pose[:3, 3] = centre + _rot_y(heading) @ offset
        return pose

    def van_pose(self, i: float) -> np.ndarray:
        """4x4 pose of the van's frame at frame ``i`` in the world frame (it weaves while driving)."""
        x = self.van_start[0] + self.van_weave * math.sin(0.35 * i)
        z = self.van_start[1] + self.van_speed * i
        pose = np.eye(4)
        # the heading follows the weave
        pose[:3, :3] = _rot_y(0.35 * self.van_weave * math.cos(0.35 * i) / max(self.van_speed, 0.3))
        pose[:3, 3] = (x, self.ground_y, z)  # the van's frame sits on the ground (its box spans y <= 0)
        return pose


@dataclass
class SyntheticFrame:
    """One rendered frame with ground truth towards the next frame (see the module doc)."""

    index: int
    camera: Camera
    left: np.ndarray  # uint8 (H, W)
    right: np.ndarray  # uint8 (H, W)
    depth: np.ndarray  # float32 (H, W) metres, 0 = sky
    disparity: np.ndarray  # float32 (H, W) pixels, 0 = sky
    disparity_valid: np.ndarray  # bool (H, W): a surface also visible from the right camera
    flow: np.ndarray  # float32 (H, W, 2) pixels t -> t+1 (0 on the sky)
    flow_valid: np.ndarray  # bool (H, W)
    moving_mask: np.ndarray  # bool (H, W): the independently moving van
    pose: np.ndarray  # float64 (4, 4) T(t -> t+1)
    pose_world: np.ndarray  # float64 (4, 4) camera t in camera 0's frame
    object_motion: np.ndarray  # float64 (4, 4) van points at t -> t+1, in camera t's frame


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def make_scene(seed: int = 0) -> Scene:
    """A random street corridor (deterministic in ``seed``)."""
    rng = np.random.default_rng(seed)
    ground_y = 1.65
    walls_x = (-float(rng.uniform(7.0, 9.0)), float(rng.uniform(7.0, 9.0)))
    boxes: list[Box] = []
    surface = 4  # 0 ground, 1 left wall, 2 right wall, 3 van, then the static boxes
    for side in (-1.0, 1.0):
        z = float(rng.uniform(2.0, 8.0))
        while z < 260.0:
            length = float(rng.uniform(3.5, 5.0))
            x_in = side * float(rng.uniform(3.6, 4.4))
            width = float(rng.uniform(1.6, 2.0))
            height = float(rng.uniform(1.3, 2.2))
            x0, x1 = sorted((x_in, x_in + side * width))
            boxes.append(Box(np.array([x0, ground_y - height, z]), np.array([x1, ground_y, z + length]), surface))
            surface += 1
            z += length + float(rng.uniform(1.5, 12.0))
        # a few tall pillars against the walls (lamp posts / porches) for vertical structure near the rig
        for _ in range(12):
            z = float(rng.uniform(3.0, 250.0))
            x_wall = walls_x[0] if side < 0 else walls_x[1]
            x0, x1 = sorted((x_wall, x_wall - side * float(rng.uniform(0.4, 1.2))))
            boxes.append(Box(np.array([x0, ground_y - float(rng.uniform(3.0, 6.0)), z]),
                             np.array([x1, ground_y, z + float(rng.uniform(0.4, 1.5))]), surface))
            surface += 1
    van = Box(np.array([-1.1, -2.3, -2.6]), np.array([1.1, 0.0, 2.6]), 3)
    n_surfaces = surface
    tile = rng.random((_TILE, _TILE), dtype=np.float32)
    return Scene(
        seed=seed, ground_y=ground_y, walls_x=walls_x, wall_top_y=ground_y - float(rng.uniform(9.0, 14.0)),
        boxes=boxes, van=van, speed=float(rng.uniform(0.85, 1.15)), rig_phase=rng.uniform(0, 2 * math.pi, 5),
        van_start=np.array([float(rng.uniform(-1.2, 1.2)), float(rng.uniform(11.0, 14.0))]),
        van_speed=float(rng.uniform(1.25, 1.45)) * 1.0,
        tile=tile, offsets=rng.uniform(0, _TILE, (n_surfaces, 2)),
        albedo=rng.uniform(0.45, 1.0, n_surfaces),
    )


def make_following_scene(seed: int = 0, distance: float = 8.0, relative_speed: float = 1.0,
                         weave: float = 0.5) -> Scene:
    """:func:`make_scene`'s street with a truck ahead in the rig's lane instead of the van: a 2.5 x 3.2 x 6 m box
    whose centre is ``distance`` metres ahead at frame 0, driving at ``relative_speed`` times the rig's speed and
    weaving ``weave`` metres sideways. At the rig's own speed its image moves far less than the world's (only the
    rig's sway and yaw move it) while it covers about a third of the frame: the lead vehicle in traffic, which a
    largest-consensus estimator fed unguided flow takes for the world (docs/benchmarks.md, "A lead vehicle")."""
    scene = make_scene(seed)
    truck = Box(np.array([-1.25, -3.2, -3.0]), np.array([1.25, 0.0, 3.0]), scene.van.surface)
    return replace(scene, van=truck, van_start=np.array([0.0, float(distance)]),
                   van_speed=scene.speed * float(relative_speed), van_weave=float(weave))


def make_turning_scene(seed: int = 0, frames_before_turn: float = 8.0, speed: float | None = None,
                       radius: float | None = None) -> Scene:
    """A street that meets a cross street at a T junction, and a rig that turns right into it: ``speed`` metres a
    frame (None: 0.85-1.15), straight for ``frames_before_turn`` frames, then a 90 degree arc of ``radius`` metres
    (None: 9-13 m, a yaw rate of 4-7 degrees a frame), then down the cross street. Buildings are boxes of random
    length, depth and height lining both streets, parked cars along the kerbs, the van driving on down the main
    street (deterministic in ``seed``)."""
    rng = np.random.default_rng(seed + 7919)
    ground_y = 1.65
    drawn_speed, drawn_radius = float(rng.uniform(0.85, 1.15)), float(rng.uniform(9.0, 13.0))
    speed = drawn_speed if speed is None else float(speed)
    radius = drawn_radius if radius is None else float(radius)
    left, right, half_cross = (float(rng.uniform(7.0, 9.0)), float(rng.uniform(6.0, 7.5)),
                               float(rng.uniform(6.5, 8.0)))
    start_z = speed * frames_before_turn
    cross_z = start_z + radius  # the cross street's centre line: where the arc ends
    end = 160.0
    boxes: list[Box] = []
    surface = 4  # 0 ground, 1-2 unused (no walls), 3 van, then the boxes

    def add(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> None:
        nonlocal surface
        boxes.append(Box(np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64), surface))
        surface += 1

    def facade(axis: int, face: float, side: float, start: float, stop: float) -> None:
        """Buildings along a street: their fronts at ``face`` on ``axis`` (0: x, 2: z), backs away by ``side``."""
        along = start
        while along < stop:
            length = min(float(rng.uniform(8.0, 22.0)), stop - along)
            depth, top = float(rng.uniform(10.0, 16.0)), ground_y - float(rng.uniform(8.0, 15.0))
            a, b = sorted((face, face + side * depth))
            if axis == 0:
                add((a, top, along), (b, ground_y, along + length))
            else:
                add((along, top, a), (along + length, ground_y, b))
            along += length

    def cars(axis: int, kerb: float, side: float, start: float, stop: float) -> None:
        """Parked cars along a kerb: ``kerb`` is the coordinate on ``axis`` of their inner side."""
        along = start + float(rng.uniform(0.0, 6.0))
        while along < stop:
            length, width, height = (float(rng.uniform(3.5, 5.0)), float(rng.uniform(1.6, 2.0)),
                                     float(rng.uniform(1.3, 2.2)))
            inner = kerb + side * float(rng.uniform(0.0, 0.8))
            a, b = sorted((inner, inner + side * width))
            if axis == 0:
                add((a, ground_y - height, along), (b, ground_y, along + length))
            else:
                add((along, ground_y - height, a), (along + length, ground_y, b))
            along += length + float(rng.uniform(1.5, 12.0))

    facade(0, -left, -1.0, -30.0, end)  # the main street's left side, past the junction
    facade(0, right, 1.0, -30.0, cross_z - half_cross)  # its right side up to the corner
    facade(0, right, 1.0, cross_z + half_cross, end)  # and beyond the junction
    facade(2, cross_z - half_cross, -1.0, right, end)  # the cross street's two sides
    facade(2, cross_z + half_cross, 1.0, right, end)
    add((-60.0, ground_y - 25.0, end), (60.0, ground_y, end + 10.0))  # the far ends of both streets
    add((end, ground_y - 25.0, cross_z - 60.0), (end + 10.0, ground_y, cross_z + 60.0))
    cars(0, 3.6, 1.0, -20.0, cross_z - half_cross - 3.0)
    cars(0, -3.6, -1.0, -20.0, end - 10.0)
    cars(0, 3.6, 1.0, cross_z + half_cross + 3.0, end - 10.0)
    cars(2, cross_z - 3.6, -1.0, right + 3.0, end - 10.0)
    cars(2, cross_z + 3.6, 1.0, right + 3.0, end - 10.0)
    van = Box(np.array([-1.1, -2.3, -2.6]), np.array([1.1, 0.0, 2.6]), 3)
    return Scene(
        seed=seed, ground_y=ground_y, walls_x=None, wall_top_y=ground_y, boxes=boxes, van=van, speed=speed,
        rig_phase=rng.uniform(0, 2 * math.pi, 5),
        van_start=np.array([float(rng.uniform(-1.2, 1.2)), float(rng.uniform(11.0, 14.0))]),
        van_speed=float(rng.uniform(1.25, 1.45)), tile=rng.random((_TILE, _TILE), dtype=np.float32),
        offsets=rng.uniform(0, _TILE, (surface, 2)), albedo=rng.uniform(0.45, 1.0, surface),
        turn=TurnPath(start_z=start_z, radius=radius, angle=math.pi / 2),
    )


class _Hits:
    """Nearest hit per ray: distance along the ray (= camera depth), surface id, normal axis, face coords."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.t = np.full(shape, np.inf)
        self.surface = np.full(shape, _SKY, dtype=np.int32)
        self.normal = np.zeros(shape + (3,), dtype=np.float32)  # world normal
        self.st = np.zeros(shape + (2,), dtype=np.float64)  # texture coordinates on the face, metres

    def update(self, region: tuple[slice, slice], t: np.ndarray, surface: np.ndarray | int,
               normal: np.ndarray, st: np.ndarray) -> None:
        closer = t < self.t[region]
        if not closer.any():
            return
        for name, value in (("t", t), ("surface", surface), ("normal", normal), ("st", st)):
            target = getattr(self, name)[region]
            if np.ndim(value) == 0:
                target[closer] = value
            else:
                target[closer] = value[closer]


def _rays(camera: Camera, rotation: np.ndarray) -> np.ndarray:
    """World directions (H, W, 3) with unit camera-z component, so the ray parameter is the depth Z."""
    u = np.arange(camera.width, dtype=np.float64)
    v = np.arange(camera.height, dtype=np.float64)
    d = np.empty((camera.height, camera.width, 3))
    d[..., 0] = ((u - camera.cx) / camera.fx)[None, :]
    d[..., 1] = ((v - camera.cy) / camera.fy)[:, None]
    d[..., 2] = 1.0
    return d @ rotation.T


def _plane(hits: _Hits, origin: np.ndarray, rays: np.ndarray, axis: int, value: float, surface: int,
           limits: tuple[int, float, float] | None, st_axes: tuple[int, int]) -> None:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (value - origin[axis]) / rays[..., axis]
    point = origin + t[..., None] * rays
    ok = np.isfinite(t) & (t > 1e-3)
    if limits is not None:
        lim_axis, lo, hi = limits
        ok &= (point[..., lim_axis] >= lo) & (point[..., lim_axis] <= hi)
    t = np.where(ok, t, np.inf)
    normal = np.zeros(3, dtype=np.float32)
    normal[axis] = -1.0 if origin[axis] < value else 1.0
    normal_map = np.broadcast_to(normal, t.shape + (3,))
    hits.update((slice(None), slice(None)), t, surface, normal_map, point[..., list(st_axes)])


def _box_region(camera: Camera, cam_from_world: np.ndarray, corners_world: np.ndarray) -> tuple[slice, slice] | None:
    """Pixel rectangle that can see the box (None: not visible), from its projected corners."""
    c = corners_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    if (c[:, 2] <= 0.05).all():
        return None
    if (c[:, 2] <= 0.05).any():
        return (slice(None), slice(None))
    u = camera.fx * c[:, 0] / c[:, 2] + camera.cx
    v = camera.fy * c[:, 1] / c[:, 2] + camera.cy
    u0, u1 = max(int(math.floor(u.min())) - 1, 0), min(int(math.ceil(u.max())) + 2, camera.width)
    v0, v1 = max(int(math.floor(v.min())) - 1, 0), min(int(math.ceil(v.max())) + 2, camera.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return (slice(v0, v1), slice(u0, u1))


def _box(hits: _Hits, region: tuple[slice, slice], origin: np.ndarray, rays: np.ndarray, box: Box,
         local_rotation: np.ndarray | None = None, surface_of_faces: int | None = None) -> None:
    """Slab test of the rays in ``region`` against ``box`` (in local coordinates if a rotation is given)."""
    r = rays[region]
    o = origin
    if local_rotation is not None:  # rays into the box frame: p_local = R^T (p - origin_box)
        r = r @ local_rotation
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / r
        t1 = (box.lo - o) * inv
        t2 = (box.hi - o) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    tmin = np.where(np.isnan(tmin), -np.inf, tmin)
    tmax = np.where(np.isnan(tmax), np.inf, tmax)
    near = tmin.max(axis=-1)
    far = tmax.min(axis=-1)
    ok = (near <= far) & (near > 1e-3)
    if not ok.any():
        return
    axis = tmin.argmax(axis=-1)
    t = np.where(ok, near, np.inf)
    point = o + t[..., None] * r
    normal_local = np.zeros(t.shape + (3,), dtype=np.float32)
    np.put_along_axis(normal_local, axis[..., None], np.take_along_axis(-np.sign(r), axis[..., None], -1).astype(np.float32), -1)
    normal = normal_local if local_rotation is None else (normal_local @ local_rotation.T.astype(np.float32))
    # face coordinates: the two local axes other than the hit axis (and the third for variety)
    first = np.where(axis == 0, point[..., 2], point[..., 0])
    second = np.where(axis == 1, point[..., 2], point[..., 1])
    st = np.stack((first + 7.0 * axis, second), axis=-1)
    hits.update(region, t, box.surface if surface_of_faces is None else surface_of_faces, normal, st)


def _cast(scene: Scene, camera: Camera, pose: np.ndarray, van_pose: np.ndarray) -> _Hits:
    """Ray cast the scene from a camera at ``pose`` (4x4 world pose) with the van at ``van_pose``."""
    shape = (camera.height, camera.width)
    rays = _rays(camera, pose[:3, :3])
    origin = pose[:3, 3]
    hits = _Hits(shape)
    _plane(hits, origin, rays, 1, scene.ground_y, 0, None, (0, 2))
    for side, surface in (((0, 1), (1, 2)) if scene.walls_x is not None else ()):
        _plane(hits, origin, rays, 0, scene.walls_x[side], surface, (1, scene.wall_top_y, scene.ground_y), (2, 1))
    cam_from_world = np.linalg.inv(pose)
    for box in scene.boxes:
        corners = np.array([[x, y, z] for x in (box.lo[0], box.hi[0]) for y in (box.lo[1], box.hi[1])
                            for z in (box.lo[2], box.hi[2])])
        region = _box_region(camera, cam_from_world, corners)
        if region is not None:
            _box(hits, region, origin, rays, box)
    van = scene.van
    corners_local = np.array([[x, y, z] for x in (van.lo[0], van.hi[0]) for y in (van.lo[1], van.hi[1])
                              for z in (van.lo[2], van.hi[2])])
    corners = corners_local @ van_pose[:3, :3].T + van_pose[:3, 3]
    region = _box_region(camera, cam_from_world, corners)
    if region is not None:
        R = van_pose[:3, :3]
        _box(hits, region, R.T @ (origin - van_pose[:3, 3]), rays, van, local_rotation=R)
    return hits


def _texture(scene: Scene, hits: _Hits, camera: Camera, rays: np.ndarray) -> np.ndarray:
    """Grey level in [0, 1] per pixel: multi-octave tile texture, faded by the pixel footprint, Lambert-shaded."""
    surf = hits.surface
    seen = surf != _SKY
    out = np.full(surf.shape, 0.78, dtype=np.float32)  # flat sky (no texture: invalid for stereo)
    if not seen.any():
        return out
    s = surf[seen]
    st = hits.st[seen]
    t = hits.t[seen]
    normal = hits.normal[seen]
    ray = rays[seen]
    length = np.linalg.norm(ray, axis=-1)
    cos = (np.abs((normal * ray).sum(-1)) / length).clip(0.15, 1.0)
    footprint = t * length / min(camera.fx, camera.fy) / cos  # metres per pixel on the surface
    off = scene.offsets[s]
    tile = scene.tile
    value = np.zeros(s.shape, dtype=np.float32)
    total = np.zeros(s.shape, dtype=np.float32)
    wavelength = 3.0
    for octave in range(9):
        weight = np.clip((wavelength / footprint - 2.5) / 2.5, 0.0, 1.0).astype(np.float32) * wavelength ** 0.3
        if weight.max() <= 0:
            break
        angle = 0.7 * octave + 0.3
        c, sn = math.cos(angle), math.sin(angle)
        x = (c * st[:, 0] - sn * st[:, 1]) / wavelength + off[:, 0] + 37.0 * octave
        y = (sn * st[:, 0] + c * st[:, 1]) / wavelength + off[:, 1] + 91.0 * octave
        x0f, y0f = np.floor(x), np.floor(y)
        fx_, fy_ = (x - x0f).astype(np.float32), (y - y0f).astype(np.float32)
        x0 = x0f.astype(np.int64) % _TILE
        y0 = y0f.astype(np.int64) % _TILE
        x1, y1 = (x0 + 1) % _TILE, (y0 + 1) % _TILE
        sample = (tile[y0, x0] * (1 - fx_) * (1 - fy_) + tile[y0, x1] * fx_ * (1 - fy_)
                  + tile[y1, x0] * (1 - fx_) * fy_ + tile[y1, x1] * fx_ * fy_)
        value += weight * (sample - 0.5)
        total += weight
        wavelength /= 2.0
    texture = 0.5 + 1.6 * value / np.maximum(total, 1e-6)
    light = np.array([0.3, -0.8, -0.45], dtype=np.float32)
    light /= np.linalg.norm(light)
    shade = 0.45 + 0.55 * np.clip(-(normal @ light), 0.0, 1.0)
    out[seen] = np.clip(scene.albedo[s].astype(np.float32) * shade * texture, 0.0, 1.0)
    return out


def _to_uint8(image: np.ndarray, rng: np.random.Generator | None, noise_std: float) -> np.ndarray:
    value = image * 255.0
    if rng is not None and noise_std > 0:
        value = value + rng.normal(0.0, noise_std, image.shape)
    return np.clip(np.rint(value), 0, 255).astype(np.uint8)


def _project(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * points[..., 0] / z + camera.cx
        v = camera.fy * points[..., 1] / z + camera.cy
    return u, v, z


def _visible_at(depth_map: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """True where the point (u, v, z) is inside the image and not behind the surface of ``depth_map``."""
    h, w = depth_map.shape
    inside = np.isfinite(u) & np.isfinite(v) & (z > 0.05) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    out = np.zeros(u.shape, dtype=bool)
    ui = np.rint(np.where(inside, u, 0)).astype(np.int64)
    vi = np.rint(np.where(inside, v, 0)).astype(np.int64)
    # Compare with the nearest neighbours' depths: a point at a depth edge counts as visible if any is close.
    best = np.full(u.shape, np.inf)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            uu = np.clip(ui + du, 0, w - 1)
            vv = np.clip(vi + dv, 0, h - 1)
            best = np.minimum(best, np.abs(depth_map[vv, uu] - z) / np.maximum(z, 1e-6))
    out[inside] = best[inside] < 0.02
    return out


def render_sequence(n_frames: int, width: int = 448, height: int = 128, seed: int = 0,
                    noise_std: float = 0.0, scene: Scene | None = None) -> list[SyntheticFrame]:
    """Render ``n_frames`` consecutive frames (ground truth of frame t points to t+1; see the module doc).

    ``width`` x ``height``: image size (the camera is the KITTI grey camera scaled to it, so
    ``fx != fy`` in general). ``noise_std``: Gaussian image noise in grey levels (seeded).
    ``scene``: reuse a :func:`make_scene` result (default: ``make_scene(seed)``).
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if width < 16 or height < 16:
        raise ValueError(f"image size {width}x{height} is too small (at least 16x16)")
    scene = scene or make_scene(seed)
    camera = KITTI_LIKE.scaled(width, height)
    rng = np.random.default_rng(seed + 1_000_003) if noise_std > 0 else None
    right_offset = np.eye(4)
    right_offset[0, 3] = camera.baseline

    casts: dict[int, _Hits] = {}

    def left_hits(i: int) -> _Hits:
        if i not in casts:
            casts[i] = _cast(scene, camera, scene.camera_pose(i), scene.van_pose(i))
        return casts[i]

    frames = []
    for i in range(n_frames):
        pose_i, pose_next = scene.camera_pose(i), scene.camera_pose(i + 1)
        van_i, van_next = scene.van_pose(i), scene.van_pose(i + 1)
        hits = left_hits(i)
        right_pose = pose_i @ right_offset
        hits_right = _cast(scene, camera, right_pose, van_i)
        rays_l = _rays(camera, pose_i[:3, :3])
        rays_r = _rays(camera, right_pose[:3, :3])
        left = _to_uint8(_texture(scene, hits, camera, rays_l), rng, noise_std)
        right = _to_uint8(_texture(scene, hits_right, camera, rays_r), rng, noise_std)

        seen = hits.surface != _SKY
        depth = np.where(seen, hits.t, 0.0)
        disparity = np.where(seen, camera.fx * camera.baseline / np.where(seen, hits.t, 1.0), 0.0)
        # world points of every pixel, and their position at t+1 (the van's points move with it)
        world = pose_i[:3, 3] + np.where(seen, hits.t, 0.0)[..., None] * rays_l
        moving = hits.surface == scene.van.surface
        van_motion = van_next @ np.linalg.inv(van_i)
        moved = world.copy()
        moved[moving] = world[moving] @ van_motion[:3, :3].T + van_motion[:3, 3]
        next_from_world = np.linalg.inv(pose_next)
        cam_next = moved @ next_from_world[:3, :3].T + next_from_world[:3, 3]
        u1, v1, z1 = _project(camera, cam_next)
        u0 = np.arange(width, dtype=np.float64)[None, :]
        v0 = np.arange(height, dtype=np.float64)[:, None]
        flow = np.stack((u1 - u0, v1 - v0), axis=-1)
        defined = seen & (z1 > 0.05)
        flow = np.where(defined[..., None], flow, 0.0)
        next_depth = np.where(left_hits(i + 1).surface != _SKY, left_hits(i + 1).t, np.inf)
        flow_valid = defined & _visible_at(next_depth, u1, v1, z1)
        # stereo visibility: the point seen from the right camera at (u - d, v)
        right_from_world = np.linalg.inv(right_pose)
        cam_right = world @ right_from_world[:3, :3].T + right_from_world[:3, 3]
        ur, vr, zr = _project(camera, cam_right)
        right_depth = np.where(hits_right.surface != _SKY, hits_right.t, np.inf)
        disparity_valid = seen & _visible_at(right_depth, ur, vr, zr)

        cam_from_world = np.linalg.inv(pose_i)
        frames.append(SyntheticFrame(
            index=i, camera=camera, left=left, right=right,
            depth=depth.astype(np.float32), disparity=disparity.astype(np.float32),
            disparity_valid=disparity_valid, flow=flow.astype(np.float32), flow_valid=flow_valid,
            moving_mask=moving, pose=cam_from_world @ pose_next, pose_world=pose_i.copy(),
            object_motion=cam_from_world @ van_motion @ pose_i,
        ))
        casts.pop(i, None)
    return frames
