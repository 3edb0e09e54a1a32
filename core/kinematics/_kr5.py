"""KUKA KR 5 sixx R850: forward and closed-form inverse kinematics (SPEC Sec. 4.4).

Joint angles ``q`` (6,) are the mathematical DH joint variables in radians (KUKA's
negative turning sense of A1, A4, A6 is undone in the RSI codec, not here). Lengths in metres.
Modified DH (Craig): ``T_{i-1,i} = Rx(α_{i-1}) · Tx(a_{i-1}) · Rz(θ_i + offset_i) · Tz(d_i)``.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# α(i-1) rad, a(i-1) m, d(i) m, θ offset rad
DH_ALPHA = np.radians([0.0, -90.0, 0.0, -90.0, 90.0, -90.0])
DH_A = np.array([0.0, 0.075, 0.365, 0.090, 0.0, 0.0])
DH_D = np.array([0.335, 0.0, 0.0, 0.405, 0.0, 0.080])
DH_OFFSET = np.radians([0.0, 0.0, -90.0, 0.0, 0.0, 180.0])

JOINT_LOWER = np.radians([-170.0, -190.0, -120.0, -185.0, -120.0, -350.0])
JOINT_UPPER = np.radians([170.0, 45.0, 156.0, 185.0, 120.0, 350.0])

_SHOULDER_U = DH_A[1]  # joint 2 axis: radial offset from the A1 axis
_SHOULDER_Z = DH_D[0]  # ... and height above the base
_UPPER_ARM = DH_A[2]
# elbow-to-wrist: 90 mm offset perpendicular to the 405 mm forearm
_FOREARM = math.hypot(DH_A[3], DH_D[3])
_FOREARM_ANGLE = math.atan2(DH_D[3], DH_A[3])
_WRIST_TO_FLANGE = DH_D[5]
_EPS = 1e-9


def _link(alpha: float, a: float, theta: float, d: float) -> FloatArray:
    ca, sa = math.cos(alpha), math.sin(alpha)
    ct, st = math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def joint_frames(q: FloatArray) -> FloatArray:
    """(7, 4, 4): the base (identity) and ``T_base_i`` of joint frames 1..6 (6 = flange)."""
    q = np.asarray(q, dtype=np.float64)
    out = np.empty((7, 4, 4))
    out[0] = np.eye(4)
    for i in range(6):
        out[i + 1] = out[i] @ _link(DH_ALPHA[i], DH_A[i], q[i] + DH_OFFSET[i], DH_D[i])
    return out


def forward(q: FloatArray) -> FloatArray:
    """Joint angles (6,) rad → ``T_base_flange`` (4, 4), metres."""
    return joint_frames(q)[6]


def within_limits(q: FloatArray, margin_rad: float = 0.0) -> bool:
    """True when every joint is inside its axis range shrunk by ``margin_rad`` on each side."""
    q = np.asarray(q, dtype=np.float64)
    return bool(np.all(q >= JOINT_LOWER + margin_rad) and np.all(q <= JOINT_UPPER - margin_rad))


_TWO_PI = 2.0 * math.pi
# wrist-centre and arm constants as plain floats for the kernels
_SU, _SZ, _UA, _FA = float(_SHOULDER_U), float(_SHOULDER_Z), float(_UPPER_ARM), _FOREARM
_OFF3, _OFF6 = float(DH_OFFSET[2]), float(DH_OFFSET[5])


@numba.njit(cache=True)
def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


@numba.njit(cache=True)
def _inverse_kernel(T: FloatArray, q4_hint: float, out: FloatArray) -> int:
    """All joint solutions of ``T_base_flange`` into ``out`` (8, 6); returns how many.

    Arm: the wrist centre fixes q1 (front/back) and q2, q3 (elbow up/down). Wrist: with
    ``R_3_6`` the rotation left for axes 4-6, ``Rx(-90) Rz(θ4) Rx(90) Rz(θ5) Rx(-90) Rz(θ6)``
    = ``Ry(θ4) Rz(θ5) Ry(θ6) Rx(-90)``, so ``N = R_3_6 Rx(90)`` holds Y-Z-Y Euler angles:
    two solutions, or one at the q5 = 0 singularity where only θ4 ± θ6 is defined and θ4
    stays at ``q4_hint``.
    """
    px = T[0, 3] - _WRIST_TO_FLANGE * T[0, 2]
    py = T[1, 3] - _WRIST_TO_FLANGE * T[1, 2]
    pz = T[2, 3] - _WRIST_TO_FLANGE * T[2, 2]
    base = math.atan2(py, px) if math.hypot(px, py) > _EPS else 0.0
    k = 0
    for branch in range(2):
        q1 = base if branch == 0 else _wrap(base + math.pi)
        c1, s1 = math.cos(q1), math.sin(q1)
        u, w = c1 * px + s1 * py - _SU, pz - _SZ
        cos_psi = (u * u + w * w - _UA * _UA - _FA * _FA) / (2.0 * _UA * _FA)
        if cos_psi > 1.0 + 1e-9 or cos_psi < -1.0 - 1e-9:
            continue
        psi0 = math.acos(max(-1.0, min(1.0, cos_psi)))
        for elbow in range(2):
            psi = psi0 if elbow == 0 else -psi0
            q2 = _wrap(
                -math.atan2(w, u) - math.atan2(_FA * math.sin(psi), _UA + _FA * math.cos(psi))
            )
            q3 = _wrap(psi + math.pi / 2.0 - _FOREARM_ANGLE)
            # R_base_3 = Rz(q1) Rx(-90) Rz(q2 + q3 + offset3); R_3_6 = R_base_3^T R
            c23, s23 = math.cos(q2 + q3 + _OFF3), math.sin(q2 + q3 + _OFF3)
            # rows of R_base_3^T: columns of R_base_3
            a0 = (c1 * c23, s1 * c23, -s23)
            a1 = (-c1 * s23, -s1 * s23, -c23)
            a2 = (-s1, c1, 0.0)
            # N = R_3_6 Rx(90): N[:, 0] = R_3_6[:, 0], N[:, 1] = R_3_6[:, 2], N[:, 2] = -R_3_6[:, 1]
            n00 = a0[0] * T[0, 0] + a0[1] * T[1, 0] + a0[2] * T[2, 0]
            n01 = a0[0] * T[0, 2] + a0[1] * T[1, 2] + a0[2] * T[2, 2]
            n02 = -(a0[0] * T[0, 1] + a0[1] * T[1, 1] + a0[2] * T[2, 1])
            n10 = a1[0] * T[0, 0] + a1[1] * T[1, 0] + a1[2] * T[2, 0]
            n11 = a1[0] * T[0, 2] + a1[1] * T[1, 2] + a1[2] * T[2, 2]
            n12 = -(a1[0] * T[0, 1] + a1[1] * T[1, 1] + a1[2] * T[2, 1])
            n21 = a2[0] * T[0, 2] + a2[1] * T[1, 2] + a2[2] * T[2, 2]
            s5, c5 = math.hypot(n10, n12), n11
            if s5 < 1e-9:
                total = math.atan2(n02, n00) if c5 > 0 else -math.atan2(n02, n00)
                q5 = 0.0 if c5 > 0 else math.pi
                th6 = total - q4_hint if c5 > 0 else q4_hint - total
                row = out[k]
                row[0], row[1], row[2] = _wrap(q1), q2, q3
                row[3], row[4], row[5] = _wrap(q4_hint), _wrap(q5), _wrap(th6 - _OFF6)
                k += 1
            else:
                for sign in (1.0, -1.0):
                    row = out[k]
                    row[0], row[1], row[2] = _wrap(q1), q2, q3
                    row[3] = _wrap(math.atan2(sign * n21, -sign * n01))
                    row[4] = _wrap(math.atan2(sign * s5, c5))
                    row[5] = _wrap(math.atan2(sign * n12, sign * n10) - _OFF6)
                    k += 1
            if psi0 < _EPS:
                break
    return k


@numba.njit(cache=True)
def _nearest_kernel(
    sols: FloatArray, k: int, q_ref: FloatArray, lo: FloatArray, hi: FloatArray, out: FloatArray
) -> bool:
    """The limit-respecting solution nearest ``q_ref`` into ``out``: per joint the nearest
    2π-equivalent inside its range (A4/A6 have > 360°), then the solution with the least
    sum of squares; False when every solution violates a limit. Ties go to the first."""
    best_cost = np.inf
    trial = np.empty(6)
    for i in range(k):
        cost = 0.0
        for j in range(6):
            best_d, best_v = np.inf, 0.0
            for turn in range(-2, 3):
                v = sols[i, j] + _TWO_PI * turn
                if lo[j] <= v <= hi[j]:
                    d = abs(v - q_ref[j])
                    if d < best_d:
                        best_d, best_v = d, v
            if best_d == np.inf:
                cost = np.inf
                break
            cost += best_d * best_d
            trial[j] = best_v
        if cost < best_cost:
            best_cost = cost
            for j in range(6):  # not out[:] = trial: see core.vision._triangulate
                out[j] = trial[j]
    return best_cost < np.inf


def inverse(T_base_flange: FloatArray, q4_hint: float = 0.0) -> FloatArray:
    """All joint solutions (K, 6) rad, K ≤ 8, each angle in (−π, π], limits not applied.

    ``q4_hint`` fixes A4 at the wrist singularity (q5 = 0), where only A4 + A6 is defined.
    """
    out = np.empty((8, 6))
    k = _inverse_kernel(np.array(T_base_flange, dtype=np.float64), q4_hint, out)
    return out[:k].copy()


def nearest_inverse(
    T_base_flange: FloatArray, q_ref: FloatArray, margin_rad: float = 0.0
) -> FloatArray | None:
    """The limit-respecting solution (6,) nearest ``q_ref`` (A4/A6 may use their > 360° range),
    or None when the pose is out of reach or every solution violates a limit."""
    # copies (6 and 16 numbers): a read-only argument (a frozen state's) would otherwise
    # compile the kernels once more, mid-run, for numba's read-only array type
    q_ref = np.array(q_ref, dtype=np.float64)
    sols = np.empty((8, 6))
    k = _inverse_kernel(np.array(T_base_flange, dtype=np.float64), float(q_ref[3]), sols)
    out = np.empty(6)
    lo, hi = _limits(float(margin_rad))
    if not _nearest_kernel(sols, k, q_ref, lo, hi, out):
        return None
    return out


@functools.lru_cache(maxsize=16)
def _limits(margin_rad: float) -> tuple[FloatArray, FloatArray]:
    """The axis ranges shrunk by ``margin_rad`` on each side (read-only)."""
    lo, hi = JOINT_LOWER + margin_rad, JOINT_UPPER - margin_rad
    lo.setflags(write=False)
    hi.setflags(write=False)
    return lo, hi


# The racket mount: the face centre sits ``tool_offset_m`` out along the flange axis on a
# handle bent by 45°, so the face normal makes 135° with the flange axis (in the flange x-z
# plane) and racket x lies in the handle's plane, pointing away from the wrist. Face up, the
# flange points forward (+x) and 45° down onto the face, the wrist above and behind it.
# With the SPEC's DH table and axis limits a flat mount (normal = flange axis; A5 would need
# ~160°) reaches almost none of the low, close work zone face up, and a straight handle (90°)
# folds A3 to within 3° of its limit at home; 135° reaches home with A3 22° short of it and most of
# the zone (measured in tests/test_kinematics.py).
_MOUNT = math.radians(135.0)
R_FLANGE_RACKET = np.array(
    [
        [-math.cos(_MOUNT), 0.0, math.sin(_MOUNT)],
        [0.0, -1.0, 0.0],
        [math.sin(_MOUNT), 0.0, math.cos(_MOUNT)],
    ]
)


def tool_transform(tool_offset_m: float) -> FloatArray:
    """``T_flange_racket`` (4, 4) of the default racket mount."""
    T = np.eye(4)
    T[:3, :3] = R_FLANGE_RACKET
    T[2, 3] = tool_offset_m
    return T


def racket_pose(q: FloatArray, tool_offset_m: float) -> FloatArray:
    """``T_base_racket`` (4, 4): origin at the face centre, z along the face normal."""
    return forward(q) @ tool_transform(tool_offset_m)


def racket_to_flange(T_base_racket: FloatArray, tool_offset_m: float) -> FloatArray:
    """``T_base_flange`` that puts the racket face at ``T_base_racket``."""
    return np.asarray(T_base_racket, dtype=np.float64) @ _racket_flange(float(tool_offset_m))


@functools.lru_cache(maxsize=8)
def _racket_flange(tool_offset_m: float) -> FloatArray:
    """``T_racket_flange`` (4, 4), the inverse of :func:`tool_transform` (read-only)."""
    T_flange_racket = tool_transform(tool_offset_m)
    R, t = T_flange_racket[:3, :3], T_flange_racket[:3, 3]
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ t
    T.setflags(write=False)
    return T


@numba.njit(cache=True)
def _racket_joints_kernel(pose, T_racket_flange, q_ref, lo, hi, out):  # pragma: no cover
    """Joints nearest ``q_ref`` putting the racket at ``pose`` (x, y, z, A, B, C) into ``out``:
    ``T_base_racket`` (``R = Rz(A) Ry(B) Rx(C)``) · ``T_racket_flange``, then the inverse."""
    ca, sa = math.cos(pose[3]), math.sin(pose[3])
    cb, sb = math.cos(pose[4]), math.sin(pose[4])
    cc, sc = math.cos(pose[5]), math.sin(pose[5])
    T = np.empty((4, 4))
    T[0, 0], T[0, 1], T[0, 2] = ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc
    T[1, 0], T[1, 1], T[1, 2] = sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc
    T[2, 0], T[2, 1], T[2, 2] = -sb, cb * sc, cb * cc
    T[0, 3], T[1, 3], T[2, 3] = pose[0], pose[1], pose[2]
    T[3, 0], T[3, 1], T[3, 2], T[3, 3] = 0.0, 0.0, 0.0, 1.0
    F = np.empty((4, 4))  # T @ T_racket_flange, spelled out (numba's @ goes through BLAS)
    for i in range(4):
        for j in range(4):
            F[i, j] = (
                T[i, 0] * T_racket_flange[0, j]
                + T[i, 1] * T_racket_flange[1, j]
                + T[i, 2] * T_racket_flange[2, j]
                + T[i, 3] * T_racket_flange[3, j]
            )
    sols = np.empty((8, 6))
    k = _inverse_kernel(F, q_ref[3], sols)
    return _nearest_kernel(sols, k, q_ref, lo, hi, out)


def racket_joints(
    pose: FloatArray, tool_offset_m: float, q_ref: FloatArray, margin_rad: float = 0.0
) -> FloatArray | None:
    """Joints (6,) nearest ``q_ref`` that put the racket face at ``pose`` = (x, y, z, A, B, C)
    (m, rad, KUKA angles), within the axis ranges shrunk by ``margin_rad``; None when out of
    reach. The same as ``nearest_inverse(racket_to_flange(T(pose)), q_ref)``, in one call."""
    out = np.empty(6)
    lo, hi = _limits(float(margin_rad))
    ok = _racket_joints_kernel(
        np.array(pose, dtype=np.float64),  # writable copies: one compiled signature
        _racket_flange(float(tool_offset_m)),
        np.array(q_ref, dtype=np.float64),
        lo,
        hi,
        out,
    )
    return out if ok else None


# Near the racket's home pose (0.5, 0, 0.45) m face up: the reference for choosing among solutions.
HOME_JOINTS = np.radians([0.0, -106.0, 134.0, 0.0, 17.0, -180.0])


def is_reachable(
    T_base_racket: FloatArray,
    tool_offset_m: float,
    q_ref: FloatArray | None = None,
    margin_rad: float = 0.0,
) -> bool:
    """True when some limit-respecting joint solution puts the racket at ``T_base_racket``."""
    ref = HOME_JOINTS if q_ref is None else q_ref
    return (
        nearest_inverse(racket_to_flange(T_base_racket, tool_offset_m), ref, margin_rad) is not None
    )
