import math

import numpy as np
import pytest

from core.physics import (
    FlightModel,
    ballistic_impact,
    ballistic_state,
    derivative,
    find_impacts,
    mechanical_energy_per_mass,
    propagate,
    reference_impact,
)
from core.throws import sample_throw


def test_coefficients_match_spec(model):
    assert model.k_drag == pytest.approx(0.137, abs=0.001)
    assert model.k_magnus == pytest.approx(0.0032, abs=0.0001)


def test_integrator_matches_analytic_ballistic(rng):
    m = FlightModel.ballistic()
    for _ in range(20):
        s = np.concatenate([rng.normal(0, 1, 3), rng.normal(0, 4, 3), rng.normal(0, 50, 3)])
        out = propagate(s, 0.8, m, h=0.02)
        p, v = ballistic_state(s[:3], s[3:6], 0.8)
        np.testing.assert_allclose(out[:3], p, atol=1e-12)
        np.testing.assert_allclose(out[3:6], v, atol=1e-12)
        np.testing.assert_array_equal(out[6:], s[6:])


def test_rk4_is_fourth_order(model):
    s = np.array([2.5, 0.1, 1.5, -3.0, 0.2, 4.0, 10.0, -150.0, 20.0])
    exact = propagate(s, 1.0, model, h=1e-4)
    errs = [
        np.linalg.norm(propagate(s, 1.0, model, h=h)[:6] - exact[:6]) for h in (0.1, 0.05, 0.025)
    ]
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(3.7 < o < 4.3 for o in orders), orders


def test_drag_only_removes_energy(rng):
    m = FlightModel.from_coefficients(0.5, 0.0)
    for _ in range(20):
        s = np.concatenate([rng.normal(0, 1, 3), rng.normal(0, 6, 3), rng.normal(0, 100, 3)])
        energies = [
            mechanical_energy_per_mass(propagate(s, t, m, h=0.005)) for t in np.linspace(0, 1, 21)
        ]
        assert np.all(np.diff(energies) < 0.0)


def test_magnus_does_no_work(rng):
    # Magnus force is perpendicular to v: with no drag, energy is conserved
    m = FlightModel(0.0, 0.01, 9.81)
    s = np.array([0, 0, 1, 5, 1, 3, 30, -200, 50.0])
    e0 = mechanical_energy_per_mass(s)
    e1 = mechanical_energy_per_mass(propagate(s, 1.0, m, h=0.001))
    assert e1 == pytest.approx(e0, rel=1e-9)


def test_backspin_lifts(model):
    s = np.array([0.0, 0.0, 1.0, 6.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    back = s.copy()
    back[7] = -100 * 2 * math.pi  # moving +x, spin about -y
    assert propagate(back, 0.5, model)[2] > propagate(s, 0.5, model)[2] + 0.05


def test_drag_moves_ball_off_parabola_by_about_half_a_metre():
    m = FlightModel.from_coefficients(0.4903, 0.0)
    s = np.array([0.0, 0.0, 1.0, 6.0, 0.0, 0.0, 0, 0, 0])
    p, _ = ballistic_state(s[:3], s[3:6], 0.5)
    d = np.linalg.norm(propagate(s, 0.5, m)[:3] - p)
    assert 0.1 < d < 0.6


def test_impact_matches_reference(rng, model):
    states = np.array(
        [sample_throw(rng, model, np.array([0.5, 0.0]), 0.45).state for _ in range(25)]
    )
    batch = find_impacts(states, 0.45, model, h=0.02)
    assert batch.found.all()
    for k, s in enumerate(states):
        dt, ref = reference_impact(s, 0.45, model)
        assert batch.dt[k] == pytest.approx(dt, abs=1e-7)
        np.testing.assert_allclose(batch.states[k, :6], ref[:6], atol=1e-6)
        assert batch.states[k, 2] == pytest.approx(0.45, abs=1e-9)


def test_ballistic_impact_closed_form_matches_integrator(rng):
    m = FlightModel.ballistic()
    for _ in range(10):
        s = np.concatenate([[2.0, 0.0, 1.5], rng.uniform([-4, -1, 0], [-2, 1, 5]), [0, 0, 0]])
        dt, p, v = ballistic_impact(s[:3], s[3:6], 0.45)
        b = find_impacts(s, 0.45, m)
        assert b.dt[0] == pytest.approx(dt, abs=1e-9)
        np.testing.assert_allclose(b.states[0, :3], p, atol=1e-9)


def test_crossing_for_ball_below_plane_going_up(model):
    s = np.array([0.5, 0.0, 0.2, 0.0, 0.0, 4.0, 0, 0, 0])
    b = find_impacts(s, 0.45, model)
    assert b.found[0]
    assert b.states[0, 5] < 0.0  # found on the way down, not the way up
    up = reference_impact(s, 0.45, model)
    assert b.dt[0] == pytest.approx(up[0], abs=1e-7)
    closed = ballistic_impact(s[:3], s[3:6], 0.45)
    assert closed is not None and closed[2][2] < 0


@pytest.mark.parametrize(
    "state",
    [
        [0.5, 0.0, 0.2, 0.0, 0.0, -1.0, 0, 0, 0],  # below, going down
        [0.5, 0.0, 0.2, 0.0, 0.0, 1.0, 0, 0, 0],  # below, too slow to reach the plane
    ],
)
def test_no_crossing_for_ball_that_never_returns(model, state):
    s = np.array(state)
    assert not find_impacts(s, 0.45, model).found[0]
    assert reference_impact(s, 0.45, model) is None
    assert ballistic_impact(s[:3], s[3:6], 0.45) is None


def test_derivative_batched_equals_single(rng, model):
    S = rng.normal(size=(5, 9))
    np.testing.assert_allclose(derivative(S, model), np.array([derivative(s, model) for s in S]))


def test_thrower_lands_near_target(rng, model):
    for _ in range(30):
        th = sample_throw(rng, model, np.array([0.5, 0.0]), 0.45)
        assert 0.9 <= th.position[2] <= 1.8
        assert np.linalg.norm(th.spin) <= 30 * 2 * math.pi + 1e-9
        b = find_impacts(th.state, 0.45, model)
        assert b.found[0]
        assert abs(b.states[0, 0] - 0.5) <= 0.15 + 1e-4
        assert abs(b.states[0, 1]) <= 0.15 + 1e-4
        assert 0.55 < b.dt[0] < 1.25
