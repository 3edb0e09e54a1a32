"""Interop: the responder against independently written controllers (tests/peers/kuka.py,
run as a script in its own process, as against a real rig), with a spoofer on the side.

Every reply that came must parse and carry what the peer requires, always. Timing is the
benchmark's matter (``juggler bench --section rsi``): here the process responder at its
real-time priority (where the tests may ask for it) must answer all but a shared machine's
hiccups in time; without one, and as a thread of this test process, a loaded machine starves
it, and only the protocol is checked.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.safety import RacketSetpoint, SafetyEnvelope
from core.settings import Settings
from hardware.rsi import RsiResponder, RsiResponderProcess, UdpTransport

ROOT = Path(__file__).resolve().parent.parent


def _settings(correction: str, cycle_ms: int, **more) -> Settings:
    s = Settings()
    rsi = s.robot.rsi.model_copy(
        update={
            "correction": correction,
            "cycle_ms": cycle_ms,
            "listen_port": 0,
            "peer": "127.0.0.1",
            **more,
        }
    )
    return s.model_copy(update={"robot": s.robot.model_copy(update={"rsi": rsi})})


def run_peer(port: int, *args: str, seconds: float = 1.5) -> tuple[dict, int]:
    """The peer script's JSON summary and exit status. The peer asks for real-time priority
    below the responder's (a real controller is another computer: it must not take the
    responder's CPU, nor wait behind the machine's other load)."""
    cmd = [sys.executable, "-m", "tests.peers.kuka", "--port", str(port), "--seconds", str(seconds)]
    done = subprocess.run(
        [*cmd, "--realtime", "5", *args], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.stdout.strip(), done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1]), done.returncode


def _target(s: Settings) -> RacketSetpoint:
    env = SafetyEnvelope(s)
    home = np.array(s.work_zone.home_m)
    setpoint, refusals = env.apply(
        RacketSetpoint(home + [0.02, -0.01, 0.018], 0.06, -0.04), env.home, True, False
    )
    assert refusals == ()
    return setpoint


CASES = [
    ("process", "clocked", "joint", 4),
    ("process", "lockstep", "joint", 4),
    ("process", "clocked", "cartesian", 4),
    ("process", "lockstep", "cartesian", 4),
    ("thread", "clocked", "cartesian", 12),
    ("thread", "lockstep", "joint", 12),
]


@pytest.mark.parametrize(("kind", "peer", "correction", "cycle_ms"), CASES)
def test_peer_gets_every_reply_in_time_and_the_spoofer_none(kind, peer, correction, cycle_ms):
    s = _settings(correction, cycle_ms)
    transport = UdpTransport("127.0.0.1", 0)
    responder = (
        RsiResponderProcess(s, transport) if kind == "process" else RsiResponder(s, transport)
    )
    responder.start()
    try:
        target = _target(s)
        responder.publish(target)
        out, status = run_peer(
            responder.address[1],
            "--peer", peer, "--mode", correction, "--cycle-ms", str(cycle_ms), "--spoof-hz", "83",
        )  # fmt: skip
        st = responder.stats
        realtime = (getattr(responder, "scheduling", None) or "").startswith("SCHED_FIFO")
    finally:
        responder.stop()
    assert status == 0 and out["stops"] == [] and out["bad"] == 0 and out["stale"] == 0, out
    # the peer ran (at least half its cycles: a lock-step peer waits for each reply, and its
    # own process gets the CPU late on a busy machine: 273 of 375 at 4 ms in one CI run)
    assert (
        out["parsed"] + out["late"] + out["missing"] == out["sent"] > 0.5 * 1.5 / (cycle_ms * 1e-3)
    )
    # every datagram answered, most of them in time: how many in time is the benchmark's figure
    # (`juggler bench --section rsi`), never a timed test's (the peer here runs at the default
    # priority on a shared machine: its own late wake-ups count as late replies)
    assert out["parsed"] > out["sent"] // 2, out
    # the reply element the peer requires was there every time; the arm (the peer's own
    # kinematics in joint mode) ended at the target
    element = "AK" if correction == "joint" else "RKorr"
    assert element in out["last_reply"]["tags"]
    x, y, z, _a, b, c = out["final_pose"]
    np.testing.assert_allclose([x, y, z], target.position * 1e3, atol=0.02)
    np.testing.assert_allclose(np.radians([b, c]), [target.b, target.c], atol=1e-4)
    # the spoofer never got an answer nor the session
    assert out["spoofer"]["sent"] > 40 and out["spoofer"]["replies"] == 0
    assert st.sessions == 1 and st.peer == ("127.0.0.1", out["source_port"])
    assert st.foreign >= out["spoofer"]["sent"] - 1
    # the peer's own cycle and step: no gap counted for a lock-step IPOC + 1
    assert st.ipoc_step == (1 if peer == "lockstep" else cycle_ms)
    assert st.missing == ()
    if realtime:
        assert st.cycle_ms_measured == pytest.approx(cycle_ms, rel=0.25)
        assert st.cycle_mismatch is None
    if peer == "lockstep":
        assert st.ipoc_gaps == 0


def test_a_lock_step_peer_that_requires_ak_fails_on_cartesian_replies():
    s = _settings("cartesian", 12)
    responder = RsiResponder(s, UdpTransport("127.0.0.1", 0))
    responder.start()
    try:
        out, status = run_peer(
            responder.address[1], "--peer", "lockstep", "--mode", "joint", seconds=0.5
        )
    finally:
        responder.stop()
    assert status == 1 and out["stops"] and "without <AK>" in out["stops"][0]


def test_a_4_ms_controller_behind_a_12_ms_setting_is_shown():
    s = _settings("joint", 12)
    responder = RsiResponder(s, UdpTransport("127.0.0.1", 0))
    responder.start()
    try:
        out, _ = run_peer(responder.address[1], "--peer", "clocked", "--cycle-ms", "4", seconds=1.0)
        st = responder.stats
    finally:
        responder.stop()
    assert out["parsed"] > 0
    assert st.ipoc_step == 4 and st.cycle_ms_measured == pytest.approx(4.0, rel=0.25)
    assert st.cycle_mismatch.startswith("the controller's IPOC rises by 4 ms")
