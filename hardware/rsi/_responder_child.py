"""The responder process's main: ``python -m hardware.rsi._responder_child LINK SHM PRIORITY PID``.

Started by ``RsiResponderProcess`` from a bare interpreter, which its parent moves to its
real-time priority at once (it asks again itself, the fallback): at normal priority its
start waits behind the load (0.8 s for numpy alone, measured). It imports ``hardware.rsi``
only — numpy, the codec and the responder, not the settings, the kinematics or numba
(``tests/test_rsi_light.py``) — so it is ready within a fraction of a second. Then it
waits on LINK, a Unix socket to its parent, for the configuration and the UDP socket its
parent bound (the port listens, and queues what the robot sends, from before this process
serves), answers "ok" and serves, with SHM the memory shared with the parent (``_shared``).
It leaves when its parent asks, closes LINK before ``start()``, or dies.
"""

from __future__ import annotations

import gc
import os
import signal
import socket
import sys
from typing import NamedTuple

import numpy as np

from . import _shared as sh
from ._priority import raise_priority
from ._responder import RsiConfig, RsiResponder
from ._transport import UdpTransport


class _Target(NamedTuple):
    """The set-point as the responder reads it (``RacketSetpoint`` without its module)."""

    position: tuple[float, float, float]
    b: float
    c: float
    joints: np.ndarray | None


_ZERO6 = (0.0,) * 6  # a ring row's values that the frame lacks (its flag says so)


def _ip_number(host: str) -> float:
    a, b, c, d = (int(x) for x in host.split("."))
    return float((a << 24) | (b << 16) | (c << 8) | d)


def _export(r: RsiResponder, k: np.ndarray, block: sh.SharedBlock) -> None:
    """Copy what the parent reads into the shared counters (after every wake)."""
    meter, gate = r.meter, r.gate
    k["cycles"] = r._cycles
    k["malformed"] = r._malformed
    k["late"] = r._late
    k["gaps"] = meter.gaps_total
    k["sessions"] = r._sessions
    k["clamped"] = r._clamped
    k["internal"] = r._internal
    k["foreign"] = r._foreign
    k["skipped"] = r._skipped
    k["latency_n"] = r._latency_n
    k["command_t"] = np.nan if r._command_t is None else r._command_t
    k["command_ipoc"] = np.nan if r._command_ipoc is None else r._command_ipoc
    k["period_s"] = np.nan if meter.period_s is None else meter.period_s
    k["ipoc_step"] = np.nan if meter.ipoc_step is None else meter.ipoc_step
    k["missing"] = sum(1 << i for i, n in enumerate(("RIst", "AIPos", "Delay")) if n in r._missing)
    source = gate.source
    if isinstance(source, tuple):
        k["peer_ip"] = _ip_number(source[0])
        k["peer_port"] = source[1]
    if r._last_error is not None:
        block.write_text("error", r._last_error)
        r._last_error = None
        k["error_n"] += 1


def _record(cycle, k: np.ndarray, frames: np.ndarray) -> None:
    frame = cycle.frame
    n = int(k["frame_n"])
    actual, joints = frame.actual, frame.joints
    delay = -1 if frame.delay is None else frame.delay
    frames[n % sh.FRAME_RING] = (  # one record, all its fields
        cycle.t,
        frame.ipoc,
        delay,
        actual is not None,
        _ZERO6 if actual is None else actual,
        joints is not None,
        _ZERO6 if joints is None else joints,
        cycle.correction,
        cycle.reply_us,
        cycle.late,
    )
    if actual is not None:
        k["actual"] = actual
    if joints is not None:
        k["joints"] = joints
    k["has_actual"] = actual is not None
    k["has_joints"] = joints is not None
    k["delay"] = delay
    k["last_ipoc"] = frame.ipoc
    k["last_rx_t"] = cycle.t
    k["frame_n"] = n + 1  # last: the row is complete before readers see it


def main(argv: list[str]) -> int:
    # Ctrl-C reaches the whole process group; the parent stops the link in order (disarm
    # first), so the responder must not die on it by itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    link_fd, shm_fd, priority, parent_pid = argv[1:5]
    scheduling = raise_priority(int(priority) if priority else None)
    link = socket.socket(fileno=int(link_fd))
    block = sh.SharedBlock(int(shm_fd))
    os.close(int(shm_fd))
    control, k, frames = block.control, block.counters, block.frames
    try:
        message, fds, _flags, _addr = socket.recv_fds(link, 1 << 16, 1)
    except OSError:
        return 0
    if not fds:  # the parent stopped (or died) before start()
        return 0
    config = RsiConfig.from_json(message.decode())
    transport = UdpTransport(config.listen_host, config.listen_port)
    transport.adopt(fds[0])
    responder = RsiResponder(None, transport, config=config)
    responder._latency_us = block.latency  # replies stamp their latency into shared memory
    answered = responder.subscribe(maxlen=8)
    gc.freeze()  # long-lived objects out of the collector's way
    link.send(f"ok {scheduling}".encode())
    seq = estop_seq = -1.0
    end_seq = float(control["end_seq"])
    parent = int(parent_pid)

    def take_control() -> None:
        """The parent's latest set-point, e-stop and arming state (read when datagrams came,
        right before they are judged)."""
        nonlocal seq, estop_seq, end_seq
        s1 = float(control["seq"])  # a value: the field itself is a view
        if s1 != seq and s1 % 2 == 0:
            values = control["target"].tolist()
            has = control["has_target"] != 0.0
            joints = control["joints"].copy()
            has_joints = control["has_joints"] != 0.0
            if control["seq"] == s1:  # not written meanwhile
                seq = s1
                target = None
                if has and (has_joints or not config.joint):
                    target = _Target(
                        tuple(values[:3]), values[3], values[4], joints if has_joints else None
                    )
                responder._target = target  # the parent solved the joints if needed
        if control["estop_seq"] != estop_seq:
            estop_seq = float(control["estop_seq"])
            if control["estop"]:
                responder.estop(block.read_text("estr"))
            else:
                responder.clear_estop()
        if control["end_seq"] != end_seq:  # the parent checked it was disarmed (before
            end_seq = float(control["end_seq"])  # any arming since: the parent's order)
            responder.set_armed(False)
            responder.end_session()
        responder.set_armed(bool(control["armed"] != 0.0))

    try:
        # a parent killed outright (kill -9) never sets STOP: leave with it, freeing the port
        while control["stop"] == 0.0 and os.getppid() == parent:
            responder.serve_pending(0.02, take_control)
            while answered:
                _record(answered.popleft(), k, frames)
            _export(responder, k, block)
    finally:
        transport.close()
        link.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
