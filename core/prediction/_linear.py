"""Linear Kalman filter on the ballistic model (SPEC 2.1, 3): state ``(p, v)``, gravity as a
known input, unmodelled drag and Magnus absorbed by white-acceleration process noise."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from filterpy.kalman import KalmanFilter

from ._common import (
    GATE_AFTER,
    JITTER,
    MAX_CONSECUTIVE_REJECTIONS,
    GuardedUpdate,
    all_finite,
    mahalanobis_sq,
    symmetrize,
    white_accel_q,
)
from ._types import ImpactPrediction, NoPrediction, Prior

FloatArray = npt.NDArray[np.float64]
_H = np.hstack([np.eye(3), np.zeros((3, 3))])


class LinearPredictor(GuardedUpdate):
    """filterpy ``KalmanFilter`` with a closed-form impact and its linearised covariance.

    The prior is the state at the time of the first measurement.
    """

    def __init__(
        self,
        impact_height: float,
        prior: Prior,
        measurement_std_m: float = 0.0015,
        process_std_m_s2: float = 1.0,
        gravity: float = 9.81,
        gate_sigma: float = 6.0,
    ) -> None:
        self.impact_height = float(impact_height)
        self._prior = prior
        self._r = np.eye(3) * measurement_std_m**2
        self._accel_std = float(process_std_m_s2)
        self._g = float(gravity)
        self._gate_sq = float(gate_sigma) ** 2
        self._kf = KalmanFilter(dim_x=6, dim_z=3)
        self._kf.H = _H.copy()
        self.reset(prior)

    def reset(self, prior: Prior | None = None) -> None:
        if prior is not None:
            self._prior = prior
        self._kf.x = self._prior.mean[0:6].astype(np.float64).copy()
        self._kf.P = symmetrize(self._prior.cov[0:6, 0:6].astype(np.float64))
        self._n = 0
        self._last_t: float | None = None
        self._rejected_in_row = 0

    @property
    def state(self) -> tuple[FloatArray, FloatArray] | None:
        if self._n == 0:
            return None
        mean = np.concatenate([self._kf.x, np.zeros(3)])
        cov = np.zeros((9, 9))
        cov[0:6, 0:6] = self._kf.P
        return mean, cov

    @property
    def mean(self) -> FloatArray | None:
        return None if self._n == 0 else np.concatenate([self._kf.x, np.zeros(3)])

    def _step_and_predict(
        self, t: float, z: FloatArray, r: FloatArray
    ) -> ImpactPrediction | NoPrediction:
        if self._last_t is not None:
            self._predict(t - self._last_t)
        self._last_t = t
        kf = self._kf
        s = kf.P[0:3, 0:3] + r
        if self._n >= GATE_AFTER and mahalanobis_sq(z - kf.x[0:3], s) > self._gate_sq:
            self._rejected_in_row += 1
            if self._rejected_in_row < MAX_CONSECUTIVE_REJECTIONS:
                return NoPrediction(self._n, "measurement rejected: outside the gate")
            self._restart_at(z)
        else:
            kf.update(z, R=r)
        self._rejected_in_row = 0
        kf.P = symmetrize(kf.P)
        self._n += 1
        if not all_finite(kf.x, kf.P):
            self.reset()
            return NoPrediction(0, "numerical failure: filter restarted")
        return self._impact(t)

    def _predict(self, dt: float) -> None:
        f = np.eye(6)
        f[0:3, 3:6] = np.eye(3) * dt
        b = np.array([[0.0], [0.0], [-0.5 * dt * dt], [0.0], [0.0], [-dt]])
        self._kf.predict(u=np.array([self._g]), B=b, F=f, Q=white_accel_q(dt, self._accel_std))

    def _restart_at(self, z: FloatArray) -> None:
        """Restart the track from the prior's velocity at measurement ``z``."""
        self._kf.x = self._prior.mean[0:6].astype(np.float64).copy()
        self._kf.P = symmetrize(self._prior.cov[0:6, 0:6].astype(np.float64))
        self._kf.update(z, R=self._r)

    def _impact(self, t: float) -> ImpactPrediction | NoPrediction:
        x = self._kf.x
        g = self._g
        vz = x[5]
        disc = vz * vz + 2.0 * g * (x[2] - self.impact_height)
        if disc <= 0.0:
            return NoPrediction(self._n, "no crossing ahead")
        root = math.sqrt(disc)
        dt = (vz + root) / g
        if dt < 0.0:
            return NoPrediction(self._n, "no crossing ahead")
        pos = np.array([x[0] + x[3] * dt, x[1] + x[4] * dt, self.impact_height])
        vel = np.array([x[3], x[4], vz - g * dt])
        # Jacobian of (x_i, v_i, t_i) with respect to (p, v)
        dt_dz = 1.0 / root
        dt_dvz = (1.0 + vz / root) / g
        j = np.zeros((7, 6))
        j[0, 0] = 1.0
        j[0, 3] = dt
        j[0, 2] = x[3] * dt_dz
        j[0, 5] = x[3] * dt_dvz
        j[1, 1] = 1.0
        j[1, 4] = dt
        j[1, 2] = x[4] * dt_dz
        j[1, 5] = x[4] * dt_dvz
        j[3, 3] = 1.0
        j[4, 4] = 1.0
        j[5, 2] = -g * dt_dz
        j[5, 5] = 1.0 - g * dt_dvz
        j[6, 2] = dt_dz
        j[6, 5] = dt_dvz
        cov = symmetrize(j @ self._kf.P @ j.T) + np.eye(7) * JITTER
        if not all_finite(pos, cov):
            return NoPrediction(self._n, "numerical failure")
        return ImpactPrediction(self._n, t, pos, vel, t + dt, cov)
