"""Batch fits: LM recovers known states and C_D, the MAP fit, the Student-t mode."""

import math

import numpy as np
import pytest

from core.physics import FlightModel
from core.prediction import (
    drag_coefficient_of,
    fit_flight,
    fitted_impact,
    learn_prior,
    magnus_coefficient_given_spin,
    measure_throw,
    student_t_mode,
)
from core.settings import Settings
from core.throws import sample_throw


@pytest.fixture(scope="module")
def settings() -> Settings:
    return Settings()


def _throw(settings, seed, cd=0.52, cm=0.13, noise=0.0015):
    rng = np.random.default_rng(seed)
    model = FlightModel.from_coefficients(cd, cm)
    z_i = settings.controller.impact_height_m
    while True:
        th = sample_throw(rng, model, np.asarray(settings.controller.target_m), z_i)
        if np.linalg.norm(th.spin) > 60.0:
            m = measure_throw(th, model, z_i, rng, noise_std_m=noise)
            if m is not None and m.t.size > 40:
                return th, m, model


def test_noise_free_fit_recovers_the_state_exactly(settings):
    _, m, model = _throw(settings, 1, noise=1e-9)
    fit = fit_flight(m.t, m.p, model, measurement_std_m=1e-3)
    assert fit.success
    np.testing.assert_allclose(fit.state[0:6], m.state0[0:6], atol=1e-6)
    assert fit.rms_m < 1e-6


def test_drag_fit_recovers_cd_and_magnus_product(settings):
    """C_D free, spin free: C_D within 1 % and, via the known spin, C_M within 5 %."""
    cds, cms = [], []
    for seed in range(6):
        th, m, _ = _throw(settings, 10 + seed)
        start = FlightModel.from_settings(settings.ball, settings.air)  # C_D 0.4903, C_M 0.1418
        fit = fit_flight(m.t, m.p, start, fit_drag=True)
        assert fit.success
        assert fit.rms_m == pytest.approx(0.0015 * math.sqrt(3), rel=0.2)
        cds.append(drag_coefficient_of(fit.model.k_drag, settings.ball, settings.air))
        cms.append(
            magnus_coefficient_given_spin(
                fit.state[6:9], th.spin, m.p[-1] - m.p[0], settings.air.magnus_coefficient
            )
        )
    assert np.median(cds) == pytest.approx(0.52, rel=0.01)
    assert np.nanmedian(cms) == pytest.approx(0.13, rel=0.05)


def test_fitted_impact_matches_truth(settings):
    _, m, model = _throw(settings, 2)
    fit = fit_flight(m.t, m.p, model)
    pos, vel, t_i = fitted_impact(fit, settings.controller.impact_height_m)
    assert np.linalg.norm(pos - m.truth.position) < 0.005
    assert np.linalg.norm(vel - m.truth.velocity) < 0.05
    assert abs(t_i - m.truth.time) < 0.002


def test_map_fit_of_one_measurement_is_the_gaussian_conditional(settings):
    """With one measurement the residuals are linear in the state, so the MAP fit must be
    exactly the Kalman update of the prior."""
    _, m, model = _throw(settings, 3)
    rng = np.random.default_rng(4)
    a = rng.normal(size=(9, 9))
    prior = learn_prior(m.state0 + rng.normal(size=(200, 9)) @ (0.05 * a))
    fit = fit_flight(m.t[:1], m.p[:1], model, measurement_std_m=0.0015, prior=prior)
    assert fit.success
    h = np.hstack([np.eye(3), np.zeros((3, 6))])
    s = h @ prior.cov @ h.T + np.eye(3) * 0.0015**2
    expected = prior.mean + prior.cov @ h.T @ np.linalg.solve(s, m.p[0] - h @ prior.mean)
    np.testing.assert_allclose(fit.state, expected, atol=1e-6)
    with pytest.raises(ValueError, match="cannot fix"):
        fit_flight(m.t[:2], m.p[:2], model)


def test_student_t_mode_ignores_outliers():
    rng = np.random.default_rng(0)
    core = 0.4903 + 0.01 * rng.standard_t(4, size=400)
    outliers = rng.uniform(0.8, 1.5, size=80)  # one-sided: balls that fit nothing
    samples = np.concatenate([core, outliers, [np.nan]])
    mode, scale, dof = student_t_mode(samples)
    assert mode == pytest.approx(0.4903, abs=0.003)
    assert float(np.nanmean(samples)) > 0.55  # the mean would be far off
    assert 0.0 < scale < 0.05 and dof > 0.0
    with pytest.raises(ValueError, match="at least 3"):
        student_t_mode(np.array([1.0, np.nan]))


def test_magnus_from_spin_is_nan_without_spin_across_the_flight():
    d = np.array([-1.0, 0.0, 0.3])
    assert math.isnan(magnus_coefficient_given_spin(np.zeros(3), 100.0 * d, d, 0.14))
