"""Unscented Kalman filter on the drag + Magnus model (SPEC 2.2, 3): state ``(p, v, ω)``.

filterpy's ``UnscentedKalmanFilter`` does the bookkeeping (weights, predict, unscented
transform); the costly parts are compiled equivalents: all sigma points are propagated in
one numba call instead of one Python ``fx`` call each, the sigma points and the update
(whose measurement is the position rows of the state) are numba kernels, and the square
root of ``P`` is a guarded Cholesky (eigenvalue-clipped fallback) so a ``P`` that lost
definiteness to round-off never raises. The impact comes from the posterior sigma points
carried to the plane in one more kernel.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter, unscented_transform

from .._physics import FlightModel, _propagate_many, propagate
from ._common import (
    GATE_AFTER,
    JITTER,
    MAX_CONSECUTIVE_REJECTIONS,
    GuardedUpdate,
    all_finite,
    symmetrize,
    white_accel_q,
)
from ._kernels import (
    _cholesky_upper,
    _mahalanobis_sq3,
    _merwe_sigmas,
    _position_update,
    _unscented_impact,
    _unscented_transform,
)
from ._types import ImpactPrediction, NoPrediction, Prior

FloatArray = npt.NDArray[np.float64]
SPIN_PROCESS_STD = 0.01  # rad/s per step: keeps the ω block of P from collapsing
_JITTER7 = np.eye(7) * JITTER


def guarded_sqrt(a: FloatArray) -> FloatArray:
    """Upper factor ``U`` with ``a = Uᵀ U`` (filterpy's convention: sigma offsets are rows).

    Cholesky of the symmetrised matrix; if that fails, eigenvalues clipped to a floor.
    """
    u = np.empty_like(a)
    if _cholesky_upper(a, u):
        return u
    w, v = np.linalg.eigh(0.5 * (a + a.T))
    floor = max(float(np.max(np.abs(w))) * 1e-12, JITTER)
    return (v * np.sqrt(np.clip(w, floor, None))).T


class _SigmaPoints(MerweScaledSigmaPoints):
    """Merwe points from one compiled kernel; the guarded square root if P is not PD."""

    def sigma_points(self, x: FloatArray, P: FloatArray) -> FloatArray:  # noqa: N803
        scale = self.alpha**2 * (self.n + self.kappa)  # = λ + n
        out = np.empty((2 * self.n + 1, self.n))
        if _merwe_sigmas(x, P, scale, out):
            return out
        u = self.sqrt(scale * P)  # not positive definite: the guarded route
        return np.concatenate([x[None, :], x + u, x - u])


class _BatchedUKF(UnscentedKalmanFilter):
    """``UnscentedKalmanFilter`` whose process step propagates all sigma points at once."""

    def __init__(self, model: FlightModel, step_s: float, points: _SigmaPoints) -> None:
        self._params = model.params
        self._step = float(step_s)
        self.cached_sigmas: FloatArray | None = None

        def fx(s: FloatArray, dt: float) -> FloatArray:
            return propagate(s, dt, model, h=step_s)

        super().__init__(dim_x=9, dim_z=3, dt=1.0 / 60.0, hx=_position, fx=fx, points=points)

    def compute_process_sigmas(self, dt, fx=None, **fx_args):  # noqa: ANN001 - filterpy's
        sigmas = self.cached_sigmas
        if sigmas is None:
            sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.cached_sigmas = None
        kd, km, g = self._params
        self.sigmas_f = _propagate_many(sigmas, float(dt), self._step, kd, km, g)

    def predict(self, dt=None, UT=None, fx=None, **fx_args):  # noqa: ANN001, N803 - filterpy's
        """filterpy's predict with the unscented transform compiled (no mean/residual
        functions are used: the state is plain ``(p, v, ω)``)."""
        super().predict(dt=dt, UT=_compiled_ut if UT is None else UT, fx=fx, **fx_args)

    def update(self, z, R=None, UT=None, hx=None, **hx_args):  # noqa: ANN001, N803 - filterpy's
        """filterpy's update, its equations compiled for the measurement being the position
        rows of the state (rather than one ``hx`` call per sigma point); P comes back
        symmetric."""
        r = self.R if R is None else R
        self.sigmas_h = self.sigmas_f[:, 0:3]
        self.x, self.P, self.S, self.K, self.y = _position_update(
            self.sigmas_f, self.x, self.P, self.Wm, self.Wc, z, r
        )
        self.z = z.copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()


def _position(s: FloatArray) -> FloatArray:
    return s[0:3]


def _compiled_ut(sigmas, wm, wc, noise_cov=None, mean_fn=None, residual_fn=None):  # noqa: ANN001, ANN202
    """``filterpy.kalman.unscented_transform``'s signature on the compiled kernel."""
    if mean_fn is not None or residual_fn not in (None, np.subtract):  # pragma: no cover
        return unscented_transform(sigmas, wm, wc, noise_cov, mean_fn, residual_fn)
    q = np.zeros((sigmas.shape[1],) * 2) if noise_cov is None else noise_cov
    return _unscented_transform(sigmas, wm, wc, q)


class UkfPredictor(GuardedUpdate):
    """UKF impact predictor; the prior is the state at the time of the first measurement."""

    def __init__(
        self,
        impact_height: float,
        prior: Prior,
        model: FlightModel,
        measurement_std_m: float = 0.0015,
        process_std_m_s2: float = 0.05,
        alpha: float = 0.5,
        step_s: float = 0.02,
        gate_sigma: float = 6.0,
        t_max_s: float = 3.0,
    ) -> None:
        self.impact_height = float(impact_height)
        self.model = model
        self._prior = prior
        self._r = np.eye(3) * measurement_std_m**2
        self._accel_std = float(process_std_m_s2)
        self._step = float(step_s)
        self._gate_sq = float(gate_sigma) ** 2
        self._t_max = float(t_max_s)
        self._q_dt = math.nan
        points = _SigmaPoints(9, alpha=alpha, beta=2.0, kappa=0.0, sqrt_method=guarded_sqrt)
        self._ukf = _BatchedUKF(model, step_s, points)
        self.reset(prior)

    def reset(self, prior: Prior | None = None) -> None:
        if prior is not None:
            self._prior = prior
        self._set_state(self._prior.mean, self._prior.cov)
        self._n = 0
        self._last_t: float | None = None
        self._rejected_in_row = 0

    def _set_state(self, mean: FloatArray, cov: FloatArray) -> None:
        u = self._ukf
        u.x = np.asarray(mean, dtype=np.float64).copy()
        u.P = symmetrize(np.asarray(cov, dtype=np.float64))
        u.cached_sigmas = None
        # sigmas_f must describe (x, P) before an update that follows no predict
        u.sigmas_f = u.points_fn.sigma_points(u.x, u.P)

    @property
    def state(self) -> tuple[FloatArray, FloatArray] | None:
        if self._n == 0:
            return None
        return self._ukf.x.copy(), self._ukf.P.copy()

    def _step_and_predict(
        self, t: float, z: FloatArray, r: FloatArray
    ) -> ImpactPrediction | NoPrediction:
        u = self._ukf
        if self._last_t is not None:
            dt = t - self._last_t
            if dt != self._q_dt:  # the camera rate is fixed: build Q once per interval
                q = np.zeros((9, 9))
                q[0:6, 0:6] = white_accel_q(dt, self._accel_std)
                q[6:9, 6:9] = np.eye(3) * SPIN_PROCESS_STD**2
                u.Q = q
                self._q_dt = dt
            u.predict(dt=dt)
        self._last_t = t
        # the measurement is linear in the state, so its unscented innovation covariance is
        # exactly P_pp + R: gate on that before touching the filter
        if (
            self._n >= GATE_AFTER
            and _mahalanobis_sq3(z - u.x[0:3], u.P[0:3, 0:3] + r) > self._gate_sq
        ):
            self._rejected_in_row += 1
            if self._rejected_in_row < MAX_CONSECUTIVE_REJECTIONS:
                return NoPrediction(self._n, "measurement rejected: outside the gate")
            self._set_state(self._prior.mean, self._prior.cov)
        u.update(z, R=r)
        self._rejected_in_row = 0
        self._n += 1
        if not all_finite(u.x, u.P):
            self.reset()
            return NoPrediction(0, "numerical failure: filter restarted")
        return self._impact(t)

    def _impact(self, t: float) -> ImpactPrediction | NoPrediction:
        u = self._ukf
        sigmas = u.points_fn.sigma_points(u.x, u.P)
        u.cached_sigmas = sigmas  # the next predict starts from the same (x, P)
        kd, km, g = self.model.params
        status, mean, cov = _unscented_impact(
            sigmas, u.Wm, u.Wc, self.impact_height, self._step, self._t_max, kd, km, g
        )
        # status 1: some sigma points never reach the plane; the kernel then reports the
        # centre as the mean and the spread of those that do as the covariance
        if status == 2:
            return NoPrediction(self._n, "no crossing ahead")
        cov = cov + _JITTER7
        if not all_finite(mean, cov):
            return NoPrediction(self._n, "numerical failure")
        return ImpactPrediction(self._n, t, mean[0:3], mean[3:6], t + float(mean[6]), cov)
