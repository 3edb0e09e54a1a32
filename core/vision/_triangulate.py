"""Triangulation of one point seen by two cameras: the rays' midpoint, then Gauss-Newton on
the reprojection error, with the first-order covariance of the result.

Inputs are *undistorted normalised* coordinates (``x = X/Z, y = Y/Z`` in each camera);
errors are weighted by the focal lengths so residuals and the covariance are in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np
import numpy.typing as npt

from ._camera import StereoRig, undistort_point

FloatArray = npt.NDArray[np.float64]


@numba.njit(cache=True)
def _reprojection(p, P, fx, fy, xm, ym, r, J, row):  # pragma: no cover - compiled
    """Residual (pixels) and Jacobian rows of one camera ``P = [R | t]`` (3, 4)."""
    X = P[0, 0] * p[0] + P[0, 1] * p[1] + P[0, 2] * p[2] + P[0, 3]
    Y = P[1, 0] * p[0] + P[1, 1] * p[1] + P[1, 2] * p[2] + P[1, 3]
    Z = P[2, 0] * p[0] + P[2, 1] * p[1] + P[2, 2] * p[2] + P[2, 3]
    x = X / Z
    y = Y / Z
    r[row] = fx * (x - xm)
    r[row + 1] = fy * (y - ym)
    for k in range(3):
        J[row, k] = fx * (P[0, k] - x * P[2, k]) / Z
        J[row + 1, k] = fy * (P[1, k] - y * P[2, k]) / Z
    return Z


@numba.njit(cache=True)
def _inverse3(a, out):  # pragma: no cover - compiled
    """``out`` = inverse of the symmetric (3, 3) ``a`` (adjugate); False if singular."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[1, 2]
    c01 = a[0, 2] * a[1, 2] - a[0, 1] * a[2, 2]
    c02 = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    if det == 0.0 or not np.isfinite(det):
        return False
    out[0, 0], out[0, 1], out[0, 2] = c00 / det, c01 / det, c02 / det
    out[1, 1] = (a[0, 0] * a[2, 2] - a[0, 2] * a[0, 2]) / det
    out[1, 2] = (a[0, 2] * a[0, 1] - a[0, 0] * a[1, 2]) / det
    out[2, 2] = (a[0, 0] * a[1, 1] - a[0, 1] * a[0, 1]) / det
    out[1, 0], out[2, 0], out[2, 1] = out[0, 1], out[0, 2], out[1, 2]
    return True


@numba.njit(cache=True)
def _midpoint(xl, xr, Pl, Pr, p):  # pragma: no cover - compiled
    """The start for refinement: midpoint of the two rays' closest points (``P = [R | t]``,
    centre ``−Rᵀt``, direction ``Rᵀ (x, y, 1)``). False when the rays are parallel."""
    cl = np.empty(3)
    cr = np.empty(3)
    dl = np.empty(3)
    dr = np.empty(3)
    for k in range(3):
        cl[k] = -(Pl[0, k] * Pl[0, 3] + Pl[1, k] * Pl[1, 3] + Pl[2, k] * Pl[2, 3])
        cr[k] = -(Pr[0, k] * Pr[0, 3] + Pr[1, k] * Pr[1, 3] + Pr[2, k] * Pr[2, 3])
        dl[k] = Pl[0, k] * xl[0] + Pl[1, k] * xl[1] + Pl[2, k]
        dr[k] = Pr[0, k] * xr[0] + Pr[1, k] * xr[1] + Pr[2, k]
    # minimise |cl + s dl − (cr + u dr)|²: [dl·dl  −dl·dr; dl·dr  −dr·dr] (s, u) = (w·dl, w·dr)
    w0, w1, w2 = cr[0] - cl[0], cr[1] - cl[1], cr[2] - cl[2]
    a = dl[0] * dl[0] + dl[1] * dl[1] + dl[2] * dl[2]
    b = dl[0] * dr[0] + dl[1] * dr[1] + dl[2] * dr[2]
    c = dr[0] * dr[0] + dr[1] * dr[1] + dr[2] * dr[2]
    d = w0 * dl[0] + w1 * dl[1] + w2 * dl[2]
    e = w0 * dr[0] + w1 * dr[1] + w2 * dr[2]
    den = a * c - b * b
    if den <= 1e-12 * a * c:
        return False
    s = (d * c - b * e) / den
    u = (b * d - a * e) / den
    for k in range(3):
        p[k] = 0.5 * (cl[k] + s * dl[k] + cr[k] + u * dr[k])
    return True


@numba.njit(cache=True)
def _triangulate(xl, xr, Pl, Pr, fl, fr, iterations, p_out, cov_out):  # pragma: no cover
    """Returns the per-camera residual norm (pixels, the larger one), or -1 if the point
    is not in front of both cameras (or the rays are parallel)."""
    p = np.empty(3)
    if not _midpoint(xl, xr, Pl, Pr, p):
        return -1.0
    r = np.empty(4)
    J = np.empty((4, 3))
    JtJ = np.empty((3, 3))
    inv = np.empty((3, 3))
    g = np.empty(3)
    converged = False
    for it in range(iterations + 1):
        zl = _reprojection(p, Pl, fl[0], fl[1], xl[0], xl[1], r, J, 0)
        zr = _reprojection(p, Pr, fr[0], fr[1], xr[0], xr[1], r, J, 2)
        if zl <= 0.0 or zr <= 0.0:
            return -1.0
        for i in range(3):
            g[i] = J[0, i] * r[0] + J[1, i] * r[1] + J[2, i] * r[2] + J[3, i] * r[3]
            for j in range(3):
                JtJ[i, j] = (
                    J[0, i] * J[0, j] + J[1, i] * J[1, j] + J[2, i] * J[2, j] + J[3, i] * J[3, j]
                )
        if not _inverse3(JtJ, inv):
            return -1.0
        if it == iterations or converged:
            break  # the residual, J and the covariance are those at p
        step_norm = 0.0
        for i in range(3):
            step = inv[i, 0] * g[0] + inv[i, 1] * g[1] + inv[i, 2] * g[2]
            p[i] -= step
            step_norm += abs(step)
        converged = step_norm < 1e-12
    # element by element: a slice assignment compiles numba's shape-error formatting (~5 s
    # per fresh process) for a shape that cannot be wrong here
    for i in range(3):
        p_out[i] = p[i]
        for j in range(3):
            cov_out[i, j] = inv[i, j]
    return max(np.sqrt(r[0] ** 2 + r[1] ** 2), np.sqrt(r[2] ** 2 + r[3] ** 2))


@numba.njit(cache=True)
def _triangulate_pixels(
    pl, pr, Kl, dl, Kr, dr, Pl, Pr, fl, fr, iterations, p_out, cov_out
):  # pragma: no cover
    xl = np.empty(2)
    xr = np.empty(2)
    xl[0], xl[1] = undistort_point(
        (pl[0] - Kl[0, 2]) / Kl[0, 0],
        (pl[1] - Kl[1, 2]) / Kl[1, 1],
        dl[0],
        dl[1],
        dl[2],
        dl[3],
        dl[4],
        20,
        1e-12,
    )
    xr[0], xr[1] = undistort_point(
        (pr[0] - Kr[0, 2]) / Kr[0, 0],
        (pr[1] - Kr[1, 2]) / Kr[1, 1],
        dr[0],
        dr[1],
        dr[2],
        dr[3],
        dr[4],
        20,
        1e-12,
    )
    return _triangulate(xl, xr, Pl, Pr, fl, fr, iterations, p_out, cov_out)


@dataclass(frozen=True)
class Triangulation:
    """A triangulated point, world frame.

    ``cov`` (3, 3) m² is the covariance for unit pixel noise (multiply by σ_px²);
    ``residual_px`` the larger of the two cameras' reprojection errors after refinement.
    """

    p_world: FloatArray
    cov_unit: FloatArray
    residual_px: float


class Triangulator:
    """Precomputed projection matrices of a rig; triangulates from normalised coordinates."""

    def __init__(self, rig: StereoRig, iterations: int = 3) -> None:
        self.rig = rig
        self.iterations = iterations
        self._P = [np.ascontiguousarray(c.T_cam_world[:3, :]) for c in rig.cameras]
        self._f = [np.array([c.K[0, 0], c.K[1, 1]]) for c in rig.cameras]

    def from_normalised(self, xy_left: FloatArray, xy_right: FloatArray) -> Triangulation | None:
        """(2,) undistorted normalised coordinates per camera → point, or None when the
        rays meet behind a camera."""
        p = np.empty(3)
        cov = np.empty((3, 3))
        res = _triangulate(
            np.ascontiguousarray(xy_left, dtype=np.float64),
            np.ascontiguousarray(xy_right, dtype=np.float64),
            self._P[0],
            self._P[1],
            self._f[0],
            self._f[1],
            self.iterations,
            p,
            cov,
        )
        if res < 0.0:
            return None
        return Triangulation(p, cov, float(res))

    def from_pixels(self, px_left: FloatArray, px_right: FloatArray) -> Triangulation | None:
        """(2,) distorted pixels per camera → point (undistorts first, one compiled call)."""
        p = np.empty(3)
        cov = np.empty((3, 3))
        left, right = self.rig.cameras
        res = _triangulate_pixels(
            np.asarray(px_left, dtype=np.float64),
            np.asarray(px_right, dtype=np.float64),
            left.K,
            left.dist,
            right.K,
            right.dist,
            self._P[0],
            self._P[1],
            self._f[0],
            self._f[1],
            self.iterations,
            p,
            cov,
        )
        if res < 0.0:
            return None
        return Triangulation(p, cov, float(res))


def triangulate_dlt(rig: StereoRig, px_left: FloatArray, px_right: FloatArray) -> FloatArray:
    """(N, 2) distorted pixels per camera → (N, 3) world points by OpenCV's plain DLT
    (``cv2.triangulatePoints`` on undistorted normalised points) — the reference."""
    xl = rig.left.undistort_normalised(px_left)
    xr = rig.right.undistort_normalised(px_right)
    Pl = rig.left.T_cam_world[:3, :]
    Pr = rig.right.T_cam_world[:3, :]
    X = cv2.triangulatePoints(Pl, Pr, xl.T.copy(), xr.T.copy())
    return (X[:3] / X[3]).T
