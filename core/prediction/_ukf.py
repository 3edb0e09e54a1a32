"""Unscented Kalman filter on the drag + Magnus model (SPEC 2.2, 3): state ``(p, v, ω)``.

The filter is owned here, every costly step a compiled kernel: the Merwe sigma points
(with a guarded Cholesky: eigenvalue-clipped fallback, so a ``P`` that lost definiteness to
round-off never raises), all sigma points propagated in one numba call, the unscented
transform, and the update for a measurement that is the position rows of the state. The
equations are filterpy's ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints``
(``app/benchmarks/prediction.py`` runs that reference beside it). The impact comes from the
posterior sigma points carried to the plane in one more kernel.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from ..physics import FlightModel, _propagate_many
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
    _merwe_sigmas,
    _position_update,
    _predict_gate,
    _unscented_impact,
    _unscented_transform,
    _update_impact,
)
from ._types import ImpactPrediction, NoPrediction, Prior

FloatArray = npt.NDArray[np.float64]
SPIN_PROCESS_STD = 0.01  # rad/s per step: keeps the ω block of P from collapsing
N_STATE = 9  # p (3) m, v (3) m/s, ω (3) rad/s, world frame
_JITTER7 = np.eye(7) * JITTER


def guarded_sqrt(a: FloatArray) -> FloatArray:
    """Upper factor ``U`` with ``a = Uᵀ U`` (sigma offsets are its rows).

    Cholesky of the symmetrised matrix; if that fails, eigenvalues clipped to a floor.
    """
    u = np.empty_like(a)
    if _cholesky_upper(a, u):
        return u
    w, v = np.linalg.eigh(0.5 * (a + a.T))
    floor = max(float(np.max(np.abs(w))) * 1e-12, JITTER)
    return (v * np.sqrt(np.clip(w, floor, None))).T


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[FloatArray, FloatArray]:
    """Van der Merwe's scaled weights ``(Wm, Wc)``, each (2n + 1,): mean and covariance."""
    lam = alpha**2 * (n + kappa) - n
    c = 0.5 / (n + lam)
    wm = np.full(2 * n + 1, c)
    wc = np.full(2 * n + 1, c)
    wm[0] = lam / (n + lam)
    wc[0] = lam / (n + lam) + (1.0 - alpha**2 + beta)
    return wm, wc


class UnscentedFilter:
    """The unscented Kalman filter of one flight (n = 9 states, 2n + 1 = 19 sigma points).

    Attributes, all float64:

    * ``x`` (9,): the state mean ``(p m, v m/s, ω rad/s)``, world frame; after ``predict``
      the prior, after ``update`` the posterior.
    * ``P`` (9, 9): its covariance, symmetric.
    * ``Q`` (9, 9): the process noise ``predict`` adds.
    * ``Wm``, ``Wc`` (19,): the Merwe mean and covariance weights (``alpha``, ``beta = 2``,
      ``kappa = 0``).
    * ``sigmas`` (19, 9): the sigma points of ``(x, P)`` (centre, then ``x + `` each row of
      ``U``, then ``x − `` each, with ``Uᵀ U = (λ + n) P``), drawn by ``predict``, else
      when first read; ``update`` takes its predicted measurements from their position
      columns. ``LinAlgError`` when ``P`` is not finite.

    ``x`` and ``P`` change only through ``set_state``, ``predict`` and ``update``, so
    ``sigmas`` always describes them. ``model`` and ``step_s``: the flight model and the RK4
    step of the process.
    """

    def __init__(self, model: FlightModel, step_s: float, alpha: float) -> None:
        n = N_STATE
        self._params = model.params
        self._step = float(step_s)
        self._scale = alpha**2 * n  # λ + n with kappa = 0
        self.Wm, self.Wc = merwe_weights(n, alpha, 2.0, 0.0)
        self.x = np.zeros(n)
        self.P = np.eye(n)
        self.Q = np.zeros((n, n))
        self._sigmas: FloatArray | None = None

    @property
    def sigmas(self) -> FloatArray:
        if self._sigmas is None:
            self._sigmas = self.sigma_points(self.x, self.P)
        return self._sigmas

    def sigma_points(self, x: FloatArray, p: FloatArray) -> FloatArray:
        """(19, 9) Merwe points of ``(x (9,), p (9, 9))``; the guarded root if ``p`` is not
        positive definite."""
        out = np.empty((2 * N_STATE + 1, N_STATE))
        if _merwe_sigmas(x, p, self._scale, out):
            return out
        u = guarded_sqrt(self._scale * p)
        return np.concatenate([x[None, :], x + u, x - u])

    def set_state(self, mean: FloatArray, cov: FloatArray) -> None:
        """Start from ``(mean (9,), cov (9, 9))``."""
        self.x = np.asarray(mean, dtype=np.float64).copy()
        self.P = symmetrize(np.asarray(cov, dtype=np.float64))
        self._sigmas = None

    def predict(self, dt: float) -> None:
        """``dt`` s ahead: every sigma point flown, their unscented mean and covariance plus
        ``Q`` the prior, and the sigma points redrawn from it."""
        kd, km, g = self._params
        flown = _propagate_many(self.sigmas, float(dt), self._step, kd, km, g)
        self.x, self.P = _unscented_transform(flown, self.Wm, self.Wc, self.Q)
        # drawn now (the update needs them): a prior gone non-finite raises LinAlgError here
        self._sigmas = self.sigma_points(self.x, self.P)

    def update(self, z: FloatArray, r: FloatArray) -> None:
        """The measured position ``z`` (3,) m with covariance ``r`` (3, 3) → the posterior."""
        self.x, self.P, _s, _k, _y = _position_update(
            self.sigmas, self.x, self.P, self.Wm, self.Wc, z, r
        )
        self._sigmas = None

    # -- a frame in two compiled calls: the same steps as predict, update and impact ------
    def predict_gate(self, dt: float, z: FloatArray, r: FloatArray) -> float:
        """:meth:`predict` by ``dt`` s, then the squared Mahalanobis distance of the
        measurement ``z`` (3,) with covariance ``r`` (3, 3) from the prior."""
        kd, km, g = self._params
        ok, x, p, sigmas, d2 = _predict_gate(
            self.sigmas, float(dt), self._step, kd, km, g, self.Wm, self.Wc, self.Q,
            self._scale, z, r,
        )  # fmt: skip
        self.x, self.P = x, p
        # no Cholesky factor: the guarded points (LinAlgError when P is not finite)
        self._sigmas = sigmas if ok else self.sigma_points(x, p)
        return float(d2)

    def update_impact(
        self, z: FloatArray, r: FloatArray, z_i: float, t_max: float
    ) -> tuple[bool, int, FloatArray, FloatArray]:
        """:meth:`update` with ``z``, ``r``, then the posterior's sigma points flown to the
        plane ``z = z_i`` (within ``t_max`` s): ``(finite, status, mean (7,), cov (7, 7))``
        with ``status`` as ``_unscented_impact``; ``finite`` False (nothing flown) when the
        posterior is not finite."""
        kd, km, g = self._params
        code, x, p, sigmas, status, mean, cov = _update_impact(
            self.sigmas, self.x, self.P, self.Wm, self.Wc, z, r, self._scale, float(z_i),
            self._step, float(t_max), kd, km, g,
        )  # fmt: skip
        self.x, self.P = x, p
        self._sigmas = sigmas if code == 0 else None
        if code == 1:
            return False, 0, mean, cov
        if code == 2:  # no Cholesky factor: fly the guarded points
            status, mean, cov = _unscented_impact(
                self.sigmas, self.Wm, self.Wc, float(z_i), self._step, float(t_max), kd, km, g
            )
        return True, int(status), mean, cov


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
        self._ukf = UnscentedFilter(model, step_s, alpha)
        self.reset(prior)

    def reset(self, prior: Prior | None = None) -> None:
        if prior is not None:
            self._prior = prior
        self._set_state(self._prior.mean, self._prior.cov)
        self._n = 0
        self._last_t: float | None = None
        self._rejected_in_row = 0

    def _set_state(self, mean: FloatArray, cov: FloatArray) -> None:
        self._ukf.set_state(mean, cov)

    @property
    def state(self) -> tuple[FloatArray, FloatArray] | None:
        if self._n == 0:
            return None
        return self._ukf.x.copy(), self._ukf.P.copy()

    @property
    def mean(self) -> FloatArray | None:
        return None if self._n == 0 else self._ukf.x.copy()

    def _step_and_predict(
        self, t: float, z: FloatArray, r: FloatArray
    ) -> ImpactPrediction | NoPrediction:
        u = self._ukf
        gated = self._n >= GATE_AFTER
        d2 = 0.0  # a first measurement (none before it) is never gated
        if self._last_t is not None:
            dt = t - self._last_t
            if dt != self._q_dt:  # the camera rate is fixed: build Q once per interval
                q = np.zeros((9, 9))
                q[0:6, 0:6] = white_accel_q(dt, self._accel_std)
                q[6:9, 6:9] = np.eye(3) * SPIN_PROCESS_STD**2
                u.Q = q
                self._q_dt = dt
            d2 = u.predict_gate(dt, z, r)
        self._last_t = t
        # the measurement is linear in the state, so its unscented innovation covariance is
        # exactly P_pp + R: gated on that before the filter takes it
        if gated and d2 > self._gate_sq:
            self._rejected_in_row += 1
            if self._rejected_in_row < MAX_CONSECUTIVE_REJECTIONS:
                return NoPrediction(self._n, "measurement rejected: outside the gate")
            self._set_state(self._prior.mean, self._prior.cov)
        finite, status, mean, cov = u.update_impact(z, r, self.impact_height, self._t_max)
        self._rejected_in_row = 0
        self._n += 1
        if not finite:
            self.reset()
            return NoPrediction(0, "numerical failure: filter restarted")
        # status 1: some sigma points never reach the plane; the kernel then reports the
        # centre as the mean and the spread of those that do as the covariance
        if status == 2:
            return NoPrediction(self._n, "no crossing ahead")
        cov = cov + _JITTER7
        if not all_finite(mean, cov):
            return NoPrediction(self._n, "numerical failure")
        return ImpactPrediction(self._n, t, mean[0:3], mean[3:6], t + float(mean[6]), cov)
