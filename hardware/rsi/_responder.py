"""The PC side of RSI: answer every robot datagram within the cycle, from the latest set-point.

Hot path per datagram: parse, one subtraction and clamp, format, send — no locks, no I/O but the
socket, nothing that waits on vision, UI, disk or network. The set-point is a reference swapped
atomically by ``publish``; statistics are plain counters and a latency ring read on demand.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from core import Settings
from core.safety import RacketSetpoint

from ._codec import (
    MAX_ESTR_CHARS,
    FloatArray,
    RobFrame,
    RsiProtocolError,
    SenFrame,
    build_sen,
    parse_rob,
    pose_from_mm_deg,
    pose_to_mm_deg,
)
from ._transport import InProcessTransport, UdpTransport

log = logging.getLogger(__name__)

_LATENCY_RING = 1 << 17  # ~9 min at 4 ms


class RsiCycle(NamedTuple):
    """One answered RSI exchange, as subscribers receive it (``subscribe()``).

    ``t``: the datagram's arrival (monotonic s; the caller's time for ``handle``);
    ``frame``: the robot's datagram (RIst in ``frame.actual``, m / rad); ``correction``: the
    RKorr sent back, (6,) m / rad (unrounded; the wire carries it to 1e-4 mm / deg);
    ``reply_us``: arrival → reply sent, µs, and ``late`` when that exceeded one cycle (live
    UDP only: a synchronous ``handle`` answers in no time, 0.0 and False)."""

    t: float
    frame: RobFrame
    correction: FloatArray
    reply_us: float
    late: bool


@dataclass(frozen=True)
class RsiStats:
    """A snapshot of the responder's counters. Latencies are from the datagram's arrival
    (kernel stamp) to the reply leaving, over the last ``_LATENCY_RING`` replies (live only)."""

    cycles: int
    malformed: int
    late_replies: int  # replies later than one cycle after their datagram arrived
    ipoc_gaps: int  # IPOC not rising by exactly one cycle (missed or reordered datagrams)
    sessions: int  # RSI starts seen (a new source address)
    foreign: int  # valid datagrams from another source while the session's robot is active
    clamped: int  # corrections cut to the controller's total-correction limits
    internal_errors: int
    reply_us_p50: float
    reply_us_p99: float
    reply_us_p999: float
    reply_us_max: float
    delay: int | None  # the controller's own late counter (<Delay D>)
    last_ipoc: int | None
    last_actual: FloatArray | None  # RIst (6,) m / rad
    last_rx_t: float | None  # monotonic s
    last_error: str | None
    estop: str | None
    command_t: float | None  # when a reply first carried the latest published set-point
    command_ipoc: int | None  # ... and the IPOC it answered (the controller's clock, ms)

    @property
    def connected(self) -> bool:
        return self.last_rx_t is not None and time.monotonic() - self.last_rx_t < 0.5


class RsiResponder:
    """Answers ``<Rob>`` datagrams with ``<Sen>`` corrections toward the published set-point.

    ``transport``: a ``UdpTransport`` (default: ``settings.robot.rsi`` listen address) served by
    the responder's own thread after ``start()``, or an ``InProcessTransport`` whose owner calls
    ``handle`` synchronously. Absolute mode sends ``target − start pose`` every cycle; relative
    mode sends the remaining difference to ``target``, tracked through ``RSol`` when the
    controller sends it (so lost replies heal), else through the running total.
    """

    def __init__(
        self, settings: Settings, transport: UdpTransport | InProcessTransport | None = None
    ) -> None:
        rsi = settings.robot.rsi
        self.settings = settings
        self.transport = (
            transport if transport is not None else UdpTransport(rsi.listen_host, rsi.listen_port)
        )
        self.sen_type = rsi.sen_type
        self.relative = rsi.correction_mode == "relative"
        self.cycle_ms = rsi.cycle_ms
        self._limit = np.array(
            3 * [rsi.max_total_correction_mm * 0.999] + 3 * [rsi.max_total_correction_deg * 0.999]
        )
        self._target: RacketSetpoint | None = None
        self._estop: str | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._subscribers: tuple[collections.deque, ...] = ()
        # per-session state (touched only by the serving thread)
        self._source: object = None
        self._start_mm_deg: FloatArray | None = None
        self._target_total: tuple[FloatArray, bool] | None = None
        self._sent_total = np.zeros(6)
        self._last_abs = np.zeros(6)
        self._last_target_sent: RacketSetpoint | None = None
        # counters
        self._cycles = self._malformed = self._late = self._gaps = 0
        self._sessions = self._clamped = self._internal = self._foreign = 0
        # a new source takes over only after the current one fell silent this long (an RSI
        # restart comes from a new port; a stray datagram mid-session must not reset the start)
        self._handover_s = 3 * rsi.cycle_ms * 1e-3
        self._latency_us = np.zeros(_LATENCY_RING)
        self._latency_n = 0
        self._last_frame: RobFrame | None = None
        self._answered: RsiCycle | None = None  # the cycle just answered, not yet handed out
        self._last_rx_t: float | None = None
        self._last_error: str | None = None
        self._command_t: float | None = None
        self._command_ipoc: int | None = None

    # -- the controller side's interface ---------------------------------------------
    def publish(self, setpoint: RacketSetpoint | None) -> None:
        """Make ``setpoint`` the target from the next reply on (never blocks); None = hold."""
        self._target = setpoint

    def estop(self, reason: str) -> None:
        """Latch an e-stop: every reply carries ``Error: reason`` (the robot stops) and holds."""
        self._estop = reason or "e-stop"
        log.warning("RSI e-stop: %s", self._estop)

    def clear_estop(self) -> None:
        self._estop = None

    def subscribe(self, maxlen: int = 4096) -> collections.deque[RsiCycle]:
        """A deque receiving an ``RsiCycle`` for every datagram answered (oldest dropped when
        full), after its reply left; read it with ``popleft()``. Append and popleft are atomic
        in CPython."""
        q: collections.deque = collections.deque(maxlen=maxlen)
        self._subscribers = (*self._subscribers, q)
        return q

    def unsubscribe(self, q: collections.deque) -> None:
        self._subscribers = tuple(s for s in self._subscribers if s is not q)

    @property
    def address(self) -> tuple[str, int]:
        """Bound UDP (host, port) of a live responder."""
        if not isinstance(self.transport, UdpTransport):
            raise RuntimeError("RsiResponder: in-process transport has no address")
        return self.transport.address

    @property
    def stats(self) -> RsiStats:
        n = min(self._latency_n, _LATENCY_RING)
        lat = self._latency_us[:n]
        if n:
            p50, p99, p999 = (float(v) for v in np.percentile(lat, [50.0, 99.0, 99.9]))
            lmax = float(lat.max())
        else:
            p50 = p99 = p999 = lmax = 0.0
        frame = self._last_frame
        return RsiStats(
            cycles=self._cycles,
            malformed=self._malformed,
            late_replies=self._late,
            ipoc_gaps=self._gaps,
            sessions=self._sessions,
            foreign=self._foreign,
            clamped=self._clamped,
            internal_errors=self._internal,
            reply_us_p50=p50,
            reply_us_p99=p99,
            reply_us_p999=p999,
            reply_us_max=lmax,
            delay=None if frame is None else frame.delay,
            last_ipoc=None if frame is None else frame.ipoc,
            last_actual=None if frame is None or frame.actual is None else frame.actual.copy(),
            last_rx_t=self._last_rx_t,
            last_error=self._last_error,
            estop=self._estop,
            command_t=self._command_t,
            command_ipoc=self._command_ipoc,
        )

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Listen (UDP: bind and serve on the ``rsi-responder`` thread) or attach in-process."""
        if isinstance(self.transport, InProcessTransport):
            self.transport.attach(self)
            return
        if self._thread is not None:
            raise RuntimeError("RsiResponder: already started")
        self.transport.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="rsi-responder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and close the socket; idempotent."""
        if isinstance(self.transport, InProcessTransport):
            self.transport.detach()
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.transport.close()

    def __enter__(self) -> RsiResponder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _serve(self) -> None:
        transport = self.transport
        assert isinstance(transport, UdpTransport)
        while not self._stop.is_set():
            try:
                got = transport.receive(0.05)
                if got is not None:
                    self.serve_one(*got)
            except Exception:  # the link must outlive any one datagram
                self._internal += 1
                if self._internal <= 3:
                    log.exception("RSI responder: serving a datagram failed")

    def serve_one(self, data: bytes, addr: tuple[str, int], arrival_ns: int) -> None:
        """Answer one UDP datagram that arrived at ``arrival_ns`` (``time.time_ns`` clock);
        subscribers get the cycle once the reply is sent, with its measured latency."""
        t = time.monotonic() - max(0, time.time_ns() - arrival_ns) * 1e-9
        reply = self._answer(data, t, addr)
        if reply is None:
            return
        assert isinstance(self.transport, UdpTransport)
        self.transport.send(reply, addr)
        latency_us = max(0, time.time_ns() - arrival_ns) * 1e-3
        self._latency_us[self._latency_n % _LATENCY_RING] = latency_us
        self._latency_n += 1
        late = latency_us > self.cycle_ms * 1e3
        if late:
            self._late += 1
        cycle = self._answered
        if cycle is not None:
            self._answered = None
            self._hand_out(cycle._replace(reply_us=latency_us, late=late))

    # -- the hot path ------------------------------------------------------------------
    def handle(self, datagram: bytes, t: float, source: object = None) -> bytes | None:
        """Answer one robot datagram received at ``t`` (monotonic or virtual s) from
        ``source``; None when it cannot be answered (malformed). Never raises."""
        reply = self._answer(datagram, t, source)
        cycle = self._answered
        if cycle is not None:
            self._answered = None
            self._hand_out(cycle)
        return reply

    def _hand_out(self, cycle: RsiCycle) -> None:
        for q in self._subscribers:
            q.append(cycle)

    def handle_frame(self, frame: RobFrame, t: float, source: object = None) -> SenFrame | None:
        """:meth:`handle` for an already decoded datagram, answered with the reply's content
        (the in-process transport's path: no XML either way). Never raises."""
        self._answered = None
        correction = self._correction_or_hold(frame, t, source)
        if correction is None:
            return None
        cycle = self._answered
        if cycle is not None:
            self._answered = None
            self._hand_out(cycle)
        estr = self._estr()
        return SenFrame(
            frame.ipoc,
            self.sen_type,
            pose_from_mm_deg(correction),
            None if estr is None else estr[:MAX_ESTR_CHARS],
        )

    def _answer(self, datagram: bytes, t: float, source: object) -> bytes | None:
        """``handle`` without handing the cycle to subscribers (left in ``_answered``)."""
        self._answered = None
        try:
            frame = parse_rob(datagram)
        except RsiProtocolError as exc:
            self._malformed += 1
            self._last_error = str(exc)
            return None
        correction = self._correction_or_hold(frame, t, source)
        if correction is None:
            return None
        return build_sen(frame.ipoc, correction, self.sen_type, self._estr())

    def _correction_or_hold(self, frame: RobFrame, t: float, source: object) -> FloatArray | None:
        """The RKorr (6,) mm / deg answering ``frame``, None when it is not to be answered;
        an internal failure holds (zero correction, or the last total) instead of raising."""
        try:
            return self._correction(frame, t, source)
        except Exception as exc:  # the link must survive anything; count it and hold
            self._internal += 1
            self._last_error = f"internal: {type(exc).__name__}: {exc}"
            if self._internal <= 3:
                log.exception("RSI responder: reply failed")
            return np.zeros(6) if self.relative else self._last_abs

    def _estr(self) -> str | None:
        return None if self._estop is None else f"Error: {self._estop}"

    def _correction(self, frame: RobFrame, t: float, source: object) -> FloatArray | None:
        last = self._last_frame
        if last is not None and source != self._source:
            if self._last_rx_t is not None and t - self._last_rx_t < self._handover_s:
                self._foreign += 1
                return None
        if source != self._source or last is None:
            self._new_session(frame, source)
        elif frame.ipoc - last.ipoc != self.cycle_ms:
            self._gaps += 1
        self._cycles += 1
        self._last_frame = frame
        self._last_rx_t = t

        target = self._target
        if self._estop is not None or target is None or self._start_mm_deg is None:
            correction = np.zeros(6) if self.relative else self._last_abs
        else:
            if target is not self._last_target_sent:
                self._last_target_sent = target
                self._command_t = t
                self._command_ipoc = frame.ipoc
                self._target_total = None
            if self._target_total is None:  # once per set-point and session
                wanted = pose_to_mm_deg(np.array([*target.position, 0.0, target.b, target.c]))
                total = wanted - self._start_mm_deg
                total[3:] = (total[3:] + 180.0) % 360.0 - 180.0
                clipped = np.clip(total, -self._limit, self._limit)
                clipped.setflags(write=False)
                self._target_total = (clipped, not np.array_equal(clipped, total))
            clipped, was_clamped = self._target_total
            if was_clamped:
                self._clamped += 1
            self._last_abs = clipped
            if self.relative:
                if frame.commanded is not None:
                    current = pose_to_mm_deg(frame.commanded) - self._start_mm_deg
                    current[3:] = (current[3:] + 180.0) % 360.0 - 180.0
                else:
                    current = self._sent_total
                correction = clipped - current
                self._sent_total = current + correction
            else:
                correction = clipped
        if self._subscribers:
            self._answered = RsiCycle(t, frame, pose_from_mm_deg(correction), 0.0, False)
        return correction

    def _new_session(self, frame: RobFrame, source: object) -> None:
        self._source = source
        self._sessions += 1
        start = frame.commanded if frame.commanded is not None else frame.actual
        self._start_mm_deg = None if start is None else pose_to_mm_deg(start)
        self._target_total = None  # (clipped total, clamped) of the current set-point
        self._sent_total = np.zeros(6)
        self._last_abs = np.zeros(6)
        if self._sessions > 1:
            log.info("RSI: new session from %s (IPOC %d)", source, frame.ipoc)
