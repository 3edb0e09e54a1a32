"""The simulated arm's motion model, compiled: the racket approaching its goal.

Translation: the fastest approach that can still brake in time (speed ≤ ``v_top``,
acceleration ≤ ``a_max``), never past the goal in one step, the path bent sideways by the
command's ``offset`` (most in mid-way: ``4 s (1 − s)`` of the distance covered). Rotation:
each of A, B, C at ≤ ``w_max``. Integrated in ``substep`` steps; the caller splits the
interval at command onsets, so a goal never changes inside a call.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@numba.njit(cache=True)
def advance_motion(
    pose: FloatArray,
    vel: FloatArray,
    t0: float,
    t1: float,
    goal: FloatArray,
    offset: FloatArray,
    dist0: float,
    v_top: float,
    a_max: float,
    w_max: float,
    substep: float,
    peak: FloatArray,
) -> float:
    """Move ``pose`` (6,) and ``vel`` (3,) in place from ``t0`` to ``t1`` s; returns the time
    reached. ``dist0`` > 0 bends the path (the distance to the goal when it became the goal);
    ``peak`` (2,) = (top speed, when) so far under this goal, updated in place."""
    px, py, pz = pose[0], pose[1], pose[2]
    vx, vy, vz = vel[0], vel[1], vel[2]
    a, b, c = pose[3], pose[4], pose[5]
    tm = t0
    while tm < t1 - 1e-12:
        dt = min(substep, t1 - tm)
        gx, gy, gz = goal[0], goal[1], goal[2]
        if dist0 > 0.0:
            d = math.sqrt((gx - px) ** 2 + (gy - py) ** 2 + (gz - pz) ** 2)
            s = min(1.0, max(0.0, 1.0 - d / dist0))
            bend = 4.0 * s * (1.0 - s)
            gx += offset[0] * bend
            gy += offset[1] * bend
            gz += offset[2] * bend
        ex, ey, ez = gx - px, gy - py, gz - pz
        dist = math.sqrt(ex * ex + ey * ey + ez * ez)
        if dist > 1e-12:
            speed = min(v_top, math.sqrt(2.0 * a_max * dist), dist / dt)
            k = speed / dist
        else:
            k = 0.0
        dvx, dvy, dvz = ex * k - vx, ey * k - vy, ez * k - vz
        n = math.sqrt(dvx * dvx + dvy * dvy + dvz * dvz)
        if n > a_max * dt:
            f = a_max * dt / n
            dvx, dvy, dvz = dvx * f, dvy * f, dvz * f
        vx, vy, vz = vx + dvx, vy + dvy, vz + dvz
        px, py, pz = px + vx * dt, py + vy * dt, pz + vz * dt
        step = w_max * dt
        a += max(-step, min(step, goal[3] - a))
        b += max(-step, min(step, goal[4] - b))
        c += max(-step, min(step, goal[5] - c))
        tm += dt
        v = math.sqrt(vx * vx + vy * vy + vz * vz)
        if v > peak[0]:
            peak[0], peak[1] = v, tm
    pose[0], pose[1], pose[2], pose[3], pose[4], pose[5] = px, py, pz, a, b, c
    vel[0], vel[1], vel[2] = vx, vy, vz
    return tm


@numba.njit(cache=True)
def pose_matrix(pose: FloatArray, vel: FloatArray, behind_s: float, out: FloatArray) -> None:
    """``out`` (4, 4) = the racket pose ``(x, y, z, A, B, C)`` as a transform
    (``R = Rz(A) Ry(B) Rx(C)``), its position taken ``behind_s`` back along ``vel``."""
    ca, sa = math.cos(pose[3]), math.sin(pose[3])
    cb, sb = math.cos(pose[4]), math.sin(pose[4])
    cc, sc = math.cos(pose[5]), math.sin(pose[5])
    out[0, 0], out[0, 1], out[0, 2] = ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc
    out[1, 0], out[1, 1], out[1, 2] = sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc
    out[2, 0], out[2, 1], out[2, 2] = -sb, cb * sc, cb * cc
    out[0, 3] = pose[0] - vel[0] * behind_s
    out[1, 3] = pose[1] - vel[1] * behind_s
    out[2, 3] = pose[2] - vel[2] * behind_s
    out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0
