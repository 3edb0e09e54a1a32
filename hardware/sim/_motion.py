"""The simulated arm's motion model, compiled: the racket approaching its goal.

Translation: the fastest approach that can still brake in time (speed ≤ ``v_top``,
acceleration ≤ ``a_max``), never past the goal in one step, the path bent sideways by the
command's ``offset`` (most in mid-way: ``4 s (1 − s)`` of the distance covered). Rotation:
each of A, B, C at ≤ ``w_max``. Integrated in ``substep`` steps; the caller splits the
interval at command onsets, so a goal never changes inside a call.

Every step's end is written to a history ring ``(N, 7)``: ``t, face centre (3), face
normal (3)`` — the racket's path, which the simulated world reads for ball contact
(:func:`track_window`) however far behind or ahead of the arm's own clock it runs.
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
    history: FloatArray,
    written: int,
) -> tuple[float, int]:
    """Move ``pose`` (6,) and ``vel`` (3,) in place from ``t0`` to ``t1`` s; returns the time
    reached and the new count of history samples written. ``dist0`` > 0 bends the path (the
    distance to the goal when it became the goal); ``peak`` (2,) = (top speed, when) so far
    under this goal, updated in place."""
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
        _record(history, written, tm, px, py, pz, a, b, c)
        written += 1
    pose[0], pose[1], pose[2], pose[3], pose[4], pose[5] = px, py, pz, a, b, c
    vel[0], vel[1], vel[2] = vx, vy, vz
    return tm, written


@numba.njit(cache=True)
def _record(history, written, t, px, py, pz, a, b, c):  # pragma: no cover - compiled
    """Sample ``written`` of the ring: time, face centre and face normal ``R e_z``."""
    row = history[written % history.shape[0]]
    ca, sa = math.cos(a), math.sin(a)
    cb, sb = math.cos(b), math.sin(b)
    cc, sc = math.cos(c), math.sin(c)
    row[0], row[1], row[2], row[3] = t, px, py, pz
    row[4], row[5], row[6] = ca * sb * cc + sa * sc, sa * sb * cc - ca * sc, cb * cc


@numba.njit(cache=True)
def record_pose(history: FloatArray, written: int, t: float, pose: FloatArray) -> int:
    """Write the pose (6,) at ``t`` as the next history sample; returns the new count."""
    _record(history, written, t, pose[0], pose[1], pose[2], pose[3], pose[4], pose[5])
    return written + 1


@numba.njit(cache=True)
def track_window(history: FloatArray, written: int, t0: float, t1: float) -> FloatArray:
    """The history samples (M, 7) in time order from the last at or before ``t0`` (the
    oldest kept if none) to the first at or after ``t1`` (the newest if none)."""
    n = history.shape[0]
    lo = max(0, written - n)
    hi = written - 1
    if written == 0:
        return np.empty((0, 7))
    # the last sample with t <= t0: binary search over the logical indices lo..hi
    start = lo
    if history[lo % n, 0] <= t0:
        a, b = lo, hi
        while a < b:
            mid = (a + b + 1) // 2
            if history[mid % n, 0] <= t0:
                a = mid
            else:
                b = mid - 1
        start = a
    end = start
    while end < hi and history[end % n, 0] < t1:
        end += 1
    out = np.empty((end - start + 1, 7))
    for k in range(end - start + 1):
        row = (start + k) % n
        for j in range(7):  # not out[k] = history[row]: see core.vision._triangulate
            out[k, j] = history[row, j]
    return out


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
