"""The UKF stays no worse than the linear KF on noisy, irregular data with priors learned
from a handful of flights (issue 18, item 2): 5–10 mm noise, a fifth of the samples
dropped, jittered sample times, the measurement noise estimated from the training data."""

import numpy as np
import pytest

from app.evaluation.predictors import Flight, evaluate_flight, learn_priors
from core.physics import FlightModel, find_impacts
from core.prediction import ImpactTruth, MeasuredThrow, fit_flight, states_at
from core.settings import Settings
from core.throws import sample_throw

N_RANGE = range(5, 26)


def _irregular_flight(rng, settings, noise_m):
    """A human throw measured at ~60 Hz with ±3 ms jitter, 20 % of frames lost, noise."""
    z_i = settings.controller.impact_height_m
    while True:
        model = FlightModel.from_coefficients(
            settings.air.drag_coefficient * (1 + rng.normal(0, 0.03)),
            settings.air.magnus_coefficient * (1 + rng.normal(0, 0.03)),
        )
        throw = sample_throw(rng, model, np.array(settings.controller.target_m), z_i)
        impact = find_impacts(throw.state[None, :], z_i, model, h=0.001, t_max=5.0)
        t_i = float(impact.dt[0])
        t = np.arange(rng.uniform(0, 1 / 60), t_i, 1 / 60) + rng.uniform(-0.003, 0.003)
        t = np.sort(t[(t > 0) & (t < t_i)])
        t = t[rng.random(t.size) > 0.2]
        if t.size < 10:
            continue
        p = states_at(throw.state, t, model, h=0.001)[:, 0:3] + rng.normal(0, noise_m, (t.size, 3))
        truth = ImpactTruth(impact.states[0, 0:3], impact.states[0, 3:6], t_i)
        return Flight(MeasuredThrow(t, p, truth))


@pytest.mark.parametrize(("noise_m", "n_train"), [(0.005, 5), (0.010, 5), (0.007, 3)])
def test_ukf_no_worse_than_linear_on_noisy_irregular_data(noise_m, n_train):
    settings = Settings()
    rng = np.random.default_rng(int(noise_m * 1e4) + n_train)
    train = [_irregular_flight(rng, settings, noise_m) for _ in range(n_train)]
    test = [_irregular_flight(rng, settings, noise_m) for _ in range(30)]
    model = FlightModel.from_settings(settings.ball, settings.air)
    fits = {i: fit_flight(f.measured.t, f.measured.p, model) for i, f in enumerate(train)}
    ballistic = {
        i: fit_flight(f.measured.t, f.measured.p, FlightModel.ballistic())
        for i, f in enumerate(train)
    }
    priors = learn_priors(np.arange(n_train), fits, ballistic)
    # the measurement noise from the data: the training fits' residual per axis
    noise = float(np.median([f.rms_m for f in fits.values()])) / np.sqrt(3)
    assert noise == pytest.approx(noise_m, rel=0.35)
    s = settings.model_copy(
        update={"predictor": settings.predictor.model_copy(update={"measurement_std_m": noise})}
    )
    errors = {"linear": [], "ukf": []}
    for f in test:
        e = evaluate_flight(f.measured, f.measured.truth, s, priors, batch_fit=False, n_max=25)
        for k in errors:
            errors[k].append(e.position[k])
    med = {}
    for k, rows in errors.items():
        a = np.array(rows)
        med[k] = {
            n: float(np.nanmedian(a[:, n - 1]))
            for n in N_RANGE
            if np.sum(np.isfinite(a[:, n - 1])) >= 10
        }
    common = sorted(set(med["linear"]) & set(med["ukf"]))
    assert len(common) >= 10
    worse = {
        n: (med["ukf"][n], med["linear"][n]) for n in common if med["ukf"][n] > med["linear"][n]
    }
    assert not worse, f"UKF median position error above the linear KF's at N: {worse}"
