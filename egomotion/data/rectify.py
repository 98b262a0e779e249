"""Raw stereo made rectified, once per sequence: the rectified :class:`~egomotion.camera.Camera` and the remap
tables of a :class:`~egomotion.data.calibration.StereoCalibration`.

Where each camera's ``R`` and ``P`` are given (camera_info, OpenCV's ``R1 R2 P1 P2``) the tables are exactly what
ROS's image_proc builds: ``initUndistortRectifyMap(K, D, R, P, CV_16SC2)`` (``cv2.fisheye``'s for the equidistant
model) and a bilinear ``remap``; only where the two projections differ in their intrinsics (no one rectified
camera) is the right image remapped onto the left's. Where only ``R``, ``T`` are given, ``stereoRectify`` (``CALIB_ZERO_DISPARITY``,
``alpha=0``: valid pixels only, as ROS's camera_calibration) makes them first. A pair that is rectified already (no
distortion, no rotation, the same intrinsics, a purely horizontal baseline) is not remapped at all.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..camera import Camera, CalibrationError
from .calibration import EQUIDISTANT, CalibrationFileError, CameraModel, StereoCalibration

_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Rectification:
    """The rectified camera at the images' size and, for raw images, the left and right remap tables."""

    camera: Camera
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
    how: str = "rectified already"
    # R1: rotates a point from the raw left camera's frame into the rectified one (ground truth is rotated with it)
    left_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def apply(self, image: np.ndarray, right: bool) -> np.ndarray:
        """``image`` (the left, or with ``right`` the right one) rectified; itself when no remap is needed."""
        if self.maps is None:
            return image
        map1, map2 = self.maps[1 if right else 0]
        return cv2.remap(image, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _plain(camera: CameraModel) -> bool:
    """No distortion, no rectifying rotation, and a projection equal to the intrinsics (where given)."""
    if camera.D.size and np.any(np.abs(camera.D) > _TOLERANCE):
        return False
    if camera.R is not None and not np.allclose(camera.R, np.eye(3), atol=_TOLERANCE):
        return False
    return camera.P is None or np.allclose(camera.P[:, :3], camera.K, atol=1e-6)


def _check_size(calib: StereoCalibration, size: tuple[int, int]) -> None:
    for side, camera in (("left", calib.left), ("right", calib.right)):
        if camera.size is not None and tuple(camera.size) != tuple(size):
            raise CalibrationFileError(
                f"{calib.source}: the {side} camera is calibrated for {camera.size[0]}x{camera.size[1]} images, the "
                f"frames are {size[0]}x{size[1]} (calibrate at the recorded size, or record at the calibrated one)")


def _same_intrinsics(P1: np.ndarray, P2: np.ndarray) -> bool:
    return (abs(P1[0, 2] - P2[0, 2]) <= 0.5 and abs(P1[1, 2] - P2[1, 2]) <= 0.5
            and abs(P1[0, 0] - P2[0, 0]) <= 1e-6 * P1[0, 0] and abs(P1[1, 1] - P2[1, 1]) <= 1e-6 * P1[1, 1])


def _with_intrinsics(P2: np.ndarray, P1: np.ndarray) -> np.ndarray:
    """``P2``'s camera (the same baseline) with ``P1``'s rectified intrinsics."""
    P = P1.copy()
    P[0, 3] = P2[0, 3] * P1[0, 0] / P2[0, 0]
    P[1, 3] = P2[1, 3] * P1[1, 1] / P2[1, 1]
    return P


def camera_from_projections(P1: np.ndarray, P2: np.ndarray, size: tuple[int, int], source: str) -> Camera:
    """The rectified camera of two rectified projections (``P2[0, 3] = -fx * baseline``)."""
    fx = P1[0, 0]
    baseline = -(P2[0, 3] - P1[0, 3]) / fx
    if not _same_intrinsics(P1, P2):
        raise CalibrationFileError(
            f"{source}: the rectified projections differ (left fx, cx, cy {P1[0, 0]:.3f}, {P1[0, 2]:.3f}, "
            f"{P1[1, 2]:.3f}; right {P2[0, 0]:.3f}, {P2[0, 2]:.3f}, {P2[1, 2]:.3f}): expected one rectified camera "
            f"(stereoRectify with CALIB_ZERO_DISPARITY)")
    if not baseline > 0:
        raise CalibrationFileError(
            f"{source}: the right camera is not to the right of the left (baseline {baseline:.4f} m from P2[0,3] = "
            f"{P2[0, 3]:.4f}, expected P2[0,3] = -fx * baseline < 0): are left and right swapped?")
    try:
        return Camera(fx=float(fx), fy=float(P1[1, 1]), cx=float(P1[0, 2]), cy=float(P1[1, 2]),
                      baseline=float(baseline), width=int(size[0]), height=int(size[1]))
    except CalibrationError as exc:
        raise CalibrationFileError(f"{source}: {exc}") from None


def _stereo_rectify(calib: StereoCalibration, size: tuple[int, int]) -> tuple[CameraModel, CameraModel]:
    """Both cameras with the ``R`` and ``P`` of OpenCV's stereo rectification of ``calib.R``, ``calib.T``."""
    left, right = calib.left, calib.right
    R = np.ascontiguousarray(calib.R, dtype=np.float64)  # a slice of a 4x4 pose is not contiguous: OpenCV refuses it
    T = np.ascontiguousarray(calib.T, dtype=np.float64).reshape(3, 1)
    if left.model != right.model:
        raise CalibrationFileError(f"{calib.source}: the left camera is {left.model}, the right {right.model} "
                                   f"(one distortion model for both is expected)")
    if left.model == EQUIDISTANT:
        R1, R2, P1, P2, _ = cv2.fisheye.stereoRectify(
            left.K, left.D[:4].reshape(4, 1), right.K, right.D[:4].reshape(4, 1), size, R, T,
            flags=cv2.CALIB_ZERO_DISPARITY, newImageSize=size, balance=0.0, fov_scale=1.0)
    else:
        R1, R2, P1, P2, *_ = cv2.stereoRectify(left.K, left.D, right.K, right.D, size, R, T,
                                               flags=cv2.CALIB_ZERO_DISPARITY, alpha=0, newImageSize=size)
    return (CameraModel(left.K, left.D, left.model, left.size, R1, P1),
            CameraModel(right.K, right.D, right.model, right.size, R2, P2))


def _maps(camera: CameraModel, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    if camera.model == EQUIDISTANT:
        return cv2.fisheye.initUndistortRectifyMap(camera.K, camera.D[:4].reshape(4, 1), camera.R, camera.P,
                                                   size, cv2.CV_16SC2)
    return cv2.initUndistortRectifyMap(camera.K, camera.D, camera.R, camera.P, size, cv2.CV_16SC2)


def rectification(calib: StereoCalibration, size: tuple[int, int]) -> Rectification:
    """How to rectify the frames (``size``: their width, height) of ``calib``; ``CalibrationFileError`` names what
    is missing (``T``) or inconsistent (sizes, swapped cameras)."""
    _check_size(calib, size)
    left, right = calib.left, calib.right
    if left.P is not None and right.P is not None:
        how = "remapped with the given K, D, R, P"
        if not (_plain(left) and _plain(right)) and not _same_intrinsics(left.P, right.P):
            # raw images are remapped anyway: the right one onto the left's rectified intrinsics, so that both share
            # one camera (a projection pair without CALIB_ZERO_DISPARITY, or with its own focal length)
            right = replace(right, P=_with_intrinsics(right.P, left.P))
            how += " (the right camera onto the left's rectified intrinsics)"
        camera = camera_from_projections(left.P, right.P, size, calib.source)
        if _plain(left) and _plain(right):
            return Rectification(camera)
        return Rectification(camera, (_maps(left, size), _maps(right, size)), how,
                             left.R if left.R is not None else np.eye(3))
    if calib.R is None or calib.T is None:
        missing = " and ".join(name for name, value in (("R", calib.R), ("T", calib.T)) if value is None)
        raise CalibrationFileError(f"{calib.source} has K and D of both cameras but no {missing} (the right camera's "
                                   f"pose relative to the left) and no rectified projections P1, P2")
    T = np.asarray(calib.T, dtype=np.float64).reshape(3)
    if (_plain(left) and _plain(right) and np.allclose(left.K, right.K, atol=1e-6)
            and np.allclose(calib.R, np.eye(3), atol=_TOLERANCE) and np.all(np.abs(T[1:]) <= _TOLERANCE)):
        P1 = np.hstack([left.K, np.zeros((3, 1))])
        P2 = P1.copy()
        P2[0, 3] = left.K[0, 0] * T[0]  # x_r = x_l + T: P2[0,3] = fx * T[0] = -fx * baseline
        return Rectification(camera_from_projections(P1, P2, size, calib.source))
    left, right = _stereo_rectify(calib, size)
    camera = camera_from_projections(left.P, right.P, size, calib.source)
    return Rectification(camera, (_maps(left, size), _maps(right, size)), "stereoRectify of the given R, T", left.R)
