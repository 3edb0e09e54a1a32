"""Pinhole cameras with the OpenCV 5-coefficient lens model, and the stereo rig.

Camera frame: OpenCV (x right, y down, z forward). ``T_world_cam`` maps camera points to
the world. Distortion ``(k1, k2, p1, p2, k3)`` acts on normalised coordinates
``x = X/Z, y = Y/Z``:

    r² = x² + y²,  radial = 1 + k1 r² + k2 r⁴ + k3 r⁶
    x_d = x radial + 2 p1 x y + p2 (r² + 2 x²)
    y_d = y radial + p1 (r² + 2 y²) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy

The inverse (undistortion) is a Newton iteration on that map, compiled with numba so one
point costs microseconds and a whole image of rays (for rendering) stays cheap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
import numpy.typing as npt

from ..frames import invert_transform, look_at
from ..settings import CameraRigSettings, CameraSettings

FloatArray = npt.NDArray[np.float64]


@numba.njit(cache=True)
def _distort_many(xy, k1, k2, p1, p2, k3, out):  # pragma: no cover - compiled
    for i in range(xy.shape[0]):
        x, y = xy[i, 0], xy[i, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        out[i, 0] = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        out[i, 1] = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y


@numba.njit(cache=True)
def undistort_point(xd, yd, k1, k2, p1, p2, k3, iterations, tol):  # pragma: no cover
    """Newton on ``D(x) = x_d`` for one normalised point, starting from ``x = x_d``."""
    x, y = xd, yd
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        ex = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        ey = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        # d radial / dx = 2x (k1 + 2 k2 r² + 3 k3 r⁴)
        dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        j00 = radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x
        j01 = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
        j11 = radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x
        det = j00 * j11 - j01 * j01
        if det == 0.0:
            break
        dx = (j11 * ex - j01 * ey) / det
        dy = (-j01 * ex + j00 * ey) / det
        x -= dx
        y -= dy
        if abs(dx) + abs(dy) < tol:
            break
    return x, y


@numba.njit(cache=True)
def _undistort_many(xy_d, k1, k2, p1, p2, k3, iterations, tol, out):  # pragma: no cover
    for i in range(xy_d.shape[0]):
        x, y = undistort_point(xy_d[i, 0], xy_d[i, 1], k1, k2, p1, p2, k3, iterations, tol)
        out[i, 0] = x
        out[i, 1] = y


@numba.njit(cache=True)
def project_point(p, T_cam_world, K, dist):  # pragma: no cover - compiled
    """One world point (3,) → distorted pixel ``(u, v)`` and depth ``z`` (m, camera frame);
    the per-frame fast path (no array allocation)."""
    X = (
        T_cam_world[0, 0] * p[0]
        + T_cam_world[0, 1] * p[1]
        + T_cam_world[0, 2] * p[2]
        + T_cam_world[0, 3]
    )
    Y = (
        T_cam_world[1, 0] * p[0]
        + T_cam_world[1, 1] * p[1]
        + T_cam_world[1, 2] * p[2]
        + T_cam_world[1, 3]
    )
    Z = (
        T_cam_world[2, 0] * p[0]
        + T_cam_world[2, 1] * p[1]
        + T_cam_world[2, 2] * p[2]
        + T_cam_world[2, 3]
    )
    u, v = camera_to_pixel(X, Y, Z, K, dist)
    return u, v, Z


@numba.njit(cache=True)
def camera_to_pixel(X, Y, Z, K, dist):  # pragma: no cover - compiled
    """A camera-frame point → distorted pixel ``(u, v)`` (NaN at or behind the camera), the
    same arithmetic as :meth:`PinholeCamera.project` after its ``to_cam``."""
    if Z <= 1e-9:
        return np.nan, np.nan
    x, y = X / Z, Y / Z
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """One calibrated camera: intrinsics ``K`` (3, 3), ``dist`` (5,), pose ``T_world_cam``."""

    name: str
    K: FloatArray
    dist: FloatArray
    T_world_cam: FloatArray
    width: int
    height: int

    T_cam_world: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # own read-only copies: a camera shared between threads cannot change under them
        for name in ("K", "dist", "T_world_cam"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        # cached so the hot paths never invert the pose per call
        T_cam_world = invert_transform(self.T_world_cam)
        T_cam_world.setflags(write=False)
        object.__setattr__(self, "T_cam_world", T_cam_world)

    @classmethod
    def from_settings(cls, cam: CameraSettings, width: int, height: int) -> PinholeCamera:
        K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
        T = look_at(np.array(cam.position_m), np.array(cam.look_at_m), np.deg2rad(cam.roll_deg))
        return cls(cam.name, K, np.array(cam.distortion, dtype=np.float64), T, width, height)

    @property
    def dist_tuple(self) -> tuple[float, float, float, float, float]:
        d = self.dist
        return float(d[0]), float(d[1]), float(d[2]), float(d[3]), float(d[4])

    def to_cam(self, p_world: FloatArray) -> FloatArray:
        """(N, 3) world points → (N, 3) camera-frame points."""
        p = np.atleast_2d(np.asarray(p_world, dtype=np.float64))
        return p @ self.T_cam_world[:3, :3].T + self.T_cam_world[:3, 3]

    def distort(self, xy: FloatArray) -> FloatArray:
        """(N, 2) normalised undistorted → (N, 2) normalised distorted coordinates."""
        src = np.ascontiguousarray(np.atleast_2d(xy), dtype=np.float64)
        out = np.empty_like(src)
        _distort_many(src, *self.dist_tuple, out)
        return out

    def normalised_to_pixels(self, xy: FloatArray) -> FloatArray:
        """(N, 2) normalised distorted coordinates → (N, 2) pixels."""
        K = self.K
        return np.column_stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]])

    def project(self, p_world: FloatArray) -> FloatArray:
        """(N, 3) world points → (N, 2) distorted pixels (points behind the camera → NaN)."""
        pc = self.to_cam(p_world)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pc[:, :2] / z[:, None]
        xy[z <= 1e-9] = np.nan
        return self.normalised_to_pixels(self.distort(xy))

    def project_one(self, p_world: FloatArray) -> tuple[float, float, float]:
        """One world point (3,) → ``(u, v, depth_m)``; u, v NaN behind the camera."""
        return project_point(
            np.asarray(p_world, dtype=np.float64), self.T_cam_world, self.K, self.dist
        )

    def undistort_normalised(
        self, px: FloatArray, iterations: int = 20, tol: float = 1e-12
    ) -> FloatArray:
        """(N, 2) distorted pixels → (N, 2) undistorted normalised coordinates (Newton)."""
        src = np.ascontiguousarray(np.atleast_2d(px), dtype=np.float64)
        K = self.K
        xy_d = np.empty_like(src)
        xy_d[:, 0] = (src[:, 0] - K[0, 2]) / K[0, 0]
        xy_d[:, 1] = (src[:, 1] - K[1, 2]) / K[1, 1]
        out = np.empty_like(xy_d)
        _undistort_many(xy_d, *self.dist_tuple, iterations, tol, out)
        return out

    def undistort_pixels(self, px: FloatArray) -> FloatArray:
        """(N, 2) distorted pixels → (N, 2) ideal (distortion-free) pixels, same K."""
        xy = self.undistort_normalised(px)
        K = self.K
        return np.column_stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]])

    def rays_world(self, px: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(N, 2) pixels → camera centre (3,) and unit ray directions (N, 3), world frame."""
        xy = self.undistort_normalised(px)
        d_cam = np.column_stack([xy, np.ones(len(xy))])
        d = d_cam @ self.T_world_cam[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return self.T_world_cam[:3, 3].copy(), d

    def in_image(self, px: FloatArray, margin_px: float = 0.0) -> npt.NDArray[np.bool_]:
        """(N, 2) pixels → (N,) inside the image by at least ``margin_px``."""
        p = np.atleast_2d(px)
        with np.errstate(invalid="ignore"):
            return (
                (p[:, 0] >= margin_px)
                & (p[:, 0] <= self.width - 1 - margin_px)
                & (p[:, 1] >= margin_px)
                & (p[:, 1] <= self.height - 1 - margin_px)
            )

    def replace(self, **changes: object) -> PinholeCamera:
        fields = {
            "name": self.name,
            "K": self.K,
            "dist": self.dist,
            "T_world_cam": self.T_world_cam,
            "width": self.width,
            "height": self.height,
        }
        fields.update(changes)
        return PinholeCamera(**fields)  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)
class StereoRig:
    """The two cameras, left first."""

    left: PinholeCamera
    right: PinholeCamera

    @classmethod
    def from_settings(cls, rig: CameraRigSettings) -> StereoRig:
        a, b = rig.cameras
        return cls(
            PinholeCamera.from_settings(a, rig.width, rig.height),
            PinholeCamera.from_settings(b, rig.width, rig.height),
        )

    @property
    def cameras(self) -> tuple[PinholeCamera, PinholeCamera]:
        return (self.left, self.right)

    @property
    def T_right_left(self) -> FloatArray:
        """Maps left-camera points into the right camera frame (OpenCV's stereo ``R, T``)."""
        return self.right.T_cam_world @ self.left.T_world_cam

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T_right_left[:3, 3]))

    def project(self, p_world: FloatArray) -> FloatArray:
        """(N, 3) world points → (2, N, 2) distorted pixels, left then right."""
        return np.stack([self.left.project(p_world), self.right.project(p_world)])
