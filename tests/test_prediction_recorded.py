"""Recorded flights: the smoothed measured path, its crossing, its placement in the work
zone, and the simulated world's ball following it up to its first contact."""

import math

import numpy as np
import pytest

from core.physics import FlightModel
from core.prediction import RecordedFlight, RecordedFlightError, first_bounce, states_at
from core.settings import Settings
from core.throws import Throw
from hardware.sim import SimWorld

MODEL = FlightModel.from_coefficients(0.49, 0.14)
TARGET = np.array([0.5, 0.0, 0.45])


def _flight(rng, noise=0.001, rate=180.0, n=110, spin=(0.0, -80.0, 0.0)):
    """A launcher-like flight along +x (data frame), jittered 180 Hz samples, and its truth."""
    s0 = np.array([0.0, 0.02, 1.07, 4.2, 0.1, 1.9, *spin])
    t = np.cumsum(np.full(n, 1.0 / rate) + rng.normal(0, 2e-4, n))
    t -= t[0]
    truth = states_at(s0, t, MODEL, h=0.001)
    return t, truth[:, 0:3] + rng.normal(0, noise, (n, 3)), s0


def test_the_path_follows_the_true_flight_through_the_noise():
    rng = np.random.default_rng(3)
    t, p, s0 = _flight(rng)
    fl = RecordedFlight(t, p, "a")
    tt = np.linspace(t[0], t[-1], 200)
    truth = states_at(s0, tt, MODEL, h=0.001)
    got = fl.states(tt)
    inner = (tt > t[0] + 0.03) & (tt < t[-1] - 0.03)
    assert np.sqrt(np.mean((got[:, 0:3] - truth[:, 0:3]) ** 2)) < 0.0008  # below the 1 mm noise
    assert np.max(np.abs(got[inner, 3:6] - truth[inner, 3:6])) < 0.06
    assert np.max(np.abs(got[:, 3:6] - truth[:, 3:6])) < 0.15  # the ends too
    assert 0.0007 < fl.noise_std_m < 0.0013


def test_placement_puts_the_crossing_at_the_target_arriving_along_minus_x():
    rng = np.random.default_rng(4)
    t, p, _ = _flight(rng)
    fl = RecordedFlight(t, p, "a")
    placed = fl.placed(TARGET, 2.0)
    assert placed.t_first == pytest.approx(2.0)
    assert placed.plane_z_data == pytest.approx(p[np.argmax(p[:, 2]) :, 2].min() + 0.06)
    c = placed.crossing(TARGET[2])
    np.testing.assert_allclose(c.position, TARGET, atol=1e-6)
    assert c.t == pytest.approx(placed.t_crossing, abs=1e-6)
    assert c.velocity[0] < 0 and abs(c.velocity[1]) < 1e-6 and c.velocity[2] < 0
    # a rigid motion: speeds, heights and the vertical acceleration are the data's
    tt = np.linspace(placed.t_first + 0.05, placed.t_end - 0.05, 9)
    a, b = placed.states(tt), fl.states(tt - placed.time_shift)
    np.testing.assert_allclose(np.linalg.norm(a[:, 3:6], axis=1), np.linalg.norm(b[:, 3:6], axis=1))
    np.testing.assert_allclose(a[:, 2] - b[:, 2], TARGET[2] - placed.plane_z_data, atol=1e-9)
    np.testing.assert_allclose(a[:, 5], b[:, 5], atol=1e-12)
    # samples rotate with the path, and so does the spin estimate
    w = fl.with_spin(np.array([0.0, -100.0, 0.0])).placed(TARGET, 0.0)
    np.testing.assert_allclose(w.spin_world, [0.0, 100.0, 0.0], atol=6.0)  # backspin stays


def test_placement_at_a_given_plane_and_its_refusals():
    rng = np.random.default_rng(5)
    t, p, _ = _flight(rng)
    fl = RecordedFlight(t, p, "f.csv")
    assert fl.placed(TARGET, 0.0, plane_z=1.0).plane_z_data == 1.0
    low = float(p[np.argmax(p[:, 2]) :, 2].min())
    with pytest.raises(RecordedFlightError, match=r"f.csv: the path ends 0.030 m below"):
        fl.placed(TARGET, 0.0, plane_z=low + 0.03)
    with pytest.raises(RecordedFlightError, match="finite"):
        fl.placed(TARGET, 0.0, plane_z=math.nan)
    rising = RecordedFlight(t[:30], p[:30], "up.csv")  # cut before it comes down
    with pytest.raises(RecordedFlightError, match="up.csv: falls only"):
        rising.placed(TARGET, 0.0)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t, p: (t[:5], p[:5]), "5 samples before the bounce, need at least 8"),
        (lambda t, p: (np.delete(t, range(40, 60)), np.delete(p, range(40, 60), 0)), "a gap of"),
        (lambda t, p: (t, np.where(np.arange(t.size)[:, None] == 3, np.nan, p)), "not all finite"),
        (lambda t, p: (t[::-1], p), "do not increase"),
    ],
)
def test_unusable_recordings_are_refused_with_the_reason(edit, message):
    t, p, _ = _flight(np.random.default_rng(6))
    with pytest.raises(RecordedFlightError, match=message):
        RecordedFlight(*edit(t, p), name="x.csv")


def test_first_bounce_is_the_table_not_noise_near_the_apex():
    z = np.array([1.0, 1.2, 1.3, 1.2999, 1.3001, 1.1, 0.9, 0.77, 0.85, 0.95, 0.9])
    assert first_bounce(z) == 7
    assert first_bounce(z[:7]) == 6  # no bounce: the last index


def _still_racket(z_face, normal=(0.0, 0.0, 1.0), xy=TARGET[:2]):
    n = np.asarray(normal, dtype=float)
    n /= np.linalg.norm(n)
    T = np.eye(4)
    T[:3, 2] = n
    T[:3, 0] = np.cross([0.0, 1.0, 0.0], n) / np.linalg.norm(np.cross([0.0, 1.0, 0.0], n))
    T[:3, 1] = np.cross(n, T[:3, 0])
    T[:3, 3] = [xy[0], xy[1], z_face]
    return lambda _t: T


def test_the_world_ball_follows_the_measured_path_then_the_model():
    rng = np.random.default_rng(7)
    t, p, _ = _flight(rng)
    placed = RecordedFlight(t, p, "a").placed(TARGET, 0.0)
    s = Settings()
    world = SimWorld(s, np.random.default_rng(0))
    world.advance_to(1.0)
    released = world.throw(placed)
    assert isinstance(released, Throw)
    path = placed.transformed(placed.rotation, placed.offset, placed.time_shift + 1.0)
    for tk in np.arange(1.0, path.t_end, 1 / 60):
        world.advance_to(tk)  # no racket: nothing to meet
        np.testing.assert_allclose(world.state[0:6], path.state(tk), atol=1e-12)
    world.advance_to(path.t_end + 0.01)
    assert world.recorded is None and world.recorded_until == pytest.approx(path.t_end)
    end = path.state(path.t_end)
    assert np.linalg.norm(world.state[0:3] - end[0:3]) < 0.01 * np.linalg.norm(end[3:6]) + 1e-3
    assert world.racket_hits == 0


def test_first_contact_on_the_measured_path_uses_the_path_velocity():
    rng = np.random.default_rng(8)
    t, p, _ = _flight(rng)
    placed = RecordedFlight(t, p, "a").placed(TARGET, 0.0)
    s = Settings()
    world = SimWorld(s, np.random.default_rng(0))
    world.throw(placed)
    r = s.ball.radius_m
    racket = _still_racket(TARGET[2] - r, normal=(0.35, 0.0, 1.0))
    for tk in np.arange(0.0, placed.t_end + 0.3, 1 / 60):
        world.advance_to(tk, racket)
    (hit, *_) = world.take_hits()
    assert hit.on_recorded_path
    assert hit.t < placed.t_end
    np.testing.assert_allclose(hit.velocity_in, placed.state(hit.t)[3:6], atol=1e-9)
    assert hit.velocity_out[2] > 1.0  # sent back up
    assert world.recorded is None  # the model flies it on
    # a racket below the measured path's end: the model flight meets it
    world = SimWorld(s, np.random.default_rng(0))
    world.throw(placed)
    end = placed.state(placed.t_end)
    low = _still_racket(end[2] - r - 0.02, xy=end[0:2] + 0.01 * end[3:5])
    for tk in np.arange(0.0, placed.t_end + 0.5, 1 / 60):
        world.advance_to(tk, low)
    hits = world.take_hits()
    assert hits and not hits[0].on_recorded_path
