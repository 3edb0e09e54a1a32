"""Frames and angle conventions (SPEC Sec. 1).

KUKA ``A, B, C``: ``R = Rz(A) · Ry(B) · Rx(C)`` (intrinsic Z-Y'-X''), radians here.
Quaternions: ``wxyz`` (viser) and ``xyzw`` (Foxglove) — converted only at those boundaries.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def rot_x(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def abc_to_matrix(a: float, b: float, c: float) -> FloatArray:
    """KUKA A, B, C (rad) → rotation matrix ``Rz(A) Ry(B) Rx(C)``."""
    return rot_z(a) @ rot_y(b) @ rot_x(c)


def matrix_to_abc(R: FloatArray) -> tuple[float, float, float]:
    """Rotation matrix → KUKA A, B, C (rad), B in [-π/2, π/2]; A = 0 at gimbal lock."""
    sb = -R[2, 0]
    sb = max(-1.0, min(1.0, sb))
    b = math.asin(sb)
    if abs(sb) > 1.0 - 1e-12:
        a = 0.0
        c = math.atan2(sb * R[0, 1], R[1, 1]) if sb > 0 else math.atan2(-R[0, 1], R[1, 1])
        return a, b, c
    a = math.atan2(R[1, 0], R[0, 0])
    c = math.atan2(R[2, 1], R[2, 2])
    return a, b, c


def normal_to_bc(n: FloatArray) -> tuple[float, float]:
    """Face normal (3,) → (B, C) with A = 0: ``B = atan2(n_x, n_z)``, ``C = −asin(n_y)``.

    The exact form (SPEC Sec. 1 fix); ``n`` is normalised first.
    """
    n = np.asarray(n, dtype=np.float64)
    n = n / np.linalg.norm(n)
    return math.atan2(n[0], n[2]), -math.asin(max(-1.0, min(1.0, n[1])))


def bc_to_normal(b: float, c: float) -> FloatArray:
    """(B, C) with A = 0 → face normal ``R e_z = (cos C sin B, −sin C, cos B cos C)``."""
    return np.array([math.cos(c) * math.sin(b), -math.sin(c), math.cos(b) * math.cos(c)])


def matrix_to_quat_wxyz(R: FloatArray) -> FloatArray:
    """Rotation matrix → unit quaternion ``(w, x, y, z)`` with ``w ≥ 0``."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = np.array(
            [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q = np.array(
            [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q = np.array(
            [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        )
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q = np.array(
            [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        )
    q /= np.linalg.norm(q)
    return -q if q[0] < 0.0 else q


def quat_wxyz_to_matrix(q: FloatArray) -> FloatArray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def wxyz_to_xyzw(q: FloatArray) -> FloatArray:
    return np.array([q[1], q[2], q[3], q[0]], dtype=np.float64)


def xyzw_to_wxyz(q: FloatArray) -> FloatArray:
    return np.array([q[3], q[0], q[1], q[2]], dtype=np.float64)


def make_transform(R: FloatArray, t: FloatArray) -> FloatArray:
    """4×4 homogeneous transform ``T_b_a`` from ``R_b_a`` and ``t_b_a``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_transform(T: FloatArray) -> FloatArray:
    R = T[:3, :3]
    return make_transform(R.T, -R.T @ T[:3, 3])


def look_at(position: FloatArray, target: FloatArray, roll: float = 0.0) -> FloatArray:
    """``T_world_cam`` of an OpenCV camera (x right, y down, z forward) at ``position``
    looking at ``target``, with image "up" as close to world +z as possible, then rolled."""
    p = np.asarray(position, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - p
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    if abs(float(z @ up)) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z]) @ rot_z(roll)
    return make_transform(R, p)
