"""Predictors: contract, accuracy against the truth and a reference UKF, robustness."""

import json
import math

import numpy as np
import pytest

from core.physics import FlightModel, find_impacts
from core.prediction import (
    ImpactPrediction,
    NoPrediction,
    Prior,
    bounce_prior,
    default_prior,
    guarded_sqrt,
    learn_prior,
    make_predictor,
    measure_throw,
    states_at,
)
from core.settings import Settings
from core.throws import sample_throw

KINDS = ["linear", "ukf"]


@pytest.fixture(scope="module")
def settings() -> Settings:
    return Settings()


@pytest.fixture(scope="module")
def flights(settings):
    """Ten measured throws flying under exactly the predictors' model."""
    rng = np.random.default_rng(3)
    model = FlightModel.from_settings(settings.ball, settings.air)
    z_i = settings.controller.impact_height_m
    out = []
    while len(out) < 10:
        th = sample_throw(rng, model, np.asarray(settings.controller.target_m), z_i)
        m = measure_throw(th, model, z_i, rng)
        if m is not None and m.t.size >= 30:
            out.append(m)
    return out


def _run(pred, m, n=None):
    outs = []
    for i in range(m.t.size if n is None else n):
        outs.append(pred.update(float(m.t[i]), m.p[i]))
    return outs


def _assert_clean(out):
    if isinstance(out, ImpactPrediction):
        assert np.all(np.isfinite(out.position)) and np.all(np.isfinite(out.velocity))
        assert math.isfinite(out.time) and np.all(np.isfinite(out.cov))
        assert out.cov.shape == (7, 7)
    else:
        assert isinstance(out, NoPrediction) and out.reason


def test_measured_throw_ends_at_the_crossing(flights, settings):
    z_i = settings.controller.impact_height_m
    for m in flights:
        assert np.all(np.diff(m.t) == pytest.approx(1 / 60))
        assert 0.0 <= m.t[0] < 1 / 60
        assert m.t[-1] < m.truth.time <= m.t[-1] + 1 / 60
        assert m.truth.position[2] == pytest.approx(z_i, abs=1e-9)
        assert m.truth.velocity[2] < 0.0
    # noise about 1.5 mm per axis around the true path
    model = FlightModel.from_settings(settings.ball, settings.air)
    resid = np.concatenate(
        [m.p - states_at(m.state0, m.t - m.t[0], model)[:, 0:3] for m in flights]
    )
    assert np.std(resid) == pytest.approx(0.0015, rel=0.1)
    assert abs(np.mean(resid)) < 0.0003


@pytest.mark.parametrize("kind", KINDS)
def test_contract_and_reset(kind, settings, flights):
    pred = make_predictor(kind, settings)
    assert pred.impact_height == settings.controller.impact_height_m
    assert pred.state is None
    first = _run(pred, flights[0])
    mean, cov = pred.state
    assert mean.shape == (9,) and cov.shape == (9, 9)
    pred.reset()
    assert pred.state is None
    again = _run(pred, flights[0])
    # reset gives back a fresh filter: the same flight gives the same answers
    assert again[-1].position == pytest.approx(first[-1].position, abs=1e-12)
    assert [o.n for o in again] == list(range(1, flights[0].t.size + 1))


def test_make_predictor_rejects_unknown_kind(settings):
    with pytest.raises(ValueError, match="kind must be"):
        make_predictor("particle", settings)  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", KINDS)
def test_converges_to_truth(kind, settings, flights):
    """Near the end of the flight both predict the crossing within a few mm; the UKF,
    whose model is exact here, much better than the ballistic KF on speed."""
    speed_err = []
    for m in flights:
        out = _run(make_predictor(kind, settings), m)[-1]
        assert isinstance(out, ImpactPrediction)
        assert np.linalg.norm(out.position - m.truth.position) < 0.02
        assert abs(out.time - m.truth.time) < 0.01
        speed_err.append(np.linalg.norm(out.velocity - m.truth.velocity))
    limit = 0.1 if kind == "ukf" else 1.5
    assert np.median(speed_err) < limit


def test_ukf_beats_linear_midway(settings, flights):
    ukf, lin = [], []
    for m in flights:
        ukf.append(
            np.linalg.norm(
                _run(make_predictor("ukf", settings), m, 15)[-1].position - m.truth.position
            )
        )
        lin.append(
            np.linalg.norm(
                _run(make_predictor("linear", settings), m, 15)[-1].position - m.truth.position
            )
        )
    assert np.median(ukf) < 0.5 * np.median(lin)


def test_ukf_covariance_is_consistent(settings, flights):
    """The reported position std is the right size: normalised errors are O(1)."""
    z = []
    for m in flights:
        out = _run(make_predictor("ukf", settings), m, 20)[-1]
        err = out.position - m.truth.position
        z.extend((err[0:2] / out.position_std[0:2]).tolist())
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.3 < rms < 3.0


def test_ukf_matches_reference_implementation(settings, flights):
    from app.benchmarks.prediction import ReferenceUkf

    prior = default_prior(settings)
    ours = make_predictor("ukf", settings, prior)
    ref = ReferenceUkf(settings, prior)
    m = flights[0]
    for i in range(8):
        a = ours.update(float(m.t[i]), m.p[i])
        b = ref.update(float(m.t[i]), m.p[i])
        assert isinstance(a, ImpactPrediction) and b is not None
        assert np.linalg.norm(a.position - b[0]) < 1e-6
        assert np.linalg.norm(a.velocity - b[1]) < 1e-6
        assert abs(a.time - b[2]) < 1e-7


@pytest.mark.parametrize("q_spin", [1e-4, -50.0])
def test_ukf_frame_in_two_calls_is_its_steps(settings, flights, q_spin):
    """The live path (``predict_gate`` + ``update_impact``) gives bit for bit what
    ``predict``, the gate distance, ``update`` and the impact kernel give one by one; with a
    negative process noise (``q_spin < 0``) the covariances lose their Cholesky factor and
    both take the guarded sigma points."""
    from core.prediction._kernels import _mahalanobis_sq3, _unscented_impact
    from core.prediction._ukf import UnscentedFilter

    model = FlightModel.from_settings(settings.ball, settings.air)
    prior = default_prior(settings)
    z_i, t_max = settings.controller.impact_height_m, 3.0
    fused, steps = UnscentedFilter(model, 0.02, 0.5), UnscentedFilter(model, 0.02, 0.5)
    q = np.eye(9) * 1e-6
    q[6:9, 6:9] = np.eye(3) * q_spin
    fused.Q, steps.Q = q, q.copy()
    m = flights[1]
    mean = prior.mean.copy()
    mean[0:3] = m.p[0]
    fused.set_state(mean, prior.cov)
    steps.set_state(mean, prior.cov)
    r = np.eye(3) * 0.0015**2
    for i in range(1, 12):
        z = m.p[i]
        d2 = fused.predict_gate(1 / 60, z, r)
        finite, status, imp_mean, imp_cov = fused.update_impact(z, r, z_i, t_max)
        steps.predict(1 / 60)
        d2_steps = _mahalanobis_sq3(z - steps.x[0:3], steps.P[0:3, 0:3] + r)
        steps.update(z, r)
        kd, km, g = model.params
        status_s, mean_s, cov_s = _unscented_impact(
            steps.sigmas, steps.Wm, steps.Wc, z_i, 0.02, t_max, kd, km, g
        )
        assert finite and d2 == d2_steps and status == status_s
        np.testing.assert_array_equal(fused.x, steps.x)
        np.testing.assert_array_equal(fused.P, steps.P)
        np.testing.assert_array_equal(imp_mean, mean_s)
        np.testing.assert_array_equal(imp_cov, cov_s)
    if q_spin < 0:  # the guarded path was taken: the posterior has no Cholesky factor
        assert np.min(np.linalg.eigvalsh(fused.P)) < 0


@pytest.mark.parametrize("kind", KINDS)
def test_outliers_are_gated_and_nothing_nan_escapes(kind, settings, flights):
    m = flights[1]
    clean = _run(make_predictor(kind, settings), m)[-1]
    pred = make_predictor(kind, settings)
    rng = np.random.default_rng(5)
    bad = set(rng.choice(np.arange(8, m.t.size - 2), size=4, replace=False).tolist())
    for i in range(m.t.size):
        p = m.p[i] + (np.array([0.5, -0.4, 0.3]) if i in bad else 0.0)
        out = pred.update(float(m.t[i]), p)
        _assert_clean(out)
        if i in bad:
            assert isinstance(out, NoPrediction) and "gate" in out.reason
    assert np.linalg.norm(out.position - clean.position) < 0.005


@pytest.mark.parametrize("kind", KINDS)
def test_one_sample_gap(kind, settings, flights):
    m = flights[2]
    keep = np.ones(m.t.size, dtype=bool)
    keep[12] = False
    pred = make_predictor(kind, settings)
    outs = [pred.update(float(t), p) for t, p in zip(m.t[keep], m.p[keep], strict=True)]
    for o in outs:
        _assert_clean(o)
        assert isinstance(o, ImpactPrediction)
    full = _run(make_predictor(kind, settings), m)[-1]
    assert np.linalg.norm(outs[-1].position - full.position) < 0.005


@pytest.mark.parametrize("kind", KINDS)
def test_bad_measurements_never_raise(kind, settings, flights):
    m = flights[3]
    pred = make_predictor(kind, settings)
    pred.update(float(m.t[0]), m.p[0])
    cases = [
        (m.t[1], np.array([np.nan, 0.0, 1.0]), None, "not finite"),
        (m.t[1], np.array([np.inf, 0.0, 1.0]), None, "not finite"),
        (float("nan"), m.p[1], None, "time is not finite"),
        (m.t[0], m.p[1], None, "not after"),
        (m.t[0] - 1.0, m.p[1], None, "not after"),
        (m.t[1], np.zeros(2), None, "3 numbers"),
        (m.t[1], "abc", None, "3 numbers"),
        (m.t[1], m.p[1], np.eye(2), "3×3"),
        (m.t[1], m.p[1], -np.eye(3), "positive definite"),
        ("soon", m.p[1], None, "not a number"),
    ]
    for t, p, cov, reason in cases:
        out = pred.update(t, p, cov)
        assert isinstance(out, NoPrediction)
        assert reason in out.reason
    # the filter is unharmed and goes on
    out = pred.update(float(m.t[1]), m.p[1], np.eye(3) * 1e-6)
    assert isinstance(out, ImpactPrediction)


@pytest.mark.parametrize("kind", KINDS)
# km-sized jumps overflow inside the propagation (numpy warns); the filter must notice
# and restart, never raise or hand out NaN
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_random_garbage_stream_stays_finite(kind, seed, settings):
    rng = np.random.default_rng(seed)
    pred = make_predictor(kind, settings)
    t = 0.0
    for _ in range(300):
        t += float(rng.choice([1 / 60, 1e-6, 0.5]))
        p = rng.normal(0.0, rng.choice([0.01, 1.0, 1e3]), size=3)
        if rng.random() < 0.05:
            p[int(rng.integers(3))] = rng.choice([np.nan, np.inf, -np.inf])
        out = pred.update(t, p)
        _assert_clean(out)
        if pred.state is not None:
            assert np.all(np.isfinite(pred.state[0])) and np.all(np.isfinite(pred.state[1]))


@pytest.mark.parametrize("kind", KINDS)
def test_no_crossing_ahead(kind, settings):
    """A ball below the plane and falling has no impact ahead."""
    pred = make_predictor(
        kind,
        settings,
        bounce_prior(np.array([0.5, 0.0, 0.2]), np.array([0.0, 0.0, -2.0]), None, settings),
    )
    out = pred.update(0.0, np.array([0.5, 0.0, 0.2]))
    assert isinstance(out, NoPrediction) and "no crossing" in out.reason


def test_bounce_prior_converges_fast(settings):
    """After a hit (slow, nearly vertical), a few measurements pin the next impact."""
    model = FlightModel.from_settings(settings.ball, settings.air)
    z_i = settings.controller.impact_height_m
    s0 = np.array([0.5, 0.0, z_i + 0.001, 0.05, 0.02, 2.5, 5.0, -20.0, 0.0])
    truth = find_impacts(s0[None, :], z_i, model, h=0.001)
    prior = bounce_prior(s0[0:3], s0[3:6] + 0.05, s0[6:9], settings)
    assert np.all(np.sqrt(np.diag(prior.cov))[0:6] < 0.2)
    pred = make_predictor("ukf", settings, prior)
    rng = np.random.default_rng(2)
    t = np.arange(5) / 60.0
    pts = states_at(s0, t, model)[:, 0:3] + rng.normal(0.0, 0.0015, (5, 3))
    for i in range(5):
        out = pred.update(float(t[i]), pts[i])
    assert np.linalg.norm(out.position - truth.states[0, 0:3]) < 0.02
    assert abs(out.time - truth.dt[0]) < 0.01


def test_guarded_sqrt_survives_indefinite_matrices():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(9, 9))
    spd = a @ a.T + np.eye(9)
    u = guarded_sqrt(spd)
    np.testing.assert_allclose(u.T @ u, spd, atol=1e-10)
    bad = spd.copy()
    bad[0, 0] = -1.0  # not positive definite any more
    u = guarded_sqrt(bad)
    assert np.all(np.isfinite(u))


def test_prior_json_round_trip_and_errors(settings):
    p = default_prior(settings)
    back = Prior.from_json(json.loads(json.dumps(p.to_json())))
    np.testing.assert_array_equal(back.mean, p.mean)
    np.testing.assert_array_equal(back.cov, p.cov)
    with pytest.raises(ValueError, match="9 entries"):
        Prior.from_json({"mean": [0.0] * 8, "cov": np.eye(9).tolist()})
    with pytest.raises(ValueError, match="symmetric"):
        c = np.eye(9)
        c[0, 1] = 0.5
        Prior.from_json({"mean": [0.0] * 9, "cov": c.tolist()})
    with pytest.raises(ValueError, match="positive definite"):
        Prior.from_json({"mean": [0.0] * 9, "cov": (-np.eye(9)).tolist()})
    with pytest.raises(ValueError, match="expected an object"):
        Prior.from_json([1, 2, 3])
    with pytest.raises(ValueError, match="numbers"):
        Prior.from_json({"mean": ["a"] * 9, "cov": np.eye(9).tolist()})


def test_learn_prior_has_floor_and_rejects_too_few():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(50, 9))
    states[:, 6] = 0.0  # an unobservable spin component, always fitted as zero
    prior = learn_prior(states)
    np.testing.assert_allclose(prior.mean, states.mean(axis=0))
    assert prior.cov[6, 6] > 0.0
    assert np.min(np.linalg.eigvalsh(prior.cov)) > 0.0
    with pytest.raises(ValueError, match="at least 2"):
        learn_prior(states[:1])
