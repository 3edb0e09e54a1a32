"""Predictor speed per measurement (update + impact with covariance) against a reference
UKF written the obvious way: filterpy's ``UnscentedKalmanFilter`` as shipped, a numpy RK4
``fx`` called per sigma point, and ``solve_ivp`` with an event per sigma point for the
impact — on the same measurements; and the largest difference of their predictions."""

from __future__ import annotations

import time

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from tqdm import tqdm

from core.physics import FlightModel, derivative, reference_impact
from core.prediction import (
    ImpactPrediction,
    MeasuredThrow,
    Prior,
    default_prior,
    make_predictor,
    measure_throw,
)
from core.prediction._common import white_accel_q
from core.prediction._ukf import SPIN_PROCESS_STD
from core.settings import Settings
from core.throws import sample_throw

IMPACT_RTOL = 1e-10


class ReferenceUkf:
    """The straightforward UKF: same model, prior, noises and sigma points as ours."""

    def __init__(self, settings: Settings, prior: Prior) -> None:
        self.model = FlightModel.from_settings(settings.ball, settings.air)
        self.z_i = settings.controller.impact_height_m
        p = settings.predictor
        self.h = p.step_s
        self.accel_std = p.ukf_process_std
        points = MerweScaledSigmaPoints(9, alpha=p.ukf_alpha, beta=2.0, kappa=0.0)
        self.ukf = UnscentedKalmanFilter(
            9, 3, 1.0 / 60.0, hx=lambda s: s[0:3], fx=self._fx, points=points
        )
        self.ukf.x = prior.mean.copy()
        self.ukf.P = prior.cov.copy()
        self.ukf.R = np.eye(3) * p.measurement_std_m**2
        self.ukf.sigmas_f = points.sigma_points(self.ukf.x, self.ukf.P)
        self.last_t: float | None = None

    def _fx(self, s: np.ndarray, dt: float) -> np.ndarray:
        steps = max(1, int(np.ceil(dt / self.h - 1e-12)))
        hh = dt / steps
        for _ in range(steps):
            k1 = derivative(s, self.model)
            k2 = derivative(s + 0.5 * hh * k1, self.model)
            k3 = derivative(s + 0.5 * hh * k2, self.model)
            k4 = derivative(s + hh * k3, self.model)
            s = s + hh / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return s

    def update(self, t: float, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        u = self.ukf
        if self.last_t is not None:
            dt = t - self.last_t
            q = np.zeros((9, 9))
            q[0:6, 0:6] = white_accel_q(dt, self.accel_std)
            q[6:9, 6:9] = np.eye(3) * SPIN_PROCESS_STD**2
            u.Q = q
            u.predict(dt=dt)
        self.last_t = t
        u.update(z)
        u.P = 0.5 * (u.P + u.P.T)
        sigmas = u.points_fn.sigma_points(u.x, u.P)
        ys = []
        for s in sigmas:
            hit = reference_impact(s, self.z_i, self.model, rtol=IMPACT_RTOL, atol=1e-12)
            if hit is None:
                return None
            ys.append(np.concatenate([hit[1][0:6], [hit[0]]]))
        y = np.array(ys)
        mean = u.Wm @ y
        return mean[0:3], mean[3:6], t + float(mean[6])


def _flights(settings: Settings, count: int, seed: int) -> list[MeasuredThrow]:
    rng = np.random.default_rng(seed)
    model = FlightModel.from_settings(settings.ball, settings.air)
    z_i = settings.controller.impact_height_m
    out = []
    while len(out) < count:
        th = sample_throw(rng, model, np.asarray(settings.controller.target_m), z_i)
        m = measure_throw(th, model, z_i, rng)
        if m is not None and m.t.size >= 10:
            out.append(m)
    return out


def _time_predictor(
    kind: str, settings: Settings, prior: Prior, flights: list[MeasuredThrow], n_max: int
) -> list[float]:
    pred = make_predictor(kind, settings, prior)  # type: ignore[arg-type]
    us = []
    for m in flights:
        pred.reset(prior)
        for i in range(min(n_max, m.t.size)):
            t0 = time.perf_counter()
            pred.update(float(m.t[i]), m.p[i])
            us.append((time.perf_counter() - t0) * 1e6)
    return us


def run(settings: Settings, quick: bool = False) -> dict:
    prior = default_prior(settings)
    n_max = 40
    flights = _flights(settings, 20 if quick else 100, settings.sim.seed)
    _time_predictor("ukf", settings, prior, flights[:1], 5)  # compile / warm caches
    ukf_us = _time_predictor("ukf", settings, prior, flights, n_max)
    linear_us = _time_predictor("linear", settings, prior, flights, n_max)

    ref_flights = flights[: 2 if quick else 6]
    ref_us, diffs = [], []
    ours = make_predictor("ukf", settings, prior)
    for m in tqdm(ref_flights, desc="prediction: reference UKF", leave=False):
        ours.reset(prior)
        ref = ReferenceUkf(settings, prior)
        for i in range(min(n_max, m.t.size)):
            a = ours.update(float(m.t[i]), m.p[i])
            t0 = time.perf_counter()
            b = ref.update(float(m.t[i]), m.p[i])
            ref_us.append((time.perf_counter() - t0) * 1e6)
            if isinstance(a, ImpactPrediction) and b is not None:
                diffs.append(float(np.linalg.norm(a.position - b[0])))
            elif isinstance(a, ImpactPrediction) != (b is not None):
                diffs.append(float("inf"))
    ukf_med = float(np.median(ukf_us))
    ref_med = float(np.median(ref_us))
    return {
        "ukf_us_median": ukf_med,
        "ukf_us_p90": float(np.percentile(ukf_us, 90)),
        "linear_us_median": float(np.median(linear_us)),
        "ukf_reference_us_median": ref_med,
        "speedup_vs_reference": ref_med / ukf_med,
        "max_impact_diff_m": float(max(diffs)) if diffs else None,
        "measurements_timed": len(ukf_us),
        "measurements_compared": len(diffs),
        "step_s": settings.predictor.step_s,
        "reference_impact_rtol": IMPACT_RTOL,
    }


def summary(result: dict) -> str:
    return (
        f"prediction: UKF {result['ukf_us_median']:.0f} µs, linear "
        f"{result['linear_us_median']:.0f} µs per measurement; reference UKF "
        f"{result['ukf_reference_us_median'] / 1e3:.1f} ms ({result['speedup_vs_reference']:.0f}×); "
        f"max impact difference {result['max_impact_diff_m']:.2e} m"
    )
