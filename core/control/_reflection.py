"""Vertical reflection (SPEC Sec. 7): the racket normal that sends the ball along ``d``."""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

from ._contact import SHELL_INERTIA, apply_contact, contact_impulse

FloatArray = npt.NDArray[np.float64]

E_Z = np.array([0.0, 0.0, 1.0])


def mirror_normal(v_in: FloatArray, d: FloatArray = E_Z) -> FloatArray:
    """``n = (d − v̂) / |d − v̂|``: the normal mirroring the incoming direction onto ``d``
    (elastic contact, still racket). ``v_in`` (3,) m/s, ``d`` (3,) any length."""
    v_hat = np.asarray(v_in, dtype=np.float64) / np.linalg.norm(v_in)
    d_hat = np.asarray(d, dtype=np.float64) / np.linalg.norm(d)
    m = d_hat - v_hat
    return m / np.linalg.norm(m)


def outgoing_velocity(
    v_in: FloatArray,
    n: FloatArray,
    restitution: float,
    racket_velocity: FloatArray,
    spin: FloatArray | None = None,
    friction: float = 0.0,
    radius_m: float = 0.020,
) -> FloatArray:
    """Ball velocity (3,) after a contact with the racket of normal ``n`` moving at
    ``racket_velocity`` (3,), for incoming ``v_in`` (3,) and ``spin`` (3,) rad/s."""
    w = np.zeros(3) if spin is None else np.asarray(spin, dtype=np.float64)
    s = np.concatenate([np.zeros(3), np.asarray(v_in, dtype=np.float64), w])
    out = apply_contact(
        s, n, np.asarray(racket_velocity, dtype=np.float64), restitution, friction, radius_m
    )
    return s[3:6] if out is None else out[3:6]


def reflection_bc(
    v_in: FloatArray,
    d: FloatArray = E_Z,
    restitution: float = 1.0,
    racket_velocity: FloatArray | None = None,
    spin: FloatArray | None = None,
    friction: float = 0.0,
    radius_m: float = 0.020,
    iterations: int = 10,
) -> tuple[float, float]:
    """Racket angles ``(B, C)`` (rad, A = 0) that send a ball arriving at ``v_in`` (3,) off
    along ``d`` (3,).

    Elastic, frictionless and still (the defaults): the exact mirror normal. Otherwise,
    starting there, Gauss–Newton on ``(B, C)`` through the contact model: a racket with
    ``e < 1``, moving up, or gripping a spinning ball needs another tilt than the mirror.
    """
    v = np.asarray(v_in, dtype=np.float64)
    dd = np.asarray(d, dtype=np.float64)
    u = _ZERO3 if racket_velocity is None else np.asarray(racket_velocity, dtype=np.float64)
    w = _ZERO3 if spin is None else np.asarray(spin, dtype=np.float64)
    return _reflection_bc(
        v, dd, float(restitution), u, w, float(friction), float(radius_m), SHELL_INERTIA,
        int(iterations),
    )  # fmt: skip


_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


@numba.njit(cache=True)
def _reflection_bc(v_in, d, e, u, w, mu, r, k, iterations):  # pragma: no cover - compiled
    """:func:`reflection_bc` in one call: the mirror normal's (B, C), refined by Gauss–Newton
    when the racket is not elastic, still and frictionless against a non-spinning ball."""
    vn = math.sqrt(v_in[0] ** 2 + v_in[1] ** 2 + v_in[2] ** 2)
    dn = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    d_hat = d / dn
    m = d_hat - v_in / vn
    m /= math.sqrt(m[0] ** 2 + m[1] ** 2 + m[2] ** 2)
    b, c = math.atan2(m[0], m[2]), -math.asin(max(-1.0, min(1.0, m[1])))
    moving = u[0] != 0.0 or u[1] != 0.0 or u[2] != 0.0
    spinning = mu > 0.0 and (w[0] != 0.0 or w[1] != 0.0 or w[2] != 0.0)
    if e == 1.0 and not moving and not spinning:
        return b, c
    return _gauss_newton_bc(v_in, d_hat, e, u, w, mu, r, k, b, c, iterations)


@numba.njit(cache=True)
def _residual(v_in, d_hat, e, u, w, mu, r, k, b, c, s, out):  # pragma: no cover - compiled
    """``out`` = direction of the ball after the contact with normal (B, C), minus ``d_hat``."""
    s[0], s[1], s[2] = 0.0, 0.0, 0.0
    s[3], s[4], s[5] = v_in[0], v_in[1], v_in[2]
    s[6], s[7], s[8] = w[0], w[1], w[2]
    n = np.array([math.cos(c) * math.sin(b), -math.sin(c), math.cos(b) * math.cos(c)])
    contact_impulse(s, n, u, e, mu, r, k)  # separating already: the ball goes on as it came
    norm = math.sqrt(s[3] * s[3] + s[4] * s[4] + s[5] * s[5])
    for i in range(3):
        out[i] = s[3 + i] / norm - d_hat[i]


@numba.njit(cache=True)
def _gauss_newton_bc(v_in, d_hat, e, u, w, mu, r, k, b, c, iterations):  # pragma: no cover
    """Gauss–Newton on ``(B, C)`` from the mirror normal, forward-difference Jacobian."""
    eps = 1e-6
    s = np.empty(9)
    r0, rb, rc = np.empty(3), np.empty(3), np.empty(3)
    for _ in range(iterations):
        _residual(v_in, d_hat, e, u, w, mu, r, k, b, c, s, r0)
        if r0[0] * r0[0] + r0[1] * r0[1] + r0[2] * r0[2] < 1e-24:
            break
        _residual(v_in, d_hat, e, u, w, mu, r, k, b + eps, c, s, rb)
        _residual(v_in, d_hat, e, u, w, mu, r, k, b, c + eps, s, rc)
        # least squares of the 3x2 system J step = -r0 through its normal equations
        jb, jc = (rb - r0) / eps, (rc - r0) / eps
        a11, a12, a22 = jb @ jb, jb @ jc, jc @ jc
        g1, g2 = -(jb @ r0), -(jc @ r0)
        det = a11 * a22 - a12 * a12
        if abs(det) < 1e-300:
            break
        b += (a22 * g1 - a12 * g2) / det
        c += (a11 * g2 - a12 * g1) / det
    return b, c
