"""Batch fits of the flight model (SPEC 6): the Levenberg–Marquardt fit of a whole throw
(the paper's ground truth), the fit of the first N measurements (the best achievable
reference), the per-throw drag fit, and the Student-t mode of fitted coefficients."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import optimize, stats

from ..physics import FlightModel, find_impacts
from ..settings import AirSettings, BallSettings
from ._kernels import states_at
from ._types import Prior

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FlightFit:
    """Fitted state (9,) at time ``t_ref`` (the first measurement), the model it was fitted
    with, and the RMS position residual in metres."""

    state: FloatArray
    t_ref: float
    model: FlightModel
    rms_m: float
    success: bool


def drag_coefficient_of(k_drag: float, ball: BallSettings, air: AirSettings) -> float:
    """``C_D`` from ``k_D = ρ A C_D / 2m``."""
    area = math.pi * ball.radius_m**2
    return k_drag * 2.0 * ball.mass_kg / (air.density_kg_m3 * area)


def initial_guess(t: FloatArray, p: FloatArray, gravity: float = 9.81) -> FloatArray:
    """Ballistic least-squares state (9,) at ``t[0]`` with zero spin (needs ≥ 2 points)."""
    tau = np.asarray(t, dtype=np.float64) - float(t[0])
    pts = np.asarray(p, dtype=np.float64)
    # p(τ) = p0 + v0 τ - ½ g τ² e_z: linear in (p0, v0)
    rhs = pts.copy()
    rhs[:, 2] += 0.5 * gravity * tau**2
    a = np.stack([np.ones_like(tau), tau], axis=1)
    coef, *_ = np.linalg.lstsq(a, rhs, rcond=None)
    return np.concatenate([coef[0], coef[1], np.zeros(3)])


def fit_flight(
    t: FloatArray,
    p: FloatArray,
    model: FlightModel,
    measurement_std_m: float = 0.0015,
    prior: Prior | None = None,
    fit_drag: bool = False,
    start: FloatArray | None = None,
    step_s: float = 0.005,
) -> FlightFit:
    """Levenberg–Marquardt fit of the state at ``t[0]`` to measurements ``t`` (K,), ``p``
    (K, 3), with ``model``'s coefficients fixed, or its drag free (``fit_drag``; only
    ``k_M ω`` is observable, so the Magnus coefficient stays fixed and ω absorbs it).

    With ``prior`` the fit is the MAP estimate (the prior as whitened residuals), which is
    well-posed for any K ≥ 1; without it K must give at least as many residuals as unknowns.
    """
    tt = np.asarray(t, dtype=np.float64)
    pp = np.asarray(p, dtype=np.float64)
    tau = tt - tt[0]
    n_par = 10 if fit_drag else 9
    if prior is None and 3 * tt.size < n_par:
        raise ValueError(f"fit_flight: {tt.size} measurements cannot fix {n_par} unknowns")
    if start is not None:
        x0 = np.asarray(start, dtype=np.float64)[0:9].copy()
    elif tt.size >= 2:
        x0 = initial_guess(tt, pp, model.gravity)
    elif prior is not None:
        x0 = prior.mean.copy()
        x0[0:3] = pp[0]
    else:
        raise ValueError("fit_flight: need a start, a prior or two measurements")
    if fit_drag:
        x0 = np.append(x0, model.k_drag)
    whiten = None
    if prior is not None:
        whiten = np.linalg.cholesky(np.linalg.inv(0.5 * (prior.cov + prior.cov.T))).T
        prior_mean = prior.mean
    km, g = model.k_magnus, model.gravity
    kd_fixed = model.k_drag

    def residuals(x: FloatArray) -> FloatArray:
        kd = x[9] if fit_drag else kd_fixed
        traj = states_at(x[0:9], tau, FlightModel(kd, km, g), h=step_s)
        r = ((traj[:, 0:3] - pp) / measurement_std_m).ravel()
        if whiten is not None:
            r = np.concatenate([r, whiten @ (x[0:9] - prior_mean)])
        return r

    sol = optimize.least_squares(residuals, x0, method="lm", x_scale="jac")
    x = sol.x
    fitted = FlightModel(float(x[9]) if fit_drag else kd_fixed, km, g)
    traj = states_at(x[0:9], tau, fitted, h=step_s)
    rms = float(np.sqrt(np.mean(np.sum((traj[:, 0:3] - pp) ** 2, axis=1))))
    ok = bool(sol.success) and bool(np.all(np.isfinite(x)))
    return FlightFit(x[0:9].copy(), float(tt[0]), fitted, rms, ok)


def fitted_impact(
    fit: FlightFit, impact_height: float, step_s: float = 0.002
) -> tuple[FloatArray, FloatArray, float] | None:
    """The fit's crossing of ``impact_height``: position (3,), velocity (3,), absolute time."""
    batch = find_impacts(fit.state[None, :], impact_height, fit.model, h=step_s, t_max=5.0)
    if not batch.found[0]:
        return None
    s = batch.states[0]
    return s[0:3].copy(), s[3:6].copy(), fit.t_ref + float(batch.dt[0])


def student_t_mode(samples: FloatArray) -> tuple[float, float, float]:
    """Fit a Student-t distribution to 1-D ``samples``; returns ``(mode, scale, dof)``.

    The t density is symmetric and unimodal, so its mode is its location.
    """
    x = np.asarray(samples, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size < 3:
        raise ValueError(f"student_t_mode: need at least 3 finite samples, got {x.size}")
    med = float(np.median(x))
    mad = float(np.median(np.abs(x - med))) * 1.4826 or float(np.std(x)) or 1.0
    dof, loc, scale = stats.t.fit(x, 3.0, loc=med, scale=mad)
    return float(loc), float(scale), float(dof)


def magnus_coefficient_given_spin(
    fitted_spin: FloatArray, true_spin: FloatArray, direction: FloatArray, magnus_coefficient: float
) -> float:
    """Per-throw ``C_M`` when the true spin is known (simulation only).

    A fit with ``C_M`` fixed recovers ``C_M ω`` across the flight ``direction`` (3,), so the
    ratio of the fitted to the true spin across it rescales the fixed coefficient. NaN when
    the true spin across the flight is below 2 rev/s (nothing to measure).
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)

    def across(w: FloatArray) -> float:
        w = np.asarray(w, dtype=np.float64)
        return float(np.linalg.norm(w - (w @ d) * d))

    true_across = across(true_spin)
    if true_across < 2.0 * 2.0 * math.pi:
        return math.nan
    return magnus_coefficient * across(fitted_spin) / true_across
