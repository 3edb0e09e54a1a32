import json
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from pydantic import ValidationError

from app.config import load_settings
from app.devices import DeviceError
from app.recording.channels import SCHEMAS
from app.recording.store import RecordingStore
from app.runtime import Runtime
from app.state import Mode, SystemState, TransitionRefused
from core.settings import Settings
from core.throws import Throw
from hardware.sim import FaultSpecError


def _settings(**overrides) -> Settings:
    # a free RSI port, no recording, no automatic throws; a watchdog that tolerates the
    # scheduling hiccups of a shared 2-core machine
    return load_settings(
        None,
        {
            "sim.auto_throw": False,
            "robot.rsi.listen_port": 0,
            "recordings.enabled": False,
            "safety.watchdog_s": 2.0,
            **overrides,
        },
    )


def _started(rt: Runtime) -> Runtime:
    rt.start()
    assert rt.wait_ready(10.0) == ()
    return rt


@pytest.fixture
def runtime():
    rt = _started(Runtime(_settings()))
    yield rt
    rt.stop()


def _wait(pred, timeout=3.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_arm_refused_before_start():
    rt = Runtime(_settings())
    with pytest.raises(TransitionRefused, match="not running"):
        rt.arm()


def test_transitions_allowed_and_refused(runtime):
    assert runtime.state().mode is Mode.DISARMED
    with pytest.raises(TransitionRefused, match="reset only"):
        runtime.reset()
    runtime.disarm()  # no-op when disarmed
    runtime.arm()
    assert runtime.mode in (Mode.ARMED, Mode.WAITING)
    with pytest.raises(TransitionRefused, match="already armed"):
        runtime.arm()
    runtime.disarm()
    assert runtime.state().mode is Mode.DISARMED
    runtime.arm()
    runtime.estop()
    assert runtime.state().mode is Mode.ESTOPPED
    runtime.estop()  # e-stop always works, also when e-stopped
    for refused in (runtime.arm, runtime.disarm):
        with pytest.raises(TransitionRefused, match="reset"):
            refused()
    runtime.reset()
    assert runtime.state().mode is Mode.DISARMED
    runtime.estop()  # from disarmed too
    assert runtime.mode is Mode.ESTOPPED


def test_params_round_trip_and_applied_between_frames(runtime):
    p = runtime.params
    assert p.t0_s == runtime.settings.controller.t0_s
    new = p.model_copy(update={"pid_kp": 1.25, "target_x_m": 0.55, "predictor": "linear"})
    runtime.set_params(new)
    assert runtime.params == new
    assert _wait(lambda: runtime.settings.controller.pid_kp == 1.25)
    assert runtime.settings.controller.target_m == (0.55, 0.0)
    assert runtime.settings.predictor.kind == "linear"
    with pytest.raises(ValidationError, match="pid_kp"):
        p.model_validate(p.model_dump() | {"pid_kp": 99.0})


def test_throw_flies_in_the_published_state(runtime):
    throw = Throw(np.array([1.5, 0.0, 1.2]), np.array([-1.5, 0.0, 2.0]), np.zeros(3))
    runtime.throw(throw)
    assert _wait(lambda: runtime.state().ball_truth is not None)
    s0: SystemState = runtime.state()
    assert _wait(lambda: runtime.state().t > s0.t + 0.05)
    s1 = runtime.state()
    assert s1.ball_truth[0] < s0.ball_truth[0]  # moving along -x


def test_metrics_count_and_name_only_the_throws_since_their_reset(runtime):
    """``/api/metrics``' throws (what ``juggler bench --section live`` reports) are those of
    the measurement: a ball lost before the reset is neither counted nor named."""
    log = runtime.loop.throws
    now = runtime.now()
    log.thrown(1, now - 2.0)
    log.started(1, now - 1.9)
    log.ended(1, now - 1.0, "lost: ball not seen", lost=True)
    runtime.reset_metrics()
    t0 = runtime.now()
    log.thrown(2, t0 + 0.1)
    log.started(2, t0 + 0.1)
    log.bounced(2, 3)
    log.ended(2, t0 + 0.5, "lost: ball fell past the racket", lost=True)
    log.thrown(3, t0 + 0.6)  # still in the air
    throws = runtime.metrics_snapshot()["throws"]
    assert throws == {
        "total": 2,
        "caught": 1,
        "lost": 1,
        "bounces": 3,
        "ended": ["lost: ball fell past the racket"],
    }


def test_inject_fault_validates_and_is_listed(runtime):
    runtime.inject_fault("drop:0.01")
    runtime.inject_fault("udp-loss:0.02,deadtime-jitter:0.005")
    assert _wait(lambda: "udp-loss:0.02" in runtime.state().faults)
    assert "drop:0.01" in runtime.state().faults
    with pytest.raises(FaultSpecError, match="unknown fault 'bogus'"):
        runtime.inject_fault("bogus")
    with pytest.raises(FaultSpecError, match="within"):
        runtime.inject_fault("drop:2")


def test_throw_and_commands_refused_before_start():
    rt = Runtime(_settings())
    with pytest.raises(TransitionRefused, match="not running"):
        rt.throw()


def _udp_sockets() -> set[str]:
    import os

    out = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:"):
            out.add(target)
    return out


def test_live_juggle_then_stop_leaves_no_thread_or_socket(no_rig_reuse):
    """The whole live rig: arm, throw, the ball is caught and bounced; then every thread,
    socket and the simulated rig's process are gone."""
    before = {t.ident for t in threading.enumerate()}
    sockets_before = _udp_sockets()
    rt = Runtime(_settings(**{"controller.apex_height_m": 0.5}))
    _started(rt)
    rig_process = rt.sim._child.proc
    try:
        rt.arm()
        assert _wait(lambda: rt.state().mode is Mode.WAITING)
        assert rt.state().rsi.connected or _wait(lambda: rt.state().rsi.cycles > 0)
        rt.throw()  # a seeded human throw
        assert _wait(lambda: rt.state().mode is Mode.TRACKING, timeout=3.0)
        assert _wait(lambda: rt.sim.snapshot().racket_hits >= 1, timeout=4.0), rt.loop.mode_changes
        st = rt.state()
        assert st.ball is not None or st.mode is not Mode.TRACKING
        assert {"vision_p50", "predict_p50", "frame_p50"} <= set(st.latency_ms)
        assert st.racket_pose.shape == (4, 4) and st.joints.shape == (6,)
    finally:
        rt.stop()
    assert rt.state().mode is Mode.DISARMED
    leftover = [t for t in threading.enumerate() if t.ident not in before and t.is_alive()]
    assert not leftover, leftover
    assert _udp_sockets() <= sockets_before
    assert rig_process.poll() is not None  # exited and reaped


def test_busy_rsi_port_is_a_clear_error_and_leaves_nothing_running():
    import socket

    before = {t.ident for t in threading.enumerate()}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        rt = Runtime(_settings(**{"robot.rsi.listen_port": port}))
        with pytest.raises(DeviceError, match=f"cannot listen on 127.0.0.1:{port}.*listen_port"):
            rt.start()
    assert not rt.running
    leftover = [t for t in threading.enumerate() if t.ident not in before and t.is_alive()]
    assert not leftover, leftover


def test_estop_stops_the_robot_and_reset_rearms_the_link():
    rt = _started(Runtime(_settings()))
    try:
        rt.arm()
        assert _wait(lambda: rt.state().mode is Mode.WAITING)
        rt.estop("test e-stop")
        assert rt.state().mode is Mode.ESTOPPED
        assert _wait(lambda: not rt.sim.robot_stats.running)  # the Error: EStr reached the robot
        assert "Error: test e-stop" in rt.sim.robot_stats.stop_reason
        with pytest.raises(TransitionRefused, match="reset first"):
            rt.arm()
        rt.reset()
        assert rt.state().mode is Mode.DISARMED
        # at once after the reset: the stopped session's last cycles are no link up (armed
        # on them, the restarted controller's first datagrams were foreign: a fault)
        try:
            rt.arm()
        except TransitionRefused as exc:
            assert "RSI stopped on the e-stop" in str(exc)
        # the operator restarts RSI (the simulated rig's reset did)
        assert _wait(lambda: rt.sim.robot_stats.running, timeout=5.0)
        assert rt.wait_ready(5.0) == () or rt.loop.armed
        if not rt.loop.armed:
            rt.arm()
        assert _wait(lambda: rt.state().mode is Mode.WAITING), rt.loop.mode_changes[-4:]
        assert _wait(lambda: rt.state().rsi.status == "up"), rt.state().rsi.status
    finally:
        rt.stop()


def _conforms(schema: dict, value) -> bool:
    """``value`` against the subset of JSON Schema the recorder's schemas use."""
    if "anyOf" in schema:
        return any(_conforms(s, value) for s in schema["anyOf"])
    if "enum" in schema and value not in schema["enum"]:
        return False
    kind = schema.get("type")
    if kind == "object":
        return (
            isinstance(value, dict)
            and set(schema.get("required", ())) <= value.keys()
            and all(_conforms(schema["properties"][k], v) for k, v in value.items())
        )
    if kind == "array":
        return (
            isinstance(value, list)
            and schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", len(value))
            and all(_conforms(schema.get("items", {}), v) for v in value)
        )
    checks = {
        "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
        "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
        "boolean": lambda v: isinstance(v, bool),
        "string": lambda v: isinstance(v, str),
        "null": lambda v: v is None,
    }
    return kind is None or checks[kind](value)


@pytest.mark.parametrize(("responder", "cycle_ms"), [("thread", 12), ("process", 4)])
def test_a_live_run_records_every_rsi_cycle_and_the_racket_tf(tmp_path, responder, cycle_ms):
    """The live rig's recording has one schema-valid /rsi message per RSI cycle answered
    while armed, and the racket's /tf derived from each."""
    rt = Runtime(
        _settings(
            **{
                "recordings.enabled": True,
                "recordings.dir": str(tmp_path),
                "robot.rsi.responder": responder,
                "robot.rsi.cycle_ms": cycle_ms,
                "robot.rsi.realtime_priority": None,
                "controller.apex_height_m": 0.5,
            }
        )
    )
    _started(rt)
    try:
        rt.arm()
        assert _wait(lambda: rt.state().mode is Mode.WAITING)
        time.sleep(0.3)
        rt.throw()  # a seeded human throw: the racket moves to meet it
        _wait(lambda: rt.sim.snapshot().racket_hits >= 1, timeout=4.0)
        rt.disarm()
        stats = rt.recorder.stats
        overruns = rt.sim.robot_stats.overruns
    finally:
        rt.stop()
    assert stats.invalid == stats.dropped == stats.rejected == 0, stats.last_invalid
    (info,) = RecordingStore(tmp_path).list()
    with open(RecordingStore(tmp_path).path(info.id), "rb") as f:
        msgs = [
            (c.topic, s.name, m.log_time, json.loads(m.data))
            for s, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]
    rsi = [(t, p) for topic, _, t, p in msgs if topic == "/rsi"]
    tfs = [(t, p) for topic, _, t, p in msgs if topic == "/tf"]
    modes = [t for topic, _, t, _ in msgs if topic == "/mode"]
    assert {name for topic, name, _, _ in msgs if topic == "/rsi"} == {"juggler.RsiCycle"}
    schema = SCHEMAS["juggler.RsiCycle"]
    assert all(_conforms(schema, p) for _, p in rsi)
    assert all(set(p) == set(schema["required"]) for _, p in rsi)

    # every cycle answered while armed, once, in order, on the run's clock
    ipoc = np.array([p["ipoc"] for _, p in rsi])
    assert np.all(np.diff(ipoc) > 0) and np.all(np.diff(ipoc) % cycle_ms == 0)
    # the IPOC steps over ticks the simulated controller's thread overslept (a busy machine),
    # as a real controller's over lost datagrams: those were never sent, so never answered
    span = (ipoc[-1] - ipoc[0]) // cycle_ms + 1
    assert len(rsi) >= 0.9 * (span - overruns) and len(rsi) * cycle_ms * 1e-3 > 0.4
    log_s = np.array([t for t, _ in rsi]) / 1e9
    assert modes[0] / 1e9 - 0.1 <= log_s[0] and log_s[-1] <= modes[-1] / 1e9 + 0.1
    assert np.all(np.diff(log_s) > 0)
    assert np.all([p["reply_us"] >= 0.0 and p["delay"] >= 0 for _, p in rsi])
    rist = np.array([p["rist"] for _, p in rsi])
    np.testing.assert_allclose(rist[0, :3], rt.settings.work_zone.home_m, atol=5e-3)
    rkorr = np.array([p["rkorr"] for _, p in rsi])
    assert np.ptp(rkorr[:, 2]) > 0.01  # the racket was commanded to move, and the RIst followed
    assert np.ptp(rist[:, 2]) > 0.01

    # the racket frame, one transform per RSI cycle, at its time, from its RIst
    assert len(tfs) == len(rsi)
    for (t_tf, tf), (t_rsi, p) in zip(tfs, rsi, strict=True):
        assert t_tf == t_rsi
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "racket")
        assert [tf["translation"][k] for k in "xyz"] == p["rist"][:3]


def test_a_camera_stall_while_armed_is_a_fault_with_its_reason(runtime):
    runtime.arm()
    assert _wait(lambda: runtime.state().mode is Mode.WAITING)
    runtime.inject_fault("stall:3.0")
    assert _wait(lambda: runtime.state().mode is Mode.FAULT, timeout=6.0)
    s = runtime.state()
    assert "watchdog: camera silent" in s.mode_reason and s.mode_reason in s.faults
    assert runtime.loop.watchdog_trips == 1
    with pytest.raises(TransitionRefused, match="reset first"):
        runtime.arm()
    runtime.reset()
    assert runtime.state().mode is Mode.DISARMED


def test_reset_after_an_axis_limit_stop_brings_the_arm_back_inside_and_ready():
    """Issue 14 item 7: the controller halted on an axis limit (the arm braked there) while
    armed is a FAULT with the reason; a reset restarts RSI with the arm jogged home first, so
    the rig is ready to arm again (on the real rig the operator jogs it and restarts RSI)."""
    from tests.conftest import make_ready

    s = load_settings(
        None,
        {"robot.rsi.listen_port": 0, "recordings.enabled": False, "safety.watchdog_s": 0.5},
    )
    rt = Runtime(s)
    rt.start()
    try:
        make_ready(rt)
        rt.arm()
        # what the controller does when an axis reaches its software limit
        rt.sim.halt_robot("axis limit: A3 at its software limit", np.array([0.0, 0.0, -0.2]))
        deadline = time.monotonic() + 10.0
        while rt.state().mode is not Mode.FAULT and time.monotonic() < deadline:
            time.sleep(0.02)
        assert rt.state().mode is Mode.FAULT, rt.state().mode_reason
        assert "robot silent" in rt.state().mode_reason
        with pytest.raises(TransitionRefused, match="reset first"):
            rt.arm()
        rt.reset()
        make_ready(rt)  # the link is up again and the racket stands at home: arming works
        np.testing.assert_allclose(rt.state().robot_pose[:3], s.work_zone.home_m, atol=0.03)
        rt.arm()
        assert rt.state().mode in (Mode.ARMED, Mode.WAITING)
        assert rt.sim.robot_stats.running
    finally:
        rt.stop()
