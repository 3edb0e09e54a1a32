"""Ball flight with contacts for the simulated world: racket (moving disc) and floor.

The contact itself is :func:`core.control.contact_impulse` (Nakashima-style restitution and
sliding/rolling friction); the world applies it with each hit's own restitution.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

from core.control import SHELL_INERTIA, contact_impulse

# the project's one flight integrator (drag + Magnus RK4), shared with the predictors
from core.physics import _rk4_step

FloatArray = npt.NDArray[np.float64]

NO_CONTACT, RACKET_CONTACT, FLOOR_CONTACT = 0, 1, 2


@numba.njit(cache=True)
def _racket_at(path, m, tau, seg, c, n):  # pragma: no cover - compiled
    """Racket centre ``c`` and unit normal ``n`` at ``tau`` on the path (M, 7) of ``m``
    samples ``t, c (3), n (3)``, linear between samples and held beyond the ends; the search
    starts at segment ``seg`` (times only move forward) and the segment used is returned."""
    while seg < m - 2 and path[seg + 1, 0] < tau:
        seg += 1
    if m == 1:
        w = 0.0
    else:
        span = path[seg + 1, 0] - path[seg, 0]
        w = 0.0 if span <= 0.0 else min(1.0, max(0.0, (tau - path[seg, 0]) / span))
    j = min(seg + 1, m - 1)
    for i in range(3):
        c[i] = path[seg, 1 + i] + w * (path[j, 1 + i] - path[seg, 1 + i])
        n[i] = path[seg, 4 + i] + w * (path[j, 4 + i] - path[seg, 4 + i])
    norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    for i in range(3):
        n[i] /= norm
    return seg


@numba.njit(cache=True)
def _segment_velocity(path, m, seg, u):  # pragma: no cover - compiled
    """The racket centre's velocity (3,) on segment ``seg`` (zero when held)."""
    span = path[seg + 1, 0] - path[seg, 0] if seg < m - 1 else 0.0
    for i in range(3):
        u[i] = (path[seg + 1, 1 + i] - path[seg, 1 + i]) / span if span > 0.0 else 0.0


@numba.njit(cache=True)
def advance_ball(
    s, t, t_end, h, kd, km, g, r, path, racket_radius, contact, event
):  # pragma: no cover - compiled
    """Integrate ``s`` (9,) in place from ``t`` towards ``t_end`` in RK4 steps ≤ ``h``, stopping
    right after the first contact.

    ``path`` (M, 7): the racket face ``t, centre (3), normal (3)`` over the interval, linear
    between samples; no racket when M = 0 or ``racket_radius`` ≤ 0.
    ``contact`` (4,): ``e_racket, μ_racket, e_floor, μ_floor``.
    Returns ``(t_reached, code)`` with code NO_CONTACT, RACKET_CONTACT or FLOOR_CONTACT; at a
    contact ``event`` (9,) gets the ball's position, velocity before and velocity after.
    """
    if t_end <= t:
        return t, 0
    steps = int(math.ceil((t_end - t) / h - 1e-9))
    hh = (t_end - t) / steps
    m = path.shape[0]
    u = np.zeros(3)
    c = np.empty(3)
    n = np.empty(3)
    floor_n = np.array([0.0, 0.0, 1.0])
    still = np.zeros(3)
    prev = s.copy()
    k = SHELL_INERTIA
    has_racket = racket_radius > 0.0 and m > 0
    seg = 0
    for step in range(steps):
        t_prev = t + step * hh
        t_next = t_prev + hh
        for i in range(9):  # element by element, not prev[:] = s: see core.vision._triangulate
            prev[i] = s[i]
        _rk4_step(s, s, hh, kd, km, g)
        if s[2] < r and s[5] < 0.0:
            f = (prev[2] - r) / (prev[2] - s[2])
            f = min(1.0, max(0.0, f))
            for i in range(9):
                s[i] = prev[i]
            _rk4_step(s, s, f * hh, kd, km, g)
            s[2] = r
            for i in range(6):
                event[i] = s[i]
            contact_impulse(s, floor_n, still, contact[2], contact[3], r, k)
            for i in range(3):
                event[6 + i] = s[3 + i]
            _rk4_step(s, s, (1.0 - f) * hh, kd, km, g)
            return t_next, 2
        if has_racket:
            seg = _racket_at(path, m, t_prev, seg, c, n)
            d_prev = (
                (prev[0] - c[0]) * n[0] + (prev[1] - c[1]) * n[1] + (prev[2] - c[2]) * n[2]
            ) - r
            _racket_at(path, m, t_next, seg, c, n)
            d_next = (s[0] - c[0]) * n[0] + (s[1] - c[1]) * n[1] + (s[2] - c[2]) * n[2] - r
            if d_prev >= 0.0 and d_next < 0.0:
                f = d_prev / (d_prev - d_next)
                tc = s.copy()
                for i in range(9):
                    s[i] = prev[i]
                _rk4_step(s, s, f * hh, kd, km, g)
                hit_seg = _racket_at(path, m, t_prev + f * hh, seg, c, n)
                _segment_velocity(path, m, hit_seg, u)
                dx, dy, dz = s[0] - c[0], s[1] - c[1], s[2] - c[2]
                along = dx * n[0] + dy * n[1] + dz * n[2]
                lx, ly, lz = dx - along * n[0], dy - along * n[1], dz - along * n[2]
                for i in range(6):
                    event[i] = s[i]
                if lx * lx + ly * ly + lz * lz <= racket_radius**2 and contact_impulse(
                    s, n, u, contact[0], contact[1], r, k
                ):
                    for i in range(3):
                        event[6 + i] = s[3 + i]
                    _rk4_step(s, s, (1.0 - f) * hh, kd, km, g)
                    return t_next, 1
                for i in range(9):
                    s[i] = tc[i]  # past the rim, or separating: no contact
    return t_end, 0
