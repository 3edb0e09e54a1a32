import numpy as np
import pytest

from app.loop import ControlLoop, LatencyStats, apply_params, params_from_settings
from app.state import Mode, TransitionRefused
from core.settings import Settings
from core.vision import StereoMeasurement


class LinkSpy:
    """Records what the loop hands the robot link."""

    def __init__(self):
        self.published = []
        self.estops = []

    def publish(self, setpoint):
        self.published.append(setpoint)

    def estop(self, reason):
        self.estops.append(reason)


def _measurement(p):
    return StereoMeasurement(
        np.asarray(p, dtype=float), np.eye(3) * 1e-6, 0.1, np.zeros(2), np.zeros(2)
    )


def _armed_loop(settings=None):
    link = LinkSpy()
    loop = ControlLoop(settings or Settings(), link)
    loop.arm(0.0)
    loop.on_robot(0.0)
    loop.tick(0.0)
    return loop, link


def test_arm_goes_waiting_and_commands_home():
    loop, link = _armed_loop()
    assert loop.mode is Mode.WAITING
    home = np.array(Settings().work_zone.home_m)
    assert np.allclose(link.published[-1].position[:2], home[:2])
    with pytest.raises(TransitionRefused, match="already armed"):
        loop.arm(0.1)


def test_watchdog_disarms_when_camera_frames_stop():
    loop, _ = _armed_loop()
    s = loop.watchdog.timeout("camera")
    t = 0.0
    while t < 0.2:  # frames and robot packets flowing
        t += 1 / 60
        loop.on_robot(t)
        loop.on_measurement(t, None)
    assert loop.armed
    t_silent = t
    while t < t_silent + s + 0.05:  # robot alive, camera silent
        t += 0.012
        loop.on_robot(t)
        loop.tick(t)
    assert loop.mode is Mode.FAULT  # a disarm nobody asked for
    assert "watchdog: camera silent" in loop.mode_reason


def test_the_derived_camera_limit_follows_how_late_frames_arrive():
    """Frames on their 60 Hz trigger grid that arrive in bursts (a stream delivering four at
    once every 4th period): the limit covers the arrival gaps, which the trigger times hide."""
    settings = Settings().model_copy(
        update={"safety": Settings().safety.model_copy(update={"watchdog_s": None})}
    )
    loops = []
    for burst in (1, 8):
        loop, _ = _armed_loop(settings)
        for k in range(1, 900):
            t = k / 60
            arrival = (k // burst) * burst / 60 + 0.005  # the burst's frames come together
            loop.on_robot(arrival)
            loop.on_measurement(t, None, now=arrival)
            loop.tick(arrival)
        assert loop.armed, loop.mode_reason
        loops.append(loop)
    steady, bursty = (loop.watchdog_limits["camera"] for loop in loops)
    assert steady == pytest.approx(0.25)  # the floor: six periods are 0.1 s
    assert bursty == pytest.approx(3 * 8 / 60, rel=0.05)  # three p99 arrival gaps


def test_watchdog_disarms_when_robot_packets_stop():
    loop, _ = _armed_loop()
    t = 0.0
    while t < 1.0:
        t += 1 / 60
        loop.on_measurement(t, None)
    assert loop.mode is Mode.FAULT and "robot silent" in loop.mode_reason


def test_estop_reaches_the_link_and_holds_position():
    loop, link = _armed_loop()
    loop.estop(0.1, "test")
    assert link.estops == ["test"] and loop.mode is Mode.ESTOPPED
    loop.on_robot(0.2)
    loop.on_measurement(0.2, _measurement([0.5, 0.0, 1.0]))
    loop.tick(0.2)
    assert link.published[-1] is None  # no set-point: the link holds where the robot stands
    for refused in (lambda: loop.arm(0.3), lambda: loop.disarm(0.3)):
        with pytest.raises(TransitionRefused):
            refused()
    loop.reset(0.3)
    assert loop.mode is Mode.DISARMED


def test_bad_measurements_never_kill_the_loop():
    loop, link = _armed_loop()
    t = 0.0
    rng = np.random.default_rng(0)
    for k in range(120):
        t += 1 / 60
        loop.on_robot(t)
        bad = [np.nan, 0.0, 1.0] if k % 3 else rng.normal(scale=1e6, size=3)
        loop.on_measurement(t, _measurement(bad))
    assert loop.armed
    assert all(sp.is_finite() for sp in link.published)


def test_a_ball_in_the_air_starts_tracking_and_gets_a_throw_id():
    loop, _ = _armed_loop()
    t = 0.0
    p0, v0 = np.array([3.0, 0.0, 1.3]), np.array([-3.2, 0.0, 3.0])
    for k in range(20):
        t = k / 60
        loop.on_robot(t)
        p = p0 + v0 * t - 0.5 * 9.81 * t * t * np.array([0, 0, 1.0])
        loop.on_measurement(t, _measurement(p))
    assert loop.mode is Mode.TRACKING and loop.throw_id == 1
    assert "predict_p50" in loop.latency.snapshot()


def test_params_round_trip_through_settings():
    s = Settings()
    p = params_from_settings(s)
    assert apply_params(s, p) == s
    q = p.model_copy(update={"apex_height_m": 0.6, "drag_coefficient": 0.5})
    s2 = apply_params(s, q)
    assert params_from_settings(s2) == q


def test_latency_stats_median_and_last():
    st = LatencyStats(window=3)
    for v in (5.0, 1.0, 2.0, 3.0):
        st.add("x", v)
    assert st.snapshot() == {"x": 3.0, "x_p50": 2.0}


def test_latency_medians_refresh_every_n_values_the_last_always():
    st = LatencyStats(window=3, refresh=2)
    for v in (1.0, 2.0, 3.0):
        st.add("x", v)
    assert st.snapshot() == {"x": 3.0, "x_p50": 2.0}
    st.add("x", 9.0)  # window 2, 3, 9: the median waits for the second new value
    assert st.snapshot() == {"x": 9.0, "x_p50": 2.0}
    st.add("y", 4.0)  # the second value since: every median refreshed, the new stage too
    assert st.snapshot() == {"x": 9.0, "x_p50": 3.0, "y": 4.0, "y_p50": 4.0}
    assert st.median("x") == 3.0  # exact on demand


class RecorderSpy:
    def __init__(self):
        self.messages = []

    def record(self, channel, t, payload):
        self.messages.append((channel, t, payload))
        return True


def test_throw_events_follow_the_event_kind_not_its_wording():
    """The recorded /throw events and the throw log come from ``JugglerEvent.kind``; the
    free-text detail may say anything."""
    from core.control import JugglerEvent, Phase
    from core.events import THROW_EVENTS, EventKind, LossReason

    rec = RecorderSpy()
    loop = ControlLoop(Settings(), LinkSpy(), recorder=rec)
    loop.arm(0.0)
    loop.throw_id = 7
    loop.throws.started(7, 0.1)
    j = loop.juggler
    j.bounces = 1
    j.phase = Phase.LOST
    j.events = [
        JugglerEvent(0.1, EventKind.START, "something new", Phase.TRACKING),
        JugglerEvent(0.2, EventKind.STROKE, "lost? caught? no: a stroke"),
        JugglerEvent(0.5, EventKind.CAUGHT, "lost in wonder", Phase.JUGGLING),
        JugglerEvent(0.5, EventKind.BOUNCE, "first catch"),
        JugglerEvent(0.9, EventKind.LOST, "tracking: no more", Phase.LOST, LossReason.NOT_SEEN),
    ]
    loop._sync_phase(1.0)
    throws = [(t, p) for c, t, p in rec.messages if c == "/throw"]
    assert throws == [
        (0.1, {"throw_id": 7, "event": "start", "bounces": 0}),
        (0.5, {"throw_id": 7, "event": "caught", "bounces": 1}),
        (0.5, {"throw_id": 7, "event": "bounce", "bounces": 1}),
        (0.9, {"throw_id": 7, "event": "lost", "bounces": 1}),
    ]
    record = loop.throws.get(7)
    assert record.lost and record.caught and record.end == "tracking: no more"
    assert loop.lost_reason is LossReason.NOT_SEEN  # from the event's field, not its text
    # the recorded strings are the recordings' (tests/data holds one made before the enum)
    assert [k.value for k in THROW_EVENTS] == ["start", "caught", "bounce", "lost"]
