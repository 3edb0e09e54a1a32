"""Calibration maths: chessboard intrinsics, stereo extrinsics, and the rig's pose in the
robot frame from the ball held on the racket at known robot poses.

The rig frame is the left camera's frame; ``T_right_left`` maps it into the right camera
(OpenCV's stereo ``R, T``). Reading images and files is ``app.calibration``'s job.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from ..errors import LocatedError
from ..frames import invert_transform, make_transform
from ._camera import PinholeCamera, StereoRig
from ._triangulate import Triangulator

FloatArray = npt.NDArray[np.float64]
ImageU8 = npt.NDArray[np.uint8]

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-10)


class CalibrationError(LocatedError, ValueError):
    """Calibration input that cannot give a result (too few views, degenerate poses):
    ``step: problem``, the step ``intrinsics``, ``stereo``, ``rigid fit`` or
    ``robot-to-camera``."""


def chessboard_points(pattern: tuple[int, int], square_m: float) -> npt.NDArray[np.float32]:
    """(cols·rows, 3) board-frame corners in OpenCV's order (row by row, x fastest)."""
    cols, rows = pattern
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    pts = np.zeros((cols * rows, 3), dtype=np.float32)
    pts[:, :2] = grid * square_m
    return pts


def find_chessboard(image: ImageU8, pattern: tuple[int, int]) -> FloatArray | None:
    """(cols·rows, 2) sub-pixel inner corners of a chessboard in a mono8 image, or None."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(image, pattern, flags=flags)
    if not found:
        return None
    corners = cv2.cornerSubPix(image, corners, (5, 5), (-1, -1), _SUBPIX_CRITERIA)
    return corners.reshape(-1, 2).astype(np.float64)


@dataclass(frozen=True)
class Intrinsics:
    """``K`` (3, 3), ``dist`` (5,) OpenCV k1 k2 p1 p2 k3, RMS reprojection error px."""

    K: FloatArray
    dist: FloatArray
    rms_px: float
    views: int
    image_size: tuple[int, int]


@dataclass(frozen=True)
class StereoExtrinsics:
    """``T_right_left`` (4, 4): left-camera points into the right camera frame; the two
    cameras' intrinsics as refined together with it."""

    T_right_left: FloatArray
    rms_px: float
    pairs: int
    left: Intrinsics
    right: Intrinsics

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T_right_left[:3, 3]))


def calibrate_intrinsics(
    image_points: list[FloatArray],
    pattern: tuple[int, int],
    square_m: float,
    image_size: tuple[int, int],
    fix_k3: bool = True,
) -> Intrinsics:
    """Zhang's method (``cv2.calibrateCamera``) over the corners of ≥ 3 views.

    ``fix_k3`` keeps ``k3 = 0``: for moderate lenses the sixth-order term mostly trades
    off against the principal point and ``k2`` instead of modelling anything.
    """
    if len(image_points) < 3:
        raise CalibrationError(
            "intrinsics", f"need at least 3 chessboard views, got {len(image_points)}"
        )
    obj = chessboard_points(pattern, square_m)
    rms, K, dist, _, _ = cv2.calibrateCamera(
        [obj] * len(image_points),
        [p.astype(np.float32).reshape(-1, 1, 2) for p in image_points],
        image_size,
        None,
        None,
        flags=cv2.CALIB_FIX_K3 if fix_k3 else 0,
        criteria=_CALIB_CRITERIA,
    )
    return Intrinsics(
        K, dist.reshape(-1)[:5].astype(np.float64), float(rms), len(image_points), image_size
    )


def calibrate_stereo(
    left_points: list[FloatArray],
    right_points: list[FloatArray],
    pattern: tuple[int, int],
    square_m: float,
    left: Intrinsics,
    right: Intrinsics,
    refine_intrinsics: bool = True,
) -> StereoExtrinsics:
    """The right camera's pose relative to the left from ≥ 3 simultaneous views.

    Starting from each camera's own intrinsics, ``refine_intrinsics`` adjusts them jointly
    with the pose (one bundle over both cameras): on rendered boards this takes the
    baseline error from ~0.6 mm to ~0.1 mm. Without it the intrinsics stay fixed.
    """
    if len(left_points) != len(right_points):
        raise CalibrationError(
            "stereo",
            f"{len(left_points)} left and {len(right_points)} right views; they must pair up",
        )
    if len(left_points) < 3:
        raise CalibrationError("stereo", f"need at least 3 paired views, got {len(left_points)}")
    obj = chessboard_points(pattern, square_m)
    flags = (
        cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
        if refine_intrinsics
        else cv2.CALIB_FIX_INTRINSIC
    )
    rms, K1, d1, K2, d2, R, T, _, _ = cv2.stereoCalibrate(
        [obj] * len(left_points),
        [p.astype(np.float32).reshape(-1, 1, 2) for p in left_points],
        [p.astype(np.float32).reshape(-1, 1, 2) for p in right_points],
        left.K.copy(),
        left.dist.copy(),
        right.K.copy(),
        right.dist.copy(),
        left.image_size,
        criteria=_CALIB_CRITERIA,
        flags=flags,
    )
    n = len(left_points)
    return StereoExtrinsics(
        make_transform(R, T.reshape(3)),
        float(rms),
        n,
        Intrinsics(K1, d1.reshape(-1)[:5].astype(np.float64), float(rms), n, left.image_size),
        Intrinsics(K2, d2.reshape(-1)[:5].astype(np.float64), float(rms), n, right.image_size),
    )


def fit_rigid_transform(p_a: FloatArray, p_b: FloatArray) -> tuple[FloatArray, float]:
    """Least-squares rigid ``T_b_a`` with ``p_b ≈ T_b_a · p_a`` (Kabsch, no scale) from
    (N, 3) point pairs, N ≥ 3 not collinear; returns it and the RMS residual (m)."""
    a = np.asarray(p_a, dtype=np.float64)
    b = np.asarray(p_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise CalibrationError(
            "rigid fit", f"point sets must both be (N, 3), got {a.shape} and {b.shape}"
        )
    if len(a) < 3:
        raise CalibrationError("rigid fit", f"need at least 3 points, got {len(a)}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-9 * max(S[0], 1e-300):
        raise CalibrationError(
            "rigid fit", "the points are collinear: the rotation is not determined"
        )
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = cb - R @ ca
    rms = float(np.sqrt(np.mean(np.sum((a @ R.T + t - b) ** 2, axis=1))))
    return make_transform(R, t), rms


def ball_on_racket_world(T_world_racket: FloatArray, ball_radius_m: float) -> FloatArray:
    """(N, 4, 4) racket-face poses → (N, 3) centres of a ball resting on the face."""
    T = np.asarray(T_world_racket, dtype=np.float64)
    return T[:, :3, 3] + ball_radius_m * T[:, :3, 2]


def rig_in_left_frame(
    left: PinholeCamera, right: PinholeCamera, T_right_left: FloatArray
) -> StereoRig:
    """The rig with the left camera at the origin (the frame stereo calibration knows)."""
    return StereoRig(
        left.replace(T_world_cam=np.eye(4)),
        right.replace(T_world_cam=invert_transform(T_right_left)),
    )


@dataclass(frozen=True)
class RigPose:
    """``T_world_left`` (4, 4) and the RMS 3D residual of the fit (m)."""

    T_world_left: FloatArray
    rms_m: float
    samples: int


def calibrate_rig_to_world(
    rig_left_frame: StereoRig,
    px_left: FloatArray,
    px_right: FloatArray,
    p_world: FloatArray,
) -> RigPose:
    """The left camera's pose in the robot frame from (N, 2) ball pixel centres per camera
    and the ball's (N, 3) known world positions (on the racket at N robot poses)."""
    tri = Triangulator(rig_left_frame)
    p_rig = []
    for a, b in zip(np.asarray(px_left), np.asarray(px_right), strict=True):
        m = tri.from_pixels(a, b)
        if m is None:
            raise CalibrationError(
                "robot-to-camera", f"the sample at pixels {a}, {b} triangulates behind a camera"
            )
        p_rig.append(m.p_world)
    T, rms = fit_rigid_transform(np.array(p_rig), p_world)
    return RigPose(T, rms, len(p_rig))


def rig_from_parts(
    left: PinholeCamera, right: PinholeCamera, T_right_left: FloatArray, T_world_left: FloatArray
) -> StereoRig:
    """Both cameras placed in the world from the left camera's pose and the stereo pose."""
    return StereoRig(
        left.replace(T_world_cam=T_world_left),
        right.replace(T_world_cam=T_world_left @ invert_transform(T_right_left)),
    )
