"""The responder in its own process: same interface as ``RsiResponder``, no shared GIL.

Measured with ``juggler bench --section rsi``: on a loaded 2-core machine a responder thread
waits for the GIL behind the vision and UKF threads (Python's switch interval is 5 ms, longer
than the 4 ms cycle), so replies go late; a process answers within a fraction of a millisecond.

Parent and child share plain arrays (``multiprocessing.RawArray``), no locks, no pipes on the
hot path: the set-point under a sequence counter (written by ``publish``, read by the child
before each reply), the e-stop latch, the counters, the latency ring and a ring of answered
cycles (``RIst``, the correction sent, the reply latency) for subscribers.
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
import signal
from multiprocessing.connection import Connection

import numpy as np

from core import Settings
from core.safety import RacketSetpoint

from ._codec import RobFrame
from ._responder import _LATENCY_RING, RsiCycle, RsiResponder, RsiStats
from ._transport import InProcessTransport, UdpTransport

_FRAME_RING = 1 << 14  # ~65 s at 4 ms
# t, ipoc, delay (−1 = none), has_actual, actual (6), correction sent (6), reply_us, late
_FRAME_WIDTH = 18
_R_T, _R_IPOC, _R_DELAY, _R_HAS, _R_ACTUAL, _R_KORR, _R_US, _R_LATE = 0, 1, 2, 3, 4, 10, 16, 17
_ESTR_BYTES = 200
# control block: seq, x, y, z, b, c, has_target, estop_seq, estop_on, stop
_C_SEQ, _C_TARGET, _C_HAS, _C_ESTOP_SEQ, _C_ESTOP, _C_STOP = 0, 1, 6, 7, 8, 9
# counters: as RsiStats, then last frame
_COUNTERS = (
    "cycles", "malformed", "late", "gaps", "sessions", "clamped", "internal", "latency_n", "foreign",
    "delay", "last_ipoc", "last_rx_t", "command_t", "frame_n", "has_actual", "command_ipoc",
)  # fmt: skip
_K = {name: i for i, name in enumerate(_COUNTERS)}
_K_ACTUAL = len(_COUNTERS)
FROM_SETTINGS = -1  # realtime_priority: take robot.rsi.realtime_priority


class _Shared:
    def __init__(self, ctx) -> None:
        self.control = ctx.RawArray("d", 16)
        self.counters = ctx.RawArray("d", _K_ACTUAL + 6)
        self.latency = ctx.RawArray("d", _LATENCY_RING)
        self.frames = ctx.RawArray("d", _FRAME_RING * _FRAME_WIDTH)
        self.estr = ctx.RawArray("c", _ESTR_BYTES)
        self.error = ctx.RawArray("c", 256)

    def views(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.frombuffer(self.control, dtype=np.float64),
            np.frombuffer(self.counters, dtype=np.float64),
            np.frombuffer(self.latency, dtype=np.float64),
            np.frombuffer(self.frames, dtype=np.float64).reshape(_FRAME_RING, _FRAME_WIDTH),
        )


def raise_priority(priority: int | None) -> str:
    """Ask the OS to run the calling process/thread first when it wakes (Linux SCHED_FIFO,
    else a lower nice value); returns what was granted. Safe for code that blocks between
    short bursts, as the RSI loops do; never used for busy loops."""
    if priority is None:
        return "default"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (AttributeError, OSError):
        pass
    try:
        os.nice(-10)
        return "nice -10"
    except OSError:
        return "default"


def _child(
    settings_json: str,
    host: str,
    port: int,
    shared: _Shared,
    ready: Connection,
    priority: int | None,
) -> None:
    # Ctrl-C reaches the whole process group; the parent stops the link in order (disarm
    # first), so the responder must not die on it by itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    scheduling = raise_priority(priority)
    settings = Settings.model_validate_json(settings_json)
    responder = RsiResponder(settings, UdpTransport(host, port))
    control, counters, latency, frames = shared.views()
    try:
        address = responder.transport.open()
    except OSError as exc:
        ready.send(("error", (exc.errno or 0, f"cannot listen on {host}:{port}: {exc.strerror}")))
        return
    responder._latency_us = latency  # replies stamp their latency straight into shared memory
    gc.freeze()  # long-lived objects out of the collector's way
    ready.send(("ok", (address, scheduling)))
    ready.close()
    seq = estop_seq = -1.0
    transport = responder.transport
    answered = responder.subscribe(maxlen=4)  # serve_one hands out at most one cycle
    parent_pid = os.getppid()
    try:
        # a parent killed outright (kill -9) never sets STOP: leave with it, freeing the port
        while control[_C_STOP] == 0.0 and os.getppid() == parent_pid:
            s1 = control[_C_SEQ]
            if s1 != seq and s1 % 2 == 0:
                values = control[_C_TARGET:_C_HAS].copy()
                has = control[_C_HAS]
                if control[_C_SEQ] == s1:
                    seq = s1
                    responder.publish(
                        RacketSetpoint(values[:3], values[3], values[4]) if has else None
                    )
            if control[_C_ESTOP_SEQ] != estop_seq:
                estop_seq = control[_C_ESTOP_SEQ]
                if control[_C_ESTOP]:
                    responder.estop(shared.estr.value.decode("ascii", "replace"))
                else:
                    responder.clear_estop()
            got = transport.receive(0.02)
            if got is None:
                continue
            responder.serve_one(*got)
            cycle = answered.popleft() if answered else None
            _export(responder, counters, frames, shared, cycle)
    finally:
        transport.close()


def _export(
    r: RsiResponder,
    counters: np.ndarray,
    frames: np.ndarray,
    shared: _Shared,
    cycle: RsiCycle | None,
) -> None:
    if cycle is not None:
        frame = cycle.frame
        n = int(counters[_K["frame_n"]])
        row = frames[n % _FRAME_RING]
        row[_R_T] = cycle.t
        row[_R_IPOC] = frame.ipoc
        row[_R_DELAY] = -1 if frame.delay is None else frame.delay
        row[_R_HAS] = frame.actual is not None
        if frame.actual is not None:
            row[_R_ACTUAL:_R_KORR] = frame.actual
            counters[_K_ACTUAL : _K_ACTUAL + 6] = frame.actual
        row[_R_KORR:_R_US] = cycle.correction
        row[_R_US] = cycle.reply_us
        row[_R_LATE] = cycle.late
        counters[_K["has_actual"]] = frame.actual is not None
        counters[_K["delay"]] = row[_R_DELAY]
        counters[_K["last_ipoc"]] = frame.ipoc
        counters[_K["last_rx_t"]] = cycle.t
        counters[_K["frame_n"]] = n + 1  # last: the row is complete before readers see it
    counters[_K["cycles"]] = r._cycles
    counters[_K["malformed"]] = r._malformed
    counters[_K["late"]] = r._late
    counters[_K["gaps"]] = r._gaps
    counters[_K["sessions"]] = r._sessions
    counters[_K["clamped"]] = r._clamped
    counters[_K["internal"]] = r._internal
    counters[_K["foreign"]] = r._foreign
    counters[_K["latency_n"]] = r._latency_n
    counters[_K["command_t"]] = np.nan if r._command_t is None else r._command_t
    counters[_K["command_ipoc"]] = np.nan if r._command_ipoc is None else r._command_ipoc
    if r._last_error is not None:
        shared.error.value = r._last_error.encode("ascii", "replace")[:255]


class FrameRing:
    """A subscriber's view of the child's ring of answered cycles: ``popleft()`` → an
    ``RsiCycle`` like the thread responder's deque gives (its ``frame`` carries IPOC, ``RIst``
    and ``Delay`` only); IndexError when none is new."""

    def __init__(self, counters: np.ndarray, frames: np.ndarray) -> None:
        self._counters, self._frames = counters, frames
        self._next = int(counters[_K["frame_n"]])

    def __len__(self) -> int:
        return int(self._counters[_K["frame_n"]]) - self._next

    def popleft(self) -> RsiCycle:
        newest = int(self._counters[_K["frame_n"]])
        if self._next >= newest:
            raise IndexError("no new frame")
        self._next = max(self._next, newest - _FRAME_RING + 1)  # overrun: skip the lost ones
        row = self._frames[self._next % _FRAME_RING].copy()
        self._next += 1
        actual = row[_R_ACTUAL:_R_KORR] if row[_R_HAS] else None
        delay = None if row[_R_DELAY] < 0 else int(row[_R_DELAY])
        frame = RobFrame(int(row[_R_IPOC]), "", actual, None, None, None, delay)
        return RsiCycle(
            float(row[_R_T]), frame, row[_R_KORR:_R_US], float(row[_R_US]), bool(row[_R_LATE])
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
        self.host = transport.host if transport is not None else rsi.listen_host
        self.port = transport.port if transport is not None else rsi.listen_port
        self._ctx = mp.get_context("spawn")
        self._shared = _Shared(self._ctx)
        self._control, self._counters, self._latency, self._frames = self._shared.views()
        self._counters[_K["command_t"]] = np.nan
        self._counters[_K["command_ipoc"]] = np.nan
        self._proc: mp.process.BaseProcess | None = None
        self._address: tuple[str, int] | None = None
        self._estop: str | None = None
        self.realtime_priority = (
            rsi.realtime_priority if realtime_priority == FROM_SETTINGS else realtime_priority
        )
        self.scheduling: str | None = None

    def start(self, timeout_s: float = 30.0) -> None:
        """Spawn the responder process and wait until it listens."""
        if self._proc is not None:
            raise RuntimeError("RsiResponderProcess: already started")
        parent, child = self._ctx.Pipe(duplex=False)
        self._control[_C_STOP] = 0.0
        self._proc = self._ctx.Process(
            target=_child,
            args=(
                self.settings.model_dump_json(),
                self.host,
                self.port,
                self._shared,
                child,
                self.realtime_priority,
            ),
            name="rsi-responder",
            daemon=True,
        )
        self._proc.start()
        child.close()
        try:
            if not parent.poll(timeout_s):
                raise RuntimeError("RSI responder process did not start in time")
            status, value = parent.recv()
        except (EOFError, RuntimeError):
            self.stop()
            raise RuntimeError("RSI responder process failed to start") from None
        finally:
            parent.close()
        if status != "ok":
            self.stop()
            raise OSError(*value)
        address, self.scheduling = value
        self._address = tuple(address)

    def stop(self) -> None:
        """Stop the process (it closes its socket); idempotent."""
        self._control[_C_STOP] = 1.0
        if self._proc is not None:
            self._proc.join(timeout=5.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout=5.0)
            self._proc = None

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
        """Swap the target (sequence-counter write, never blocks); None = hold."""
        c = self._control
        c[_C_SEQ] += 1.0  # odd: being written
        if setpoint is None:
            c[_C_HAS] = 0.0
        else:
            c[_C_TARGET:_C_HAS] = (*setpoint.position, setpoint.b, setpoint.c)
            c[_C_HAS] = 1.0
        c[_C_SEQ] += 1.0

    def estop(self, reason: str) -> None:
        self._estop = reason or "e-stop"
        self._shared.estr.value = self._estop.encode("ascii", "replace")[: _ESTR_BYTES - 1]
        self._control[_C_ESTOP] = 1.0
        self._control[_C_ESTOP_SEQ] += 1.0

    def clear_estop(self) -> None:
        self._estop = None
        self._control[_C_ESTOP] = 0.0
        self._control[_C_ESTOP_SEQ] += 1.0

    def subscribe(self, maxlen: int = 0) -> FrameRing:
        """Answered cycles from now on (``maxlen`` is the shared ring's, fixed)."""
        return FrameRing(self._counters, self._frames)

    def unsubscribe(self, ring: FrameRing) -> None:
        """Nothing to release: a ring view holds no resources."""

    @property
    def stats(self) -> RsiStats:
        k = self._counters
        n = min(int(k[_K["latency_n"]]), _LATENCY_RING)
        lat = self._latency[:n]
        if n:
            p50, p99, p999 = (float(v) for v in np.percentile(lat, [50.0, 99.0, 99.9]))
            lmax = float(lat.max())
        else:
            p50 = p99 = p999 = lmax = 0.0
        has_frame = k[_K["frame_n"]] > 0
        cmd_t = float(k[_K["command_t"]])
        cmd_ipoc = float(k[_K["command_ipoc"]])
        error = self._shared.error.value.decode("ascii", "replace") or None
        return RsiStats(
            cycles=int(k[_K["cycles"]]),
            malformed=int(k[_K["malformed"]]),
            late_replies=int(k[_K["late"]]),
            ipoc_gaps=int(k[_K["gaps"]]),
            sessions=int(k[_K["sessions"]]),
            foreign=int(k[_K["foreign"]]),
            clamped=int(k[_K["clamped"]]),
            internal_errors=int(k[_K["internal"]]),
            reply_us_p50=p50,
            reply_us_p99=p99,
            reply_us_p999=p999,
            reply_us_max=lmax,
            delay=int(k[_K["delay"]]) if has_frame and k[_K["delay"]] >= 0 else None,
            last_ipoc=int(k[_K["last_ipoc"]]) if has_frame else None,
            last_actual=k[_K_ACTUAL : _K_ACTUAL + 6].copy() if k[_K["has_actual"]] else None,
            last_rx_t=float(k[_K["last_rx_t"]]) if has_frame else None,
            last_error=error,
            estop=self._estop,
            command_t=None if np.isnan(cmd_t) else cmd_t,
            command_ipoc=None if np.isnan(cmd_ipoc) else int(cmd_ipoc),
        )

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid


def open_responder(
    settings: Settings, transport: UdpTransport | InProcessTransport | None = None
) -> RsiResponder | RsiResponderProcess:
    """The responder ``robot.rsi.responder`` asks for (not started): a process for live UDP
    by default; an in-process transport always gets the synchronous ``RsiResponder``."""
    if isinstance(transport, InProcessTransport) or settings.robot.rsi.responder == "thread":
        return RsiResponder(settings, transport)
    return RsiResponderProcess(settings, transport)
