"""The simulated rig in its own process: frames through the shared ring, the simulator's powers
as calls, and a child that never outlives its runtime."""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from app.config import load_settings
from hardware.cameras import StereoFrame
from hardware.sim import FaultSpecError, SimulatedRigProcess
from hardware.sim._process import RING, FrameRing


def _frame(seq: int, shapes) -> StereoFrame:
    rng = np.random.default_rng(seq)
    images = tuple(rng.integers(0, 256, size=shape, dtype=np.uint8) for shape in shapes)
    return StereoFrame(seq / 60.0, seq, images, (seq, seq + 1))  # type: ignore[arg-type]


def _ring(shapes) -> FrameRing:
    fd = os.memfd_create("test-ring", 0)
    try:
        os.ftruncate(fd, FrameRing.size(shapes))
        return FrameRing(fd, shapes)
    finally:
        os.close(fd)


def test_the_ring_hands_over_each_frame_as_written_and_never_a_reused_slot():
    shapes = ((48, 64), (40, 72))  # the two cameras may differ
    writer, reader = _ring(shapes), None
    writer.write(1, _frame(1, shapes))
    got = writer.read(1)
    want = _frame(1, shapes)
    assert got is not None and got.t_trigger == want.t_trigger and got.counters == (1, 2)
    for a, b in zip(got.images, want.images, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not got.left.flags.writeable  # a copy, read-only like every camera's frame
    for seq in range(2, RING + 2):  # frame RING + 1 takes frame 1's slot
        writer.write(seq, _frame(seq, shapes))
    assert writer.read(1) is None  # overwritten: a dropped frame, not someone else's image
    assert writer.read(RING + 1) is not None
    writer.header["seq"][(RING + 2) % RING] = -1  # a slot being written
    assert writer.read(RING + 2) is None
    with pytest.raises(ValueError, match="camera 1 image"):
        writer.write(RING + 3, _frame(RING + 3, (shapes[0], shapes[0])))
    writer.close()
    assert reader is None


@pytest.fixture(scope="module")
def rig_process():
    settings = load_settings(None, {"robot.rsi.listen_port": 0})
    rsi = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the PC's side, not answering
    rsi.bind(("127.0.0.1", 0))
    rsi.settimeout(5.0)
    rig = SimulatedRigProcess(settings, time.monotonic)
    rig.warm_up()
    rig.start(rsi.getsockname())
    try:
        yield rig, rsi, settings
    finally:
        rig.stop()
        rsi.close()


def test_frames_arrive_through_the_ring_and_the_controller_sends_rsi(rig_process):
    rig, rsi, settings = rig_process
    frames = [f for f in (rig.cameras.read(1.0) for _ in range(5)) if f is not None]
    assert len(frames) == 5
    shape = (settings.camera_rig.height, settings.camera_rig.width)
    assert all(f.left.shape == shape and f.right.shape == shape for f in frames)
    t = [f.t_trigger for f in frames]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))
    assert abs(time.monotonic() - t[-1]) < 0.5  # stamped on the clock it was given
    data, _ = rsi.recvfrom(4096)  # the simulated KR C4 speaks RSI to the address handed over
    assert data.startswith(b"<Rob")
    assert rig.status is not None and rig.cameras.stats.frames >= 5


def test_the_simulators_powers_are_calls_and_its_errors_come_back_as_raised(rig_process):
    rig, _rsi, _settings = rig_process
    assert rig.snapshot().state is None
    thrown = rig.throw()
    ball = rig.snapshot()
    assert ball.state is not None and ball.throw_id >= 1
    assert np.linalg.norm(ball.state[:3] - thrown.position) < 2.0
    rig.remove_ball()
    assert rig.snapshot().state is None
    with pytest.raises(FaultSpecError, match="drop"):
        rig.inject_fault("drop:2")
    plan = rig.inject_fault("drop:0.01")
    assert plan.drop == 0.01 and "drop:0.01" in rig.faults.names
    rig.inject_fault("drop:0")
    rig.auto_throw = True
    assert rig.auto_throw is True
    rig.auto_throw = False
    assert rig.robot_stats.session >= 1 and not rig.robot_stopped


def test_a_stopped_rigs_process_serves_the_next_rig_when_reuse_is_on():
    settings = load_settings(None, {"robot.rsi.listen_port": 0, "sim.seed": 3})
    rig = SimulatedRigProcess(settings, time.monotonic)
    rig.warm_up()
    pid = rig.pid
    rig.stop()
    again = SimulatedRigProcess(settings, time.monotonic)
    try:
        again.warm_up()
        assert again.pid == pid  # the same interpreter, a fresh rig
        again.start(("127.0.0.1", 9))
        assert again.cameras.read(1.0) is not None
        assert again.snapshot().state is None
    finally:
        again.stop()


def test_the_child_is_gone_after_stop_and_when_its_runtime_vanishes(no_rig_reuse):
    settings = load_settings(None, {"robot.rsi.listen_port": 0})
    before = set(threading.enumerate())
    rig = SimulatedRigProcess(settings, time.monotonic)
    rig.warm_up()
    proc = rig._child.proc
    assert proc is not None and proc.poll() is None
    rig.stop()
    assert proc.poll() is not None  # reaped, not left behind
    assert set(threading.enumerate()) <= before
    with pytest.raises(RuntimeError, match="not running"):
        rig.throw()
    # a runtime that dies without stopping closes its ends: the child leaves on its own
    rig = SimulatedRigProcess(settings, time.monotonic)
    rig.warm_up()
    proc = rig._child.proc
    assert proc is not None
    rig._child.commands.close()
    assert proc.wait(timeout=10.0) == 0
    rig.stop()
