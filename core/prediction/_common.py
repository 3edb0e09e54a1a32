"""Checks shared by both predictors: what makes a measurement unusable, and the gate."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from ._types import ImpactPrediction, NoPrediction, Prior

FloatArray = npt.NDArray[np.float64]

# After this many gated measurements in a row the track is restarted from the prior at
# the newest measurement: the filter, not the ball, is the one that went astray.
MAX_CONSECUTIVE_REJECTIONS = 3
# The first measurements are never gated: a learned prior is a single Gaussian over many
# throwers' styles, so it can judge a new throw's first points wrongly; after this many
# accepted measurements the filter's own estimate is the judge.
GATE_AFTER = 3
# Covariance floor added where a matrix must stay positive definite (m², (m/s)², ...).
JITTER = 1e-12


def measurement_problem(
    t: float, p_world: FloatArray, cov: FloatArray | None, last_t: float | None
) -> str | None:
    """Why the measurement ``(t, p_world (3,), cov (3, 3) | None)`` cannot be used, or None."""
    try:
        tf = float(t)
    except (TypeError, ValueError):
        return "measurement rejected: time is not a number"
    if not math.isfinite(tf):
        return "measurement rejected: time is not finite"
    p = _as_float_array(p_world)
    if p is None or p.shape != (3,):
        return "measurement rejected: position must be 3 numbers"
    if not _finite(p):
        return "measurement rejected: position is not finite"
    if cov is not None:
        c = _as_float_array(cov)
        if c is None or c.shape != (3, 3) or not _finite(c):
            return "measurement rejected: covariance must be a finite 3×3 matrix"
        if not _positive_definite3(c):
            return "measurement rejected: covariance is not positive definite"
    if last_t is not None and tf <= last_t:
        return "measurement rejected: time is not after the previous measurement"
    return None


def _as_float_array(x: object) -> FloatArray | None:
    """``x`` as a float64 array (itself when it is one already), or None if not numeric."""
    if isinstance(x, np.ndarray) and x.dtype == np.float64:
        return x
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return None


def _finite(a: FloatArray) -> bool:
    """Every entry of a small float array finite (plain floats: numpy's two calls cost more
    than the nine comparisons)."""
    return all(map(math.isfinite, a.reshape(-1).tolist()))


def _positive_definite3(c: FloatArray) -> bool:
    """Sylvester's criterion on the symmetric part of a finite (3, 3) matrix: every leading
    principal minor positive (the same as its smallest eigenvalue being positive)."""
    a, b, cc = float(c[0, 0]), 0.5 * float(c[0, 1] + c[1, 0]), 0.5 * float(c[0, 2] + c[2, 0])
    d, e, f = float(c[1, 1]), 0.5 * float(c[1, 2] + c[2, 1]), float(c[2, 2])
    if a <= 0.0:
        return False
    m2 = a * d - b * b
    if m2 <= 0.0:
        return False
    return a * (d * f - e * e) - b * (b * f - e * cc) + cc * (b * e - d * cc) > 0.0


def mahalanobis_sq(y: FloatArray, s: FloatArray) -> float:
    """``yᵀ S⁻¹ y`` for an innovation (3,) and its covariance (3, 3); inf if S is singular."""
    try:
        return float(y @ np.linalg.solve(s, y))
    except np.linalg.LinAlgError:
        return math.inf


def symmetrize(a: FloatArray) -> FloatArray:
    return 0.5 * (a + a.T)


_I3 = np.eye(3)


def white_accel_q(dt: float, accel_std: float) -> FloatArray:
    """(6, 6) process noise of ``(p, v)`` for piecewise-constant white acceleration."""
    a = 0.5 * dt * dt
    var = accel_std * accel_std
    q = np.empty((6, 6))
    q[0:3, 0:3] = _I3 * (a * a * var)
    q[0:3, 3:6] = _I3 * (a * dt * var)
    q[3:6, 0:3] = q[0:3, 3:6]
    q[3:6, 3:6] = _I3 * (dt * dt * var)
    return q


def all_finite(a: FloatArray, b: FloatArray) -> bool:
    """True when every entry of both is finite (a sum of finite numbers can overflow only
    far beyond any physical state, so a non-finite sum means a non-finite entry)."""
    return math.isfinite(float(a.sum()) + float(b.sum()))


class GuardedUpdate:
    """The boundary both predictors share: validate the measurement, then step the filter;
    a numerical failure (only reachable through absurd input, e.g. km-sized jumps before the
    gate is active) restarts the filter instead of raising."""

    _n: int
    _last_t: float | None
    _r: FloatArray

    def reset(self, prior: Prior | None = None) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _step_and_predict(
        self, t: float, z: FloatArray, r: FloatArray
    ) -> ImpactPrediction | NoPrediction:  # pragma: no cover - overridden
        raise NotImplementedError

    def update(
        self, t: float, p_world: FloatArray, cov: FloatArray | None = None
    ) -> ImpactPrediction | NoPrediction:
        problem = measurement_problem(t, p_world, cov, self._last_t)
        if problem is not None:
            return NoPrediction(self._n, problem)
        z = np.asarray(p_world, dtype=np.float64)
        r = self._r if cov is None else symmetrize(np.asarray(cov, dtype=np.float64))
        try:
            return self._step_and_predict(float(t), z, r)
        except np.linalg.LinAlgError:
            self.reset()
            return NoPrediction(0, "numerical failure: filter restarted")
