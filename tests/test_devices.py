"""The runtime built from devices: settings that name a rig, operator moves, cameras that carry
their frame counter, network cameras, and the real-rig runtime with the robot link alone."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.config import SettingsError, load_settings
from app.devices import DeviceError
from app.runtime import Runtime
from app.state import Mode, SimulatorOnly, TransitionRefused
from core.control import Waypoint, home_script, step_script
from core.safety import RacketSetpoint
from core.settings import Settings
from core.throws import Throw
from hardware.cameras import (
    OpenCvCameraPair,
    SimulatedCameraPair,
    TriggerClock,
    embed_counter,
    read_counter,
)
from hardware.rsi import build_rob
from hardware.sim import MjpegCameraServer, SimKukaController

# the simulated rig for a robot-to-camera tour: any free RSI port, no recording, no throws
TOUR_SETTINGS = {
    "robot.rsi.listen_port": 0,
    "recordings.enabled": False,
    "sim.auto_throw": False,
    "safety.home_speed_m_s": 0.5,
}


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


# -- settings name one rig --------------------------------------------------------------------
def test_a_mixed_rig_is_refused_naming_both_settings():
    with pytest.raises(SettingsError, match="camera_rig.source = 'sim' needs robot.controller"):
        load_settings(None, {"robot.controller": "kuka"})
    real = load_settings(None, {"robot.controller": "kuka", "camera_rig.source": "none"})
    assert real.rig == "real" and not real.simulated and Settings().rig == "simulated"


# -- operator moves ---------------------------------------------------------------------------
def test_a_step_script_steps_holds_and_returns():
    start = RacketSetpoint(np.array([0.5, 0.0, 0.45]))
    script = step_script("test", start, 1.0, 0.02, steps=2, hold_s=0.3, settle_s=0.2)
    assert script.end_t == pytest.approx(1.0 + 0.2 + 4 * 0.3)
    assert script.setpoint(1.1) == start
    assert script.setpoint(1.25).position[2] == pytest.approx(0.47)  # stepped at once
    assert script.setpoint(1.55).position[2] == pytest.approx(0.45)
    assert [round(t, 6) for t, _ in script.steps()] == [1.2, 1.5, 1.8, 2.1]
    assert script.next_change(1.1) == pytest.approx(1.2) and script.next_change(2.2) is None
    assert script.done(2.41) and not script.done(2.39)


def test_a_home_ramp_moves_at_the_set_speed():
    start = RacketSetpoint(np.array([0.6, 0.1, 0.40]))
    home = RacketSetpoint(np.array([0.5, 0.0, 0.45]))
    script = home_script(start, home, 0.0, speed_m_s=0.1)
    dist = float(np.linalg.norm(home.position - start.position))
    assert script.end_t == pytest.approx(dist / 0.1 + 0.3)
    mid = script.setpoint(0.5 * dist / 0.1)
    np.testing.assert_allclose(mid.position, 0.5 * (start.position + home.position))
    assert script.next_change(0.1) == 0.1  # ramping: the set-point moves every cycle
    assert script.setpoint(script.end_t) == home


def test_waypoints_are_checked():
    start = RacketSetpoint(np.zeros(3))
    with pytest.raises(ValueError, match="bad waypoint"):
        step_script("x", start, 0.0, 0.01, 1, hold_s=-1.0)
    with pytest.raises(ValueError, match="bad waypoint"):
        home_script(start, start, 0.0, speed_m_s=0.0)
    assert Waypoint(start, 0.1).speed_m_s is None


# -- a frame counter inside the image ---------------------------------------------------------
@pytest.mark.parametrize("quality", [50, 80, 95])
def test_the_embedded_counter_survives_jpeg(quality):
    rng = np.random.default_rng(quality)
    for counter in (0, 1, 4096, 2**31 + 5, 2**32 - 1):
        image = rng.normal(20, 3, (480, 640)).clip(0, 255).astype(np.uint8)
        ok, jpeg = cv2.imencode(
            ".jpg", embed_counter(image, counter), [cv2.IMWRITE_JPEG_QUALITY, quality]
        )
        assert ok and read_counter(cv2.imdecode(jpeg, cv2.IMREAD_GRAYSCALE)) == counter
        assert read_counter(image) is None  # no strip, no counter


def test_the_trigger_clock_stamps_late_frames_on_their_grid():
    clock = TriggerClock(1 / 60)
    rng = np.random.default_rng(0)
    t_trigger = 10.0 + np.arange(300) / 60
    delays = 0.002 + rng.exponential(0.02, 300)  # a busy reader: up to 100 ms late
    stamps = [
        clock.trigger_time(k, t + d) for k, (t, d) in enumerate(zip(t_trigger, delays, strict=True))
    ]
    err = np.array(stamps[60:]) - t_trigger[60:]
    assert np.all(np.abs(err - 0.002) < 1e-3)


# -- network cameras: the twin's MJPEG streams through the OpenCV pair --------------------------
@pytest.fixture
def streams():
    s = Settings()
    throw = Throw(np.array([2.5, 0.0, 1.4]), np.array([-3.0, 0.0, 2.5]), np.zeros(3))
    t0 = time.monotonic()

    def ball_at(t):
        dt = t - t0
        p = throw.position + throw.velocity * dt + np.array([0, 0, -4.905 * dt * dt])
        return np.array([*p, *throw.velocity, 0, 0, 0]) if p[2] > 0.3 else None

    pair = SimulatedCameraPair(s, np.random.default_rng(0), ball_at=ball_at)
    server = MjpegCameraServer(pair)
    pair.start()
    server.start()
    yield s, server
    server.stop()
    pair.stop()


def test_network_cameras_pair_by_their_counters(streams):
    s, server = streams
    rig = s.camera_rig.model_copy(
        update={"source": "opencv", "devices": server.urls(), "embedded_counter": True}
    )
    cams = OpenCvCameraPair(rig.devices, rig=rig)
    cams.start()
    try:
        frames = [f for f in (cams.read(1.0) for _ in range(30)) if f is not None]
        assert len(frames) >= 20
        for f in frames:
            assert f.counters[0] == f.counters[1]  # the same trigger, by its counter
            assert f.left.shape == (480, 640) and f.left[:8, :320].max() == 0  # strip blanked
        periods = np.diff([f.t_trigger for f in frames]) / (1 / 60)
        assert np.allclose(periods, np.round(periods), atol=0.1)  # on the trigger grid
        server.unplug()
        assert _wait(lambda: cams.stats.problem is not None, 5.0)
        server.plug()
        assert _wait(lambda: cams.stats.problem is None and cams.read(0.5) is not None, 10.0)
    finally:
        cams.stop()
    assert not [t for t in threading.enumerate() if t.name.startswith("opencv-camera")]


def test_a_stream_that_stalls_for_a_moment_is_ridden_out_not_reopened(streams, caplog):
    """A network camera's stream that stops for 0.4 s (a busy camera server, a switch) goes
    on where it was: reading it again is no reconnect (a reconnect, with its back-off and the
    first frame's wait, made a short stall a silence longer than the watchdog's limit)."""
    s, server = streams
    rig = s.camera_rig.model_copy(update={"source": "opencv", "devices": server.urls()})
    cams = OpenCvCameraPair(rig.devices, rig=rig)
    pair = server.pair

    class Stalled:
        def read(self, timeout_s):
            time.sleep(timeout_s)
            return None

    cams.start()
    try:
        assert _wait(lambda: cams.read(0.5) is not None)
        caplog.set_level("WARNING", logger="hardware.cameras._opencv")
        server.pair = Stalled()  # the encoder gets no frame: both streams stop
        time.sleep(0.4)
        server.pair = pair
        t_back = time.monotonic()
        assert _wait(lambda: cams.read(0.05) is not None, 5.0)
        back_s = time.monotonic() - t_back
        assert "reopening" not in caplog.text, caplog.text
        assert cams.stats.problem is None
        assert back_s < 1.0  # the next frame, not a reconnect's back-off
    finally:
        cams.stop()


def test_a_camera_that_cannot_be_opened_names_its_setting():
    rig = Settings().camera_rig.model_copy(
        update={"source": "opencv", "devices": ("http://127.0.0.1:9/left.mjpg", "/dev/video99")}
    )
    with pytest.raises(Exception, match=r"camera_rig.devices\[0\].*OpenCV cannot open it"):
        OpenCvCameraPair(rig.devices, rig=rig).start()


# -- the real rig with the robot link alone (camera_rig.source = "none") ---------------------------
def _real_settings(**extra) -> Settings:
    return load_settings(
        None,
        {
            "robot.controller": "kuka",
            "camera_rig.source": "none",
            "robot.rsi.listen_port": 0,
            "robot.rsi.peer": "127.0.0.1",
            "recordings.enabled": False,
            "safety.watchdog_s": 1.0,
            **extra,
        },
    )


@pytest.fixture
def commissioning():
    """The real-rig runtime; a simulated KR C2 as an outside UDP client (the robot)."""
    rt = Runtime(_real_settings())
    rt.start()
    robot = SimKukaController(Settings(), np.random.default_rng(1))
    robot.start(rt.link.address)
    yield rt, robot
    robot.stop()
    rt.stop()


def test_the_real_rig_knows_the_robot_from_its_datagrams(commissioning):
    rt, robot = commissioning
    assert rt.sim is None and rt.cameras is None
    assert _wait(lambda: rt.robot is not None and rt.state().robot_pose is not None)
    s = rt.state()
    assert s.rig == "real" and s.ball_truth is None
    np.testing.assert_allclose(s.robot_pose[:3], Settings().work_zone.home_m, atol=1e-4)
    np.testing.assert_allclose(s.joints, robot.joints, atol=1e-5)
    assert _wait(lambda: any("no cameras" in b for b in rt.state().arm_blockers))
    with pytest.raises(TransitionRefused, match="no cameras"):
        rt.arm()
    with pytest.raises(SimulatorOnly, match="only on the simulated rig"):
        rt.throw()
    with pytest.raises(SimulatorOnly):
        rt.inject_fault("desync")


def test_the_move_test_moves_the_robot_and_measures_it(commissioning):
    rt, robot = commissioning
    assert _wait(lambda: rt.robot is not None)
    result = rt.move_test(0.01)
    assert rt.state().mode is Mode.DISARMED
    assert result["returned"] and abs(result["reached_m"] - 0.01) < 2e-3
    # the simulated arm's dead time is 40 ± 5 ms (later replies on a busy machine add to it)
    assert 0.025 < result["dead_time_s"] < 0.3 and result["samples"] > 50
    with pytest.raises(ValueError, match="2–50 mm"):
        rt.move_test(0.2)


def test_home_brings_the_racket_back_and_a_disarm_stops_a_move(commissioning):
    rt, robot = commissioning
    assert _wait(lambda: rt.robot is not None)
    rt.move_test(0.02)
    rt.home()
    assert rt.state().mode is Mode.COMMISSIONING
    with pytest.raises(TransitionRefused, match="the home is running"):
        rt.home()
    rt.disarm()
    assert rt.state().mode is Mode.DISARMED


def test_an_unpinned_robot_link_on_the_real_rig_moves_nothing():
    rt = Runtime(_real_settings(**{"robot.rsi.peer": None}))
    rt.start()
    robot = SimKukaController(Settings(), np.random.default_rng(1))
    try:
        robot.start(rt.link.address)
        assert _wait(lambda: rt.robot is not None)
        with pytest.raises(TransitionRefused, match=r"robot.rsi.peer is not set.*127\.0\.0\.1"):
            rt.home()
        assert any("robot.rsi.peer" in b for b in rt.state().arm_blockers)
    finally:
        robot.stop()
        rt.stop()


def test_a_silent_controller_is_named_and_moves_are_refused():
    rt = Runtime(_real_settings())
    rt.start()
    try:
        with pytest.raises(TransitionRefused, match="waiting for the first RSI datagram"):
            rt.home()
        assert _wait(lambda: "waiting for the first datagram" in rt.state().rsi.status)
    finally:
        rt.stop()


def test_a_foreign_sender_faults_an_armed_move(commissioning):
    rt, robot = commissioning
    assert _wait(lambda: rt.robot is not None)
    rt.home()  # the robot moves: a foreign datagram now is a fault
    rob = build_rob(1, np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoofer:
        for _ in range(20):
            spoofer.sendto(rob, rt.link.address)
            time.sleep(0.002)
    assert _wait(lambda: rt.state().mode is Mode.FAULT, 3.0)
    assert "foreign RSI sender" in rt.state().mode_reason


def test_foreign_datagrams_while_standing_do_not_fault_the_move_that_follows(commissioning):
    """A restarted controller's first datagrams can be foreign (the responder has not taken
    its new session yet). Counted while the robot stood, they must not fault a move started
    before the loop looked at the count again: here one is counted as the move is set up,
    under the runtime's lock, where the loop cannot look."""
    rt, robot = commissioning
    assert _wait(lambda: rt.robot is not None)
    rob = build_rob(1, np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), 0)
    move_start = rt._move_start

    def foreign_datagram_then(*args):
        before = rt.link.foreign_count
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoofer:
            spoofer.sendto(rob, rt.link.address)
        assert _wait(lambda: rt.link.foreign_count > before)
        return move_start(*args)

    rt._move_start = foreign_datagram_then
    rt.home()
    time.sleep(0.2)  # several loop iterations, the robot moving home (it is there: briefly)
    assert [c.mode for c in rt.loop.mode_changes if c.mode is Mode.FAULT] == []
    assert rt.state().mode in (Mode.COMMISSIONING, Mode.DISARMED), rt.state().mode_reason


def test_a_missing_camera_is_one_line_naming_the_setting():
    rt = Runtime(
        _real_settings(
            **{
                "camera_rig.source": "opencv",
                "camera_rig.devices": ["/dev/video98", "/dev/video99"],
            }
        )
    )
    with pytest.raises(
        DeviceError, match=r"camera_rig.devices\[0\] = '/dev/video98'.*no such device"
    ):
        rt.start()
    assert not rt.running


def test_the_robot_camera_tour_finds_the_cameras_world_pose():
    """The simulated rig: its operator lays a ball on the racket; the tour's samples (pixels
    and the robot's RIst only) give back the world pose the left camera really has."""
    from app.calibration import RobotSamples, calibrate_robot_samples, current_calibration

    settings = load_settings(None, TOUR_SETTINGS)
    rt = Runtime(settings)
    rt.start()
    try:
        assert rt.wait_ready(10.0) == ()
        with pytest.raises(TransitionRefused, match="put a ball"):
            rt.robot_camera_tour(ball_placed=False)
        ticks = []  # the loop's ticks without a frame
        tick = rt.loop.tick
        rt.loop.tick = lambda t: ticks.append(t) or tick(t)
        cycles = rt.link.stats.cycles
        T, left, right = rt.robot_camera_tour(ball_placed=True, grid=(2, 2, 2))
        cycles = rt.link.stats.cycles - cycles
        assert rt.state().mode is Mode.DISARMED
    finally:
        rt.stop()
    # the ramps change the set-point continuously: recomputed every half RSI cycle, never
    # back to back (which took the GIL from the simulated devices: "robot silent")
    assert cycles > 100 and len(ticks) <= 3 * cycles, (len(ticks), cycles)
    assert len(T) == 8 and left.shape == right.shape == (8, 2)
    truth = current_calibration(settings)
    calib, summary = calibrate_robot_samples(truth, RobotSamples(T, left, right), 0.02)
    assert summary["robot"]["rms_m"] < 2e-3
    # where it matters, the work zone (corners and centre) is where the camera really sees
    # it; the camera's own position, 3.4 m away, is less certain along the lever arm
    z = settings.work_zone
    x0, y0, _ = z.home_m
    box = np.array(
        [
            [x0 + sx * z.half_extent_x_m, y0 + sy * z.half_extent_y_m, h, 1.0]
            for sx in (-1, 0, 1)
            for sy in (-1, 0, 1)
            for h in (z.z_min_m, z.z_max_m)
        ]
    )
    seen = np.linalg.solve(np.array(summary["T_world_left"]), box.T)
    real = np.linalg.solve(truth.rig.left.T_world_cam, box.T)
    assert np.abs(seen - real).max() < 2.5e-3
    np.testing.assert_allclose(
        np.array(summary["T_world_left"]), truth.rig.left.T_world_cam, atol=1.5e-2
    )


def test_the_example_real_rig_settings_load():
    s = load_settings(Path(__file__).parent.parent / "examples" / "real_rig.toml")
    assert s.rig == "real" and s.robot.controller == "kuka" and s.camera_rig.trigger == "hardware"
