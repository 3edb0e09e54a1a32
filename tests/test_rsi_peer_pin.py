"""The live link's one peer: pinned address, no new session while armed, foreign traffic
never answered nor in the peer's way; late replies judged against the controller's cycle;
a busy port is an OSError with its errno."""

import errno
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from core.settings import Settings
from hardware.rsi import RsiResponder, RsiResponderProcess, build_rob, parse_sen

HOME_POSE = np.array([0.5, 0.0, 0.45, 0.0, 0.0, 0.0])


def _settings(**rsi) -> Settings:
    s = Settings()
    update = {"listen_port": 0, "cycle_ms": 4, "timeout_cycles": 10, **rsi}
    return s.model_copy(
        update={"robot": s.robot.model_copy(update={"rsi": s.robot.rsi.model_copy(update=update)})}
    )


def _robot() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(1.0)
    return sock


def _rob(ipoc: int) -> bytes:
    q = np.radians([0.0, -106.0, 134.0, 0.0, 17.0, -180.0])
    return build_rob(ipoc, HOME_POSE, HOME_POSE, q, q, 0)


def _exchange(sock: socket.socket, address, ipoc: int, wait_s: float = 0.5) -> int | None:
    """Send one datagram; the IPOC of its reply, None when none came within ``wait_s`` (a
    loaded machine may delay a reply that much; a foreign datagram never gets one)."""
    sock.sendto(_rob(ipoc), address)
    sock.settimeout(wait_s)
    try:
        return parse_sen(sock.recv(4096)).ipoc
    except TimeoutError:
        return None


def _wait(pred, timeout=3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not pred():
        time.sleep(0.005)
    return pred()


RESPONDERS = [
    pytest.param(lambda s: RsiResponder(s), id="thread"),
    pytest.param(lambda s: RsiResponderProcess(s, realtime_priority=None), id="process"),
]


@pytest.mark.parametrize("make", RESPONDERS)
def test_no_new_session_while_armed_and_none_from_another_host(make):
    with _robot() as a, _robot() as b:
        s = _settings(peer=f"127.0.0.1:{a.getsockname()[1]}")  # the controller's IP and port
        resp = make(s)
        resp.start()
        try:
            assert _exchange(b, resp.address, 4) is None  # not the pinned port: never answered
            assert _wait(lambda: resp.foreign_count == 1)
            assert _exchange(a, resp.address, 8) == 8
            resp.set_armed(True)
            time.sleep(0.06)  # a is silent for longer than its Timeout (10 × 4 ms) ...
            assert _exchange(b, resp.address, 12) is None  # ... b is still not the peer
            assert _exchange(a, resp.address, 16) == 16  # the session itself goes on while armed
        finally:
            resp.stop()
        st = resp.stats
        assert (st.sessions, st.foreign, st.peer, st.armed) == (1, 2, a.getsockname(), True)


@pytest.mark.parametrize("make", RESPONDERS)
def test_a_restarted_controller_is_foreign_until_disarmed_after_the_timeout(make):
    resp = make(_settings(peer="127.0.0.1", timeout_cycles=250))  # Timeout 1 s
    resp.start()
    try:
        with _robot() as first, _robot() as second:
            assert _exchange(first, resp.address, 4) == 4
            resp.set_armed(True)
            # while the session lives, another port on the same address is foreign ...
            assert _exchange(second, resp.address, 4) is None
            time.sleep(1.0)
            # ... and after its Timeout too, while armed (the runtime faults on foreign_count)
            assert _exchange(second, resp.address, 8) is None
            assert _wait(lambda: resp.foreign_count == 2)
            resp.set_armed(False)
            assert _exchange(second, resp.address, 12) == 12  # disarmed: RSI restarted
            assert _exchange(first, resp.address, 8) is None  # the old port is foreign now
    finally:
        resp.stop()
    st = resp.stats
    assert st.sessions == 2 and st.foreign == 3 and not st.armed


@pytest.mark.parametrize("make", RESPONDERS)
def test_end_session_lets_a_known_restart_in_at_once_but_never_while_armed(make):
    resp = make(_settings(peer="127.0.0.1", timeout_cycles=10000))  # Timeout 40 s
    resp.start()
    try:
        with _robot() as stopped, _robot() as restarted:
            assert _exchange(stopped, resp.address, 4) == 4
            resp.set_armed(True)
            assert not resp.end_session()
            assert _exchange(restarted, resp.address, 4) is None
            resp.set_armed(False)
            assert _exchange(restarted, resp.address, 8) is None  # the Timeout is long
            assert resp.end_session()  # e.g. the simulated rig's reset: it stopped
            assert _exchange(restarted, resp.address, 12) == 12
    finally:
        resp.stop()
    assert resp.stats.sessions == 2


FLOOD = """
import socket, sys, time
addr = ("127.0.0.1", int(sys.argv[1]))
data = open(sys.argv[2], "rb").read()
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < end:
    try:
        s.sendto(data, addr)
    except OSError:
        pass
"""


def test_a_flood_from_another_socket_never_costs_the_peer_a_reply(tmp_path):
    """Valid <Rob> datagrams from another process as fast as it can send them: the peer's
    datagrams queue apart (the pinned socket), so every exchange gets its reply."""
    resp = RsiResponderProcess(_settings(peer="127.0.0.1"))  # its real-time priority if allowed
    resp.start()
    flood = None
    blob = tmp_path / "rob.xml"
    blob.write_bytes(_rob(7))
    try:
        with _robot() as robot:
            assert _exchange(robot, resp.address, 0) == 0  # the session is the robot's
            resp.set_armed(True)  # nobody else takes it over, even in the robot's pauses
            flood = subprocess.Popen(
                [sys.executable, "-c", FLOOD, str(resp.address[1]), str(blob), "30"]
            )
            assert _wait(lambda: resp.foreign_count > 200)
            answered = [_exchange(robot, resp.address, 4 * k, 5.0) for k in range(1, 201)]
            still_flooding = flood.poll() is None
    finally:
        if flood is not None:
            flood.kill()
            flood.wait(timeout=10)
        resp.stop()
    st = resp.stats
    assert still_flooding  # the exchanges ran under the flood
    assert answered == [4 * k for k in range(1, 201)]  # not one lost, none out of order
    assert st.sessions == 1 and st.skipped == 0 and st.malformed == 0 and st.cycles == 201
    assert st.foreign > 200  # read and dropped (the kernel dropped the rest)


class _SlowResponder(RsiResponder):
    """Every fourth reply leaves 6 ms late: beyond the controller's 4 ms, within 12 ms."""

    def _encode(self, frame, correction):
        if frame.ipoc % 16 == 0:
            time.sleep(0.006)
        return super()._encode(frame, correction)


def test_late_replies_are_judged_against_the_controllers_cycle_not_the_setting():
    resp = _SlowResponder(_settings(cycle_ms=12))  # a 4 ms controller behind a 12 ms setting
    feed = resp.subscribe()
    resp.start()
    try:
        with _robot() as robot:
            for k in range(1, 41):  # IPOC rises by the controller's 4 ms
                robot.settimeout(1.0)
                robot.sendto(_rob(4 * k), resp.address)
                robot.recv(4096)
    finally:
        resp.stop()
    cycles = [feed.popleft() for _ in range(len(feed))]
    slow = [c for c in cycles if c.frame.ipoc % 16 == 0]
    assert len(cycles) == 40 and len(slow) == 10
    assert all(c.late and c.reply_us > 6000 for c in slow)  # counted against 4 ms, not 12 ms
    assert resp.stats.late_replies >= 10 and resp.stats.ipoc_step == 4


@pytest.mark.parametrize("make", RESPONDERS)
def test_a_busy_port_is_an_oserror_with_its_errno(make):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        resp = make(_settings(listen_port=taken.getsockname()[1]))
        with pytest.raises(OSError) as info:
            resp.start()
        assert info.value.errno == errno.EADDRINUSE
        resp.stop()
    # a second responder on a responder's port must not share it (SO_REUSEPORT would)
    first = make(_settings())
    first.start()
    try:
        second = make(_settings(listen_port=first.address[1]))
        with pytest.raises(OSError) as info:
            second.start()
        assert info.value.errno == errno.EADDRINUSE
        second.stop()
    finally:
        first.stop()


def test_the_process_responder_answers_a_datagram_sent_right_after_start():
    resp = RsiResponderProcess(_settings(), realtime_priority=None)
    with _robot() as robot:
        resp.start()
        try:
            robot.sendto(_rob(4), resp.address)  # no wait: start() returned, so it serves
            robot.settimeout(2.0)
            assert parse_sen(robot.recv(4096)).ipoc == 4
        finally:
            resp.stop()
    assert resp.pid is None
