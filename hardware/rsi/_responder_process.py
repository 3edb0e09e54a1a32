"""The responder in its own process: same interface as ``RsiResponder``, no shared GIL.

Measured with ``juggler bench --section rsi``: on a loaded 2-core machine a responder thread
waits for the GIL behind the vision and UKF threads (Python's switch interval is 5 ms, longer
than the 4 ms cycle), so replies go late; a process answers within a fraction of a millisecond.

Start-up: the constructor starts a bare interpreter on ``hardware.rsi._responder_child`` with
an anonymous shared mapping (``_shared``) and a Unix socket inherited; it imports numpy and
the responder only (no settings, kinematics or numba) and waits. ``start()`` binds the UDP
socket here (a busy port raises ``OSError`` at once, and from then on the kernel queues what
the robot sends), passes it over the Unix socket and returns when the child serves: a few
milliseconds once the child is ready, 0.2-0.4 s from cold at its real-time priority on a
loaded 2-core machine (without that priority the interpreter's start waits behind the load;
a ``multiprocessing`` spawn that re-imported the application took seconds either way).
"""

from __future__ import annotations

import math
import os
import select
import socket
import subprocess
import sys
import weakref
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import _shared as sh
from ._codec import RobFrame
from ._responder import (
    EXPECTED,
    RsiConfig,
    RsiCycle,
    RsiResponder,
    RsiStats,
    _percentiles,
    solve_joints,
)
from ._session import cycle_mismatch
from ._transport import InProcessTransport, UdpTransport

if TYPE_CHECKING:
    from core.safety import RacketSetpoint
    from core.settings import Settings

FROM_SETTINGS = -1  # realtime_priority: take robot.rsi.realtime_priority
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])  # the directory holding `hardware`


class FrameRing:
    """A subscriber's view of the child's ring of answered cycles: ``popleft()`` → an
    ``RsiCycle`` like the thread responder's deque gives (its ``frame`` carries IPOC, ``RIst``,
    ``AIPos`` and ``Delay``); IndexError when none is new."""

    def __init__(self, counters: np.ndarray, frames: np.ndarray, tag: str) -> None:
        self._counters, self._frames, self._tag = counters, frames, tag
        self._next = int(counters["frame_n"])

    def __len__(self) -> int:
        return int(self._counters["frame_n"]) - self._next

    def popleft(self) -> RsiCycle:
        newest = int(self._counters["frame_n"])
        if self._next >= newest:
            raise IndexError("no new frame")
        self._next = max(self._next, newest - sh.FRAME_RING + 1)  # overrun: skip the lost ones
        row = self._frames[self._next % sh.FRAME_RING].copy()  # one sh.FRAME record
        self._next += 1
        actual = row["actual"] if row["has_actual"] else None
        joints = row["joints"] if row["has_joints"] else None
        delay = None if row["delay"] < 0 else int(row["delay"])
        frame = RobFrame(int(row["ipoc"]), "", actual, None, joints, None, delay)
        return RsiCycle(
            float(row["t"]),
            frame,
            row["correction"],
            float(row["reply_us"]),
            bool(row["late"]),
            self._tag,
        )


class RsiResponderProcess:
    """``RsiResponder`` served from its own process over UDP (see the module docstring).

    ``realtime_priority``: the process asks for SCHED_FIFO at this priority (falls back to
    nice −10, then to nothing; ``scheduling`` says what it got); None leaves it alone; the
    default takes ``robot.rsi.realtime_priority``.
    """

    def __init__(
        self,
        settings: Settings,
        transport: UdpTransport | None = None,
        realtime_priority: int | None = FROM_SETTINGS,
    ) -> None:
        rsi = settings.robot.rsi
        self.settings = settings
        base = RsiConfig.from_settings(settings)
        host = transport.host if transport is not None else rsi.listen_host
        port = transport.port if transport is not None else rsi.listen_port
        self.config = replace(base, listen_host=host, listen_port=port)
        self.host, self.port = host, port
        self.tag = "AK" if self.config.joint else "RKorr"
        self._shm_fd = sh.create_fd()  # kept: each start hands a copy to the child
        weakref.finalize(self, os.close, self._shm_fd)
        self._shared = sh.SharedBlock(self._shm_fd)
        self._control = self._shared.control
        self._words = self._shared.control_words
        self._counters = self._shared.counters
        self._latency = self._shared.latency
        self._frames = self._shared.frames
        for name in ("command_t", "command_ipoc", "period_s", "ipoc_step"):
            self._counters[name] = np.nan
        self._proc: subprocess.Popen | None = None
        self._link: socket.socket | None = None  # to the child: the socket, then "ok"
        self._serving = False
        self._address: tuple[str, int] | None = None
        self._estop: str | None = None
        self._last_error: str | None = None
        self._last_joints: np.ndarray | None = None  # of the last set-point published
        self.realtime_priority = (
            rsi.realtime_priority if realtime_priority == FROM_SETTINGS else realtime_priority
        )
        self.scheduling: str | None = None
        self.prepare()

    def prepare(self) -> None:
        """Start the responder's interpreter now, idle until ``start()`` hands it the bound
        socket: its imports run while the caller does other things (the runtime warms its
        kernels meanwhile). The constructor calls it; ``start()`` does when nobody did."""
        if self._proc is not None:
            return
        parent_end, child_end = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        shm_fd = os.dup(self._shm_fd)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_PACKAGE_ROOT, env.get("PYTHONPATH")) if p)
        priority = self.realtime_priority
        try:
            self._proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "hardware.rsi._responder_child",
                    str(child_end.fileno()),
                    str(shm_fd),
                    "" if priority is None else str(priority),
                    str(os.getpid()),
                ],
                pass_fds=(child_end.fileno(), shm_fd),
                env=env,
                stdin=subprocess.DEVNULL,
            )
            if priority is not None:  # its interpreter starts at that priority too
                try:
                    os.sched_setscheduler(self._proc.pid, os.SCHED_FIFO, os.sched_param(priority))
                except (AttributeError, OSError):
                    pass  # the child falls back to nice −10 itself
        except BaseException:
            parent_end.close()
            raise
        finally:
            os.close(shm_fd)
            child_end.close()
        self._link = parent_end
        self._reaper = weakref.finalize(self, _reap, self._proc, parent_end)

    def start(self, timeout_s: float = 10.0) -> None:
        """Bind the port (from now on the kernel queues what the robot sends), hand the
        socket to the responder process and return once it serves. OSError (errno set,
        e.g. EADDRINUSE) when the port cannot be bound."""
        if self._serving:
            raise RuntimeError("RsiResponderProcess: already started")
        transport = UdpTransport(self.host, self.port)
        transport.open()  # OSError as the thread responder raises it
        try:
            self.prepare()
            self._address = transport.address
            config = replace(self.config, listen_port=self._address[1])
            self._control["stop"] = 0.0
            assert self._link is not None
            socket.send_fds(self._link, [config.to_json().encode()], [transport.fileno()])
        except OSError:  # the child is gone: start a fresh one below
            line = ""
        else:
            line = _read_line(self._link, timeout_s)
        finally:
            transport.close()  # the child holds the socket now
        if not line.startswith("ok"):
            code = None if self._proc is None else self._proc.poll()
            self.stop()
            raise RuntimeError(
                "RSI responder process failed to start"
                + (f" (exit status {code})" if code is not None else " in time")
            )
        self._serving = True
        self.scheduling = line[3:].strip()

    def stop(self) -> None:
        """Stop the process (it closes its socket); idempotent."""
        self._control["stop"] = 1.0
        self._serving = False
        if self._proc is not None:
            self._reaper()  # closes the link (an idle child leaves on it) and waits
            self._proc = self._link = None

    def __enter__(self) -> RsiResponderProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def address(self) -> tuple[str, int]:
        if self._address is None:
            raise RuntimeError("RsiResponderProcess: not started")
        return self._address

    def publish(self, setpoint: RacketSetpoint | None) -> None:
        """Swap the target (sequence-counter write, never blocks); None = hold. Joint mode:
        a set-point without joints is solved here (the child has no kinematics)."""
        if setpoint is not None and self.config.joint and setpoint.joints is None:
            solved = solve_joints(setpoint, self.config.tool_offset_m, self._last_joints)
            if solved is None:
                self._last_error = f"set-point {setpoint.as_array()} unreachable: holding"
                return
            setpoint = solved
        if setpoint is not None and setpoint.joints is not None:
            self._last_joints = setpoint.joints
        w, at = self._words, sh.CONTROL_WORD
        seq = w[at["seq"]]
        w[at["seq"]] = seq + 1.0  # odd: being written
        if setpoint is None:
            w[at["has_target"]] = 0.0
        else:
            t = at["target"]
            w[t], w[t + 1], w[t + 2] = setpoint.position.tolist()
            w[t + 3], w[t + 4] = setpoint.b, setpoint.c
            w[at["has_target"]] = 1.0
            if setpoint.joints is not None:
                j = at["joints"]
                w[j], w[j + 1], w[j + 2], w[j + 3], w[j + 4], w[j + 5] = setpoint.joints.tolist()
            w[at["has_joints"]] = 0.0 if setpoint.joints is None else 1.0
        w[at["seq"]] = seq + 2.0

    def estop(self, reason: str) -> None:
        self._estop = reason or "e-stop"
        self._shared.write_text("estr", self._estop)
        self._control["estop"] = 1.0
        self._control["estop_seq"] += 1.0

    def clear_estop(self) -> None:
        self._estop = None
        self._control["estop"] = 0.0
        self._control["estop_seq"] += 1.0

    def set_armed(self, armed: bool) -> None:
        """See ``RsiResponder.set_armed``."""
        self._control["armed"] = 1.0 if armed else 0.0

    def end_session(self) -> bool:
        """See ``RsiResponder.end_session``."""
        if self._control["armed"]:
            return False
        self._control["end_seq"] += 1.0
        return True

    def subscribe(self, maxlen: int = 0) -> FrameRing:
        """Answered cycles from now on (``maxlen`` is the shared ring's, fixed)."""
        return FrameRing(self._counters, self._frames, self.tag)

    def unsubscribe(self, ring: FrameRing) -> None:
        """Nothing to release: a ring view holds no resources."""

    @property
    def foreign_count(self) -> int:
        """See ``RsiResponder.foreign_count`` (one read of shared memory)."""
        return int(self._counters["foreign"])

    @property
    def stats(self) -> RsiStats:
        k = self._counters.copy()  # one record: the fields below from the same moment
        n = min(int(k["latency_n"]), sh.LATENCY_RING)
        p50, p99, p999, lmax = _percentiles(self._latency[:n])
        has_frame = k["frame_n"] > 0
        error = self._shared.read_text("error") or None
        if self._last_error is not None:
            error = self._last_error
        period = _number(k["period_s"], float)
        step = _number(k["ipoc_step"])
        ip = int(k["peer_ip"])
        peer = None
        if ip:
            host = ".".join(str((ip >> s) & 255) for s in (24, 16, 8, 0))
            peer = (host, int(k["peer_port"]))
        bits = int(k["missing"])
        return RsiStats(
            cycles=int(k["cycles"]),
            malformed=int(k["malformed"]),
            late_replies=int(k["late"]),
            ipoc_gaps=int(k["gaps"]),
            sessions=int(k["sessions"]),
            foreign=int(k["foreign"]),
            clamped=int(k["clamped"]),
            internal_errors=int(k["internal"]),
            reply_us_p50=p50,
            reply_us_p99=p99,
            reply_us_p999=p999,
            reply_us_max=lmax,
            delay=int(k["delay"]) if has_frame and k["delay"] >= 0 else None,
            last_ipoc=int(k["last_ipoc"]) if has_frame else None,
            last_actual=k["actual"].copy() if k["has_actual"] else None,
            last_rx_t=float(k["last_rx_t"]) if has_frame else None,
            last_error=error,
            estop=self._estop,
            command_t=_number(k["command_t"], float),
            command_ipoc=_number(k["command_ipoc"]),
            peer=peer,
            cycle_ms_measured=None if period is None else period * 1e3,
            ipoc_step=step,
            cycle_mismatch=cycle_mismatch(period, step, self.config.cycle_ms),
            missing=tuple(name for i, name in enumerate(EXPECTED) if bits >> i & 1),
            listening=self._address if self._serving else None,
            skipped=int(k["skipped"]),
            armed=bool(self._control["armed"]),
            last_joints=k["joints"].copy() if k["has_joints"] else None,
        )

    @property
    def pid(self) -> int | None:
        """The responder process's (also while it idles before ``start()``)."""
        return None if self._proc is None else self._proc.pid


def _number(value: float, kind: type = int):
    """A shared slot's value, None when NaN (unset)."""
    return None if math.isnan(value) else kind(value)


def _read_line(link: socket.socket, timeout_s: float) -> str:
    """The child's one-message answer within ``timeout_s`` (empty when it left or on timeout)."""
    if not select.select([link], [], [], timeout_s)[0]:
        return ""
    try:
        return link.recv(256).decode("ascii", "replace")
    except OSError:
        return ""


def _reap(proc: subprocess.Popen, link: socket.socket) -> None:
    """Close the link (an idle child leaves on it; a serving one on STOP) and wait for the
    child, terminating it after 5 s."""
    link.close()
    try:
        proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        proc.terminate()
        proc.wait(timeout=5.0)


def open_responder(
    settings: Settings, transport: UdpTransport | InProcessTransport | None = None
) -> RsiResponder | RsiResponderProcess:
    """The responder ``robot.rsi.responder`` asks for (not started): its own process for live
    UDP by default; an in-process transport always gets the synchronous ``RsiResponder``."""
    if isinstance(transport, InProcessTransport) or settings.robot.rsi.responder == "thread":
        return RsiResponder(settings, transport)
    return RsiResponderProcess(settings, transport)
