import errno
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from core.faults import FaultPlan
from core.safety import RacketSetpoint
from core.settings import Settings
from hardware.rsi import (
    InProcessTransport,
    RsiCycle,
    RsiResponder,
    RsiResponderProcess,
    UdpTransport,
    build_rob,
    build_sen,
    parse_rob,
    parse_sen,
    pose_to_mm_deg,
)
from hardware.sim import SimKukaController

from .test_rsi_codec import SPEC_ROB


def _settings(
    cycle_ms: int = 12,
    mode: str = "absolute",
    timeout_cycles: int = 1000,
    correction: str = "cartesian",
    **more,
) -> Settings:
    s = Settings()
    rsi = s.robot.rsi.model_copy(
        update={
            "cycle_ms": cycle_ms,
            "correction_mode": mode,
            "timeout_cycles": timeout_cycles,
            "listen_port": 0,
            "correction": correction,
            **more,
        }
    )
    return s.model_copy(update={"robot": s.robot.model_copy(update={"rsi": rsi})})


HOME = np.array(Settings().work_zone.home_m)


def _batch(settings, faults=None, encode=True):
    ctrl = SimKukaController(settings, np.random.default_rng(0), faults)
    link = InProcessTransport(encode=encode)
    resp = RsiResponder(settings, link)
    resp.start()
    return ctrl, link, resp


def _run(ctrl, link, t0, seconds, cycle_s):
    k0 = int(round(t0 / cycle_s))
    for k in range(k0, k0 + int(round(seconds / cycle_s))):
        link.exchange(ctrl, k * cycle_s)
    return (k0 + int(round(seconds / cycle_s))) * cycle_s


@pytest.mark.parametrize("correction", ["cartesian", "joint"])
@pytest.mark.parametrize("mode", ["absolute", "relative"])
@pytest.mark.parametrize("faults", [None, FaultPlan(udp_loss=0.2)])
def test_batch_link_reaches_the_published_setpoint(correction, mode, faults):
    s = _settings(mode=mode, correction=correction)
    ctrl, link, resp = _batch(s, faults)
    target = RacketSetpoint(HOME + [0.05, -0.03, 0.08], 0.1, -0.05)  # joints solved by publish
    t = _run(ctrl, link, 0.0, 0.1, 0.012)
    resp.publish(target)
    _run(ctrl, link, t, 1.0, 0.012)
    pose = ctrl.racket_pose_at(t + 1.0)
    np.testing.assert_allclose(pose[:3, 3], target.position, atol=2e-4)
    np.testing.assert_allclose(
        RacketSetpoint.from_pose(pose).as_array()[3:], [0.1, -0.05], atol=1e-3
    )
    st = resp.stats
    np.testing.assert_allclose(st.last_actual[:3], target.position, atol=2e-4)
    assert st.malformed == 0 and st.sessions == 1
    if faults:  # lost replies count as late on the robot; relative mode heals through RSol
        assert ctrl.stats.delay > 10 and ctrl.stats.lost_replies > 10
    assert ctrl.stats.running
    # every reply was either accepted in time or eaten by the fault
    assert ctrl.stats.accepted + ctrl.stats.lost_replies == ctrl.stats.cycles


def test_motion_respects_speed_and_acceleration_after_the_dead_time():
    s = _settings(cycle_ms=4)
    ctrl, link, resp = _batch(s)
    t = _run(ctrl, link, 0.0, 0.1, 0.004)
    resp.publish(RacketSetpoint(HOME + [0.2, 0.0, 0.0]))
    link.exchange(ctrl, t)
    t_cmd = t
    ts = np.arange(t, t + 0.6, 0.001)
    p = np.array([ctrl.racket_pose_at(x)[:3, 3] for x in ts])
    v = np.diff(p, axis=0) / 0.001
    speed = np.linalg.norm(v, axis=1)
    onset = ts[np.argmax(np.linalg.norm(p - p[0], axis=1) > 1e-6)]
    d = s.robot.dead_time_s
    assert (
        d - s.robot.dead_time_jitter_s - 1e-3
        <= onset - t_cmd
        <= d + s.robot.dead_time_jitter_s + 1e-3
    )
    assert speed.max() <= s.robot.max_speed_m_s * 1.08  # per-command speed scatter of 2 %
    assert speed.max() > 0.9 * s.robot.max_speed_m_s
    accel = np.abs(np.diff(speed)) / 0.001
    assert accel.max() <= s.robot.max_accel_m_s2 * 1.05
    np.testing.assert_allclose(ctrl.racket_velocity_at(ts[-1]), 0.0, atol=1e-3)


def test_controller_stops_with_rsitimeout_when_replies_stop_and_needs_a_restart():
    s = _settings(timeout_cycles=10)
    ctrl = SimKukaController(s, np.random.default_rng(1))
    ipocs = []
    for k in range(9):
        data = ctrl.step(k * 0.012)
        ipocs.append(parse_rob(data).ipoc)
    assert np.all(np.diff(ipocs) == 12)  # IPOC rises by the cycle in ms
    assert parse_rob(ctrl.step(0.108)).delay == 9
    assert ctrl.step(0.120) is None  # the 10th missing reply in a row
    assert not ctrl.stats.running and ctrl.stats.stop_reason.startswith("RSITimeout")
    assert ctrl.step(0.132) is None
    ctrl.restart()
    data = ctrl.step(0.5)
    assert data is not None and parse_rob(data).delay == 0


def test_late_reply_counts_and_is_not_applied():
    s = _settings()
    ctrl = SimKukaController(s, np.random.default_rng(1))
    f = parse_rob(ctrl.step(0.0))
    ctrl.receive(build_sen(f.ipoc, np.array([10.0, 0, 0, 0, 0, 0]), "ImFree"), 0.013)
    assert ctrl.stats.stale_replies == 1
    assert parse_rob(ctrl.step(0.012)).delay == 1
    f = parse_rob(ctrl.step(0.024))
    ctrl.receive(build_sen(f.ipoc, np.zeros(6), "WrongType"), 0.025)
    assert ctrl.stats.bad_replies == 1


def test_estop_estr_stops_the_robot():
    s = _settings()
    ctrl, link, resp = _batch(s)
    t = _run(ctrl, link, 0.0, 0.05, 0.012)
    resp.estop("operator pressed e-stop")
    reply = link.exchange(ctrl, t)
    assert parse_sen(reply).estr == "Error: operator pressed e-stop"
    assert not ctrl.stats.running and "operator pressed e-stop" in ctrl.stats.stop_reason
    assert link.exchange(ctrl, t + 0.012) is None


def test_total_correction_beyond_the_limit_stops_the_robot():
    s = _settings()
    ctrl = SimKukaController(s, np.random.default_rng(1))
    f = parse_rob(ctrl.step(0.0))
    ctrl.receive(build_sen(f.ipoc, np.array([401.0, 0, 0, 0, 0, 0]), "ImFree"), 0.001)
    assert not ctrl.stats.running and ctrl.stats.stop_reason.startswith("correction limit")


def test_responder_clamps_to_the_correction_limit():
    s = _settings()
    ctrl, link, resp = _batch(s)
    link.exchange(ctrl, 0.0)
    resp.publish(RacketSetpoint(HOME + [0.5, 0, 0]))  # 500 mm beyond the 400 mm limit
    reply = parse_sen(link.exchange(ctrl, 0.012))
    assert pose_to_mm_deg(reply.correction)[0] < 400.0 and resp.stats.clamped == 1
    assert ctrl.stats.running


def _threads(prefix: str) -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith(prefix)]


def _udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _at(resp, target: RacketSetpoint, tol: float = 5e-4) -> bool:
    actual = resp.stats.last_actual
    return actual is not None and bool(np.allclose(actual[:3], target.position, atol=tol))


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not pred():
        time.sleep(0.01)
    return pred()


def test_live_udp_link_survives_malformed_and_foreign_input():
    s = _settings(cycle_ms=4)
    resp = RsiResponder(s)
    resp.start()
    ctrl = SimKukaController(s, np.random.default_rng(2))
    ctrl.start(resp.address)
    try:
        resp.publish(RacketSetpoint(HOME + [0.0, 0.0, 0.03]))
        assert _wait(lambda: resp.stats.cycles > 5)
        garbage = [b"", b"<Rob", b"\xff" * 100, b"<!DOCTYPE x><Rob/>", b"<Rob><IPOC>x</IPOC></Rob>"]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
            other.settimeout(0.0)
            for i in range(100):  # mixed into the robot's own stream, and from another socket
                ctrl.send_raw(garbage[i % len(garbage)], resp.address)
                other.sendto(garbage[i % len(garbage)], resp.address)
                other.sendto(SPEC_ROB, resp.address)  # valid, but not the session's
                time.sleep(0.003)
            assert _wait(lambda: resp.foreign_count == 200)
            with pytest.raises(BlockingIOError):
                other.recv(4096)  # never answered
        assert _wait(lambda: abs(resp.stats.last_actual[2] - (HOME[2] + 0.03)) < 1e-3)
        assert ctrl.stats.running
        ctrl.stop()
        sent = ctrl.stats.cycles + 100

        # every datagram of the robot was answered, refused as malformed, or superseded by
        # a newer one that arrived before it was answered
        def accounted() -> int:
            st = resp.stats
            return st.cycles + st.malformed + st.skipped

        assert _wait(lambda: accounted() == sent)
        st = resp.stats
        assert st.malformed > 0 and st.sessions == 1 and st.internal_errors == 0
    finally:
        ctrl.stop()
        resp.stop()


def test_controller_times_out_when_the_responder_stalls_and_the_port_is_freed():
    s = _settings(cycle_ms=4, timeout_cycles=25)
    resp = RsiResponder(s)
    resp.start()
    port = resp.address[1]
    ctrl = SimKukaController(s, np.random.default_rng(2))
    ctrl.start(resp.address)
    try:
        assert _wait(lambda: resp.stats.cycles > 5)
        resp.stop()  # no more replies → RSITimeout after 25 cycles (100 ms)
        assert _wait(lambda: not ctrl.stats.running, timeout=2.0)
        assert ctrl.stats.stop_reason.startswith("RSITimeout")
    finally:
        ctrl.stop()
        resp.stop()
    assert not _threads("rsi-responder") and not _threads("sim-kuka")
    assert _udp_port_free(port)


def _robot_socket() -> socket.socket:
    robot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    robot.bind(("127.0.0.1", 0))
    robot.settimeout(2.0)
    return robot


def test_responder_answers_the_spec_message_and_a_new_session_after_the_timeout():
    resp = RsiResponder(_settings(timeout_cycles=4))  # Timeout: 4 × 12 ms
    resp.start()
    try:
        with _robot_socket() as first, _robot_socket() as second:
            first.sendto(SPEC_ROB, resp.address)
            reply, addr = first.recvfrom(4096)
            assert addr == resp.address and reply.startswith(b'<Sen Type="ImFree">')
            sen = parse_sen(reply)
            assert sen.ipoc == 4208374162 and np.all(sen.correction == 0.0) and sen.axes is None
            second.sendto(SPEC_ROB, resp.address)  # the session is live: foreign
            assert _wait(lambda: resp.foreign_count == 1)
            time.sleep(0.06)  # silent for longer than the controller's Timeout (48 ms)
            second.sendto(SPEC_ROB, resp.address)  # an RSI restart comes from a new port
            assert parse_sen(second.recvfrom(4096)[0]).ipoc == 4208374162
            st = resp.stats
            assert (st.sessions, st.cycles, st.foreign) == (2, 2, 1)
            assert st.peer == second.getsockname() and st.listening == resp.address
    finally:
        resp.stop()


def _play_robot(address, cycle_ms: int, n: int, seed: int = 0):
    """Be the robot for ``n`` cycles: send a ``<Rob>`` (RIst and RSol drifting from HOME),
    wait for its reply. Returns ``[(RIst sent, parsed reply)]`` in order."""
    rng = np.random.default_rng(seed)
    start = np.array([*HOME, 0.0, 0.1, -0.05])
    out = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as robot:
        robot.bind(("127.0.0.1", 0))
        robot.settimeout(2.0)
        for k in range(n):
            drift = np.concatenate([rng.normal(0.0, 2e-3, 3), rng.normal(0.0, 5e-3, 3)])
            actual, commanded = start + drift, start + 0.5 * drift
            data = build_rob(1000 + k * cycle_ms, actual, commanded, np.zeros(6), np.zeros(6), k)
            robot.sendto(data, address)
            reply, _ = robot.recvfrom(4096)
            out.append((parse_rob(data).actual, parse_sen(reply)))
    return out


def _check_cycles(cycles: list, exchanged: list, cycle_ms: int, t_before: float) -> None:
    """Each cycle handed out is the exchange as it went over the wire."""
    assert len(cycles) == len(exchanged)
    for k, (cycle, (rist, sen)) in enumerate(zip(cycles, exchanged, strict=True)):
        assert isinstance(cycle, RsiCycle)
        assert cycle.frame.ipoc == sen.ipoc == 1000 + k * cycle_ms
        assert cycle.frame.delay == k
        np.testing.assert_allclose(cycle.frame.actual, rist, rtol=0, atol=1e-12)
        np.testing.assert_allclose(cycle.frame.joints, 0.0, atol=1e-12)  # AIPos, both responders
        # the correction the reply carried (on the wire to 1e-4 mm / deg)
        np.testing.assert_allclose(cycle.correction, sen.correction, rtol=0, atol=1e-6)
        assert 0.0 <= cycle.reply_us < 2e6 and isinstance(cycle.late, bool)
        assert cycle.late == (cycle.reply_us > cycle_ms * 1e3)
        assert t_before <= cycle.t <= time.monotonic()
    assert np.abs(np.array([c.correction for c in cycles])[:, :3]).max() > 0.01  # it moves
    assert all(b.t >= a.t for a, b in zip(cycles, cycles[1:], strict=False))


@pytest.mark.parametrize("mode", ["absolute", "relative"])
def test_thread_responder_hands_out_each_cycle_with_the_correction_sent(mode):
    s = _settings(cycle_ms=4, mode=mode)
    resp = RsiResponder(s)
    feed = resp.subscribe()
    resp.start()
    try:
        resp.publish(RacketSetpoint(HOME + [0.02, -0.015, 0.03], 0.12, -0.04))
        t_before = time.monotonic()
        exchanged = _play_robot(resp.address, 4, 40)
        assert _wait(lambda: len(feed) == 40)  # handed out right after each reply left
        cycles = [feed.popleft() for _ in range(40)]
    finally:
        resp.stop()
    _check_cycles(cycles, exchanged, 4, t_before)
    assert max(c.reply_us for c in cycles) > 0.0  # measured, not a placeholder
    assert resp.stats.late_replies == sum(c.late for c in cycles)


@pytest.mark.parametrize("relative", [False, True])
def test_decoded_in_process_exchange_moves_the_robot_as_the_encoded_one(relative):
    """The batch default skips the XML both ways; the arm must move as over the codec (up to
    the wire's 1e-4 mm / deg rounding), with the same counters, e-stop included."""
    s = _settings(mode="relative" if relative else "absolute")
    runs = []
    for encode in (True, False):
        ctrl, link, resp = _batch(s, faults=FaultPlan(udp_loss=0.05), encode=encode)
        feed = resp.subscribe()
        poses = []
        for k in range(120):
            if k == 10:
                resp.publish(RacketSetpoint(HOME + [0.03, -0.02, 0.04], 0.1, -0.05))
            if k == 60:
                resp.publish(RacketSetpoint(HOME + [-0.02, 0.01, 0.0]))
            if k == 110:
                resp.estop("test e-stop")
            reply = link.exchange(ctrl, k * 0.012)
            assert reply is None or isinstance(reply, bytes) == encode
            poses.append(ctrl.racket_pose_at(k * 0.012)[:3, 3])
        runs.append((np.array(poses), ctrl.stats, len(feed), resp.stats.cycles))
    (p_enc, st_enc, n_enc, c_enc), (p_dec, st_dec, n_dec, c_dec) = runs
    np.testing.assert_allclose(p_dec, p_enc, rtol=0, atol=1e-6)
    assert np.ptp(p_enc[:, 2]) > 0.03  # it did move
    assert st_dec.lost_replies == st_enc.lost_replies > 0
    assert (st_dec.cycles, st_dec.delay, st_dec.stop_reason) == (
        st_enc.cycles,
        st_enc.delay,
        st_enc.stop_reason,
    )
    assert not st_dec.running and "test e-stop" in st_dec.stop_reason
    assert n_dec == n_enc == c_enc == c_dec


def test_in_process_handle_hands_out_the_cycle_at_once():
    s = _settings()
    ctrl, link, resp = _batch(s)
    feed = resp.subscribe()
    resp.publish(RacketSetpoint(HOME + [0.0, 0.0, 0.02]))
    for k in range(5):
        reply = parse_sen(link.exchange(ctrl, k * 0.012))
        cycle = feed.popleft()  # handed out by handle itself
        assert not feed and cycle.frame.ipoc == reply.ipoc and cycle.t == k * 0.012
        np.testing.assert_allclose(cycle.correction, reply.correction, rtol=0, atol=1e-6)
        assert (cycle.reply_us, cycle.late) == (0.0, False)  # synchronous: no latency
    assert resp.handle(b"<Rob", 1.0, ("in-process", 1)) is None and not feed  # malformed


def test_process_responder_ring_carries_the_correction_and_reply_latency():
    s = _settings(cycle_ms=4)
    resp = RsiResponderProcess(s, UdpTransport("127.0.0.1", 0), realtime_priority=None)
    resp.start()
    try:
        ring = resp.subscribe()
        resp.publish(RacketSetpoint(HOME + [0.02, -0.015, 0.03], 0.12, -0.04))
        time.sleep(0.05)  # the child takes the set-point before the first datagram
        t_before = time.monotonic()
        exchanged = _play_robot(resp.address, 4, 40)
        assert _wait(lambda: len(ring) == 40)
        cycles = [ring.popleft() for _ in range(40)]
        with pytest.raises(IndexError):
            ring.popleft()
        stats = resp.stats
    finally:
        resp.stop()
    _check_cycles(cycles, exchanged, 4, t_before)
    assert max(c.reply_us for c in cycles) > 0.0
    assert stats.late_replies == sum(c.late for c in cycles) and stats.cycles == 40
    np.testing.assert_allclose(stats.last_actual, exchanged[-1][0], atol=1e-12)


def test_process_responder_link_and_lifecycle():
    s = _settings(cycle_ms=4)
    resp = RsiResponderProcess(s, UdpTransport("127.0.0.1", 0))
    resp.start()
    pid, port = resp.pid, resp.address[1]
    ctrl = SimKukaController(s, np.random.default_rng(3))
    ctrl.start(resp.address)
    try:
        frames = resp.subscribe()
        target = RacketSetpoint(HOME + [0.02, 0.01, 0.04])
        resp.publish(target)
        assert _wait(
            lambda: (
                resp.stats.last_actual is not None
                and np.allclose(resp.stats.last_actual[:3], target.position, atol=5e-4)
            )
        )
        cycle = frames.popleft()
        assert isinstance(cycle, RsiCycle)
        assert cycle.frame.actual is not None and cycle.frame.ipoc > 0
        assert resp.stats.command_t is not None and resp.stats.cycles > 10
        resp.estop("test stop")
        assert _wait(lambda: not ctrl.stats.running)
        assert "test stop" in ctrl.stats.stop_reason
    finally:
        ctrl.stop()
        resp.stop()
    assert _udp_port_free(port)
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_stray_datagram_from_another_source_does_not_take_over_the_session():
    s = _settings()
    ctrl, link, resp = _batch(s)
    t = _run(ctrl, link, 0.0, 0.1, 0.012)
    resp.publish(RacketSetpoint(HOME + [0.0, 0.0, 0.02]))
    t = _run(ctrl, link, t, 0.5, 0.012)
    stray = SPEC_ROB  # valid, but from someone else
    assert resp.handle(stray, t, ("10.0.0.9", 5000)) is None
    assert resp.stats.foreign == 1 and resp.stats.sessions == 1
    _run(ctrl, link, t, 0.3, 0.012)
    np.testing.assert_allclose(ctrl.racket_pose_at(t + 0.3)[:3, 3], HOME + [0, 0, 0.02], atol=3e-4)


def test_live_restart_after_estop_opens_a_new_session_without_a_jump():
    s = _settings(cycle_ms=4)
    resp = RsiResponder(s)
    resp.start()
    ctrl = SimKukaController(s, np.random.default_rng(4))
    ctrl.start(resp.address)
    try:
        target = RacketSetpoint(HOME + [0.03, 0.0, 0.04])
        resp.publish(target)
        assert _wait(lambda: _at(resp, target))
        resp.estop("test")
        assert _wait(lambda: not ctrl.stats.running)
        resp.clear_estop()
        ctrl.restart()
        assert _wait(lambda: resp.stats.sessions == 2)
        time.sleep(0.3)
        # the new session starts where the robot stopped; the same target keeps it there
        np.testing.assert_allclose(resp.stats.last_actual[:3], target.position, atol=5e-4)
        assert ctrl.stats.running
    finally:
        ctrl.stop()
        resp.stop()


def test_process_responder_reports_a_busy_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        resp = RsiResponderProcess(_settings(), UdpTransport("127.0.0.1", port))
        with pytest.raises(OSError, match="Address already in use") as info:
            resp.start()
        assert info.value.errno == errno.EADDRINUSE
    pid = resp.pid  # its interpreter idles, ready for another try
    assert pid is not None and resp.stats.listening is None
    resp.stop()
    assert resp.pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_an_unstarted_process_responder_leaves_no_process_behind():
    import gc

    resp = RsiResponderProcess(_settings())
    proc = resp._proc
    del resp
    gc.collect()  # its finalizer closes the link: the idle child leaves
    assert proc.wait(timeout=10) == 0


def test_open_responder_follows_the_setting():
    from hardware.rsi import open_responder

    s = _settings()

    def with_responder(kind: str) -> Settings:
        rsi = s.robot.rsi.model_copy(update={"responder": kind})
        return s.model_copy(update={"robot": s.robot.model_copy(update={"rsi": rsi})})

    assert isinstance(open_responder(with_responder("process")), RsiResponderProcess)
    assert isinstance(open_responder(with_responder("process"), InProcessTransport()), RsiResponder)
    assert isinstance(open_responder(with_responder("thread")), RsiResponder)
    assert isinstance(open_responder(Settings()), RsiResponderProcess)  # the default
    assert RsiResponderProcess(s).realtime_priority == s.robot.rsi.realtime_priority


ORPHAN_CHILD = """
import sys, time
from core.settings import Settings
from core.faults import FaultPlan
from hardware.rsi import RsiResponderProcess

if __name__ == "__main__":
    s = Settings()
    rsi = s.robot.rsi.model_copy(update={"listen_port": 0})
    responder = RsiResponderProcess(s.model_copy(update={"robot": s.robot.model_copy(update={"rsi": rsi})}))
    responder.start()
    print(responder.address[1], flush=True)
    time.sleep(60)
"""


def test_responder_process_leaves_with_a_parent_killed_outright(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(ORPHAN_CHILD)
    parent = subprocess.Popen(
        [sys.executable, str(script)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=str(Path(__file__).resolve().parent.parent),
    )
    try:
        port = int(parent.stdout.readline())
        assert not _udp_port_free(port)
    finally:
        parent.kill()  # SIGKILL: no clean shutdown, STOP is never set
        parent.wait(timeout=10)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not _udp_port_free(port):
        time.sleep(0.05)
    assert _udp_port_free(port)
