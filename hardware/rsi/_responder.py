"""The PC side of RSI: answer the peer's every datagram within its cycle, from the latest set-point.

Hot path per wake: drain what arrived, drop foreign datagrams on a source comparison (no XML),
answer the newest datagram of the session — parse, one subtraction and clamp, format, send —
no locks, no I/O but the socket, nothing that waits on vision, UI, disk or network. The
set-point is a reference swapped atomically by ``publish``; statistics are plain counters
and a latency ring read on demand.

Corrections (``robot.rsi.correction``): Cartesian ``RKorr`` (X, Y, Z mm, A, B, C deg, the
racket pose) or joint ``AK`` (A1..A6 deg, KUKA axis senses, from the joint solution the
safety envelope checked: ``RacketSetpoint.joints``). Absolute mode sends ``target − start``
every cycle (start: where RSI started); relative mode sends the remaining difference,
tracked through ``RSol`` / ``ASPos`` when the controller sends them (so lost replies heal),
else through the running total. Totals are clamped inside the controller's limits.

This module imports neither the settings nor the kinematics at load time: the responder
process (``_responder_process``) starts from a bare interpreter with numpy and this.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from ._codec import (
    KUKA_AXIS_SIGN,
    MAX_ESTR_CHARS,
    FloatArray,
    RobFrame,
    RsiProtocolError,
    SenFrame,
    build_sen,
    joints_from_kuka_deg,
    joints_to_kuka_deg,
    parse_rob,
    pose_from_mm_deg,
    pose_to_mm_deg,
)
from ._session import CURRENT, FOREIGN, NEW, CycleMeter, SessionGate
from ._transport import Address, InProcessTransport, UdpTransport

if TYPE_CHECKING:
    from core.safety import RacketSetpoint
    from core.settings import Settings

log = logging.getLogger(__name__)

_LATENCY_RING = 1 << 17  # ~9 min at 4 ms
EXPECTED = ("RIst", "AIPos", "Delay")
"""Elements every datagram should carry (``RsiStats.missing`` names those it lacked)."""


@dataclass(frozen=True)
class RsiConfig:
    """What the responder needs of the settings, as plain values (the responder process gets
    them as JSON, without importing the settings, the kinematics or numba)."""

    listen_host: str
    listen_port: int
    sen_type: str
    cycle_ms: int
    joint: bool
    relative: bool
    timeout_cycles: int
    peer: tuple[str, int | None] | None
    limit_cartesian: tuple[float, ...]  # X, Y, Z mm, A, B, C deg
    limit_axes: tuple[float, ...]  # A1..A6 deg
    axis_lower_deg: tuple[float, ...]  # the arm's axis ranges, KUKA senses
    axis_upper_deg: tuple[float, ...]
    tool_offset_m: float

    @classmethod
    def from_settings(cls, settings: Settings) -> RsiConfig:
        from core.kinematics import JOINT_LOWER, JOINT_UPPER

        rsi = settings.robot.rsi
        a, b = np.degrees(JOINT_LOWER) * KUKA_AXIS_SIGN, np.degrees(JOINT_UPPER) * KUKA_AXIS_SIGN
        return cls(
            listen_host=rsi.listen_host,
            listen_port=rsi.listen_port,
            sen_type=rsi.sen_type,
            cycle_ms=rsi.cycle_ms,
            joint=rsi.correction == "joint",
            relative=rsi.correction_mode == "relative",
            timeout_cycles=rsi.timeout_cycles,
            peer=rsi.peer_address,
            limit_cartesian=(
                *3 * [rsi.max_total_correction_mm],
                *3 * [rsi.max_total_correction_deg],
            ),
            limit_axes=tuple(rsi.max_axis_correction_deg),
            axis_lower_deg=tuple(np.minimum(a, b).tolist()),
            axis_upper_deg=tuple(np.maximum(a, b).tolist()),
            tool_offset_m=settings.robot.tool_offset_m,
        )

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> RsiConfig:
        raw = json.loads(text)
        peer = raw.pop("peer")
        tuples = {k: tuple(v) for k, v in raw.items() if isinstance(v, list)}
        return cls(**{**raw, **tuples, "peer": None if peer is None else tuple(peer)})


class RsiCycle(NamedTuple):
    """One answered RSI exchange, as subscribers receive it (``subscribe()``).

    ``t``: the datagram's arrival (monotonic s; the caller's time for ``handle``);
    ``frame``: the robot's datagram (``ipoc``, RIst in ``actual`` m / rad, AIPos in
    ``joints`` rad, ``delay``); ``correction``: the correction sent back, (6,) unrounded (the
    wire carries it to 1e-4 mm / deg) — ``RKorr`` x, y, z m and A, B, C rad, or ``AK`` joint
    angles rad in the DH sense, as ``tag`` says; ``reply_us``: arrival → reply sent, µs, and
    ``late`` when that exceeded the peer's cycle (live UDP only: a synchronous ``handle``
    answers in no time, 0.0 and False; a superseded datagram is late, its ``reply_us`` until
    the newer reply left)."""

    t: float
    frame: RobFrame
    correction: FloatArray
    reply_us: float
    late: bool
    tag: str = "RKorr"


@dataclass(frozen=True)
class RsiStats:
    """A snapshot of the responder's counters. Latencies are from the datagram's arrival
    (kernel stamp) to the reply leaving, over the last ``_LATENCY_RING`` replies (live only)."""

    cycles: int  # datagrams answered
    malformed: int
    late_replies: int  # replies later than the peer's cycle after their datagram arrived
    ipoc_gaps: int  # IPOC not rising by the peer's own step (missed or reordered datagrams)
    sessions: int  # RSI starts seen (a new source address)
    foreign: int  # datagrams from sources that do not hold the session: never answered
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
    peer: tuple[str, int] | None = None  # the current session's source
    cycle_ms_measured: float | None = None  # the peer's cycle, from arrival times
    ipoc_step: int | None = None  # the peer's IPOC increment per datagram
    cycle_mismatch: str | None = None  # why the peer's cycle disagrees with the setting
    missing: tuple[str, ...] = ()  # EXPECTED elements the last datagram lacked
    listening: tuple[str, int] | None = None  # the bound UDP address
    skipped: int = 0  # peer datagrams superseded by a newer one before they were answered
    armed: bool = False  # as told by set_armed: no new session while armed
    last_joints: FloatArray | None = None  # AIPos (6,) rad, DH sense

    @property
    def connected(self) -> bool:
        return self.last_rx_t is not None and time.monotonic() - self.last_rx_t < 0.5


def _percentiles(lat: np.ndarray) -> tuple[float, float, float, float]:
    if not len(lat):
        return 0.0, 0.0, 0.0, 0.0
    p50, p99, p999 = (float(v) for v in np.percentile(lat, [50.0, 99.0, 99.9]))
    return p50, p99, p999, float(lat.max())


def solve_joints(
    setpoint: RacketSetpoint, tool_offset_m: float, q_ref: FloatArray | None
) -> RacketSetpoint | None:
    """``setpoint`` with the limit-safe joint solution nearest ``q_ref`` (None: home), as the
    safety envelope chooses it, or None when out of reach (joint mode's fallback for a
    set-point published without joints; imports the kinematics, never in the child)."""
    from core.kinematics import HOME_JOINTS, racket_joints
    from core.safety import JOINT_MARGIN_DEG

    x, y, z = setpoint.position.tolist()
    pose = np.array([x, y, z, 0.0, setpoint.b, setpoint.c])
    ref = HOME_JOINTS if q_ref is None else q_ref
    q = racket_joints(pose, tool_offset_m, ref, math.radians(JOINT_MARGIN_DEG))
    return None if q is None else setpoint.with_joints(q)


def missing_elements(frame: RobFrame) -> tuple[str, ...]:
    present = (frame.actual is not None, frame.joints is not None, frame.delay is not None)
    return tuple(name for name, ok in zip(EXPECTED, present, strict=True) if not ok)


class RsiResponder:
    """Answers the session's ``<Rob>`` datagrams with ``<Sen>`` corrections toward the
    published set-point (see the module docstring; who holds the session: ``_session``).

    ``transport``: a ``UdpTransport`` (default: ``settings.robot.rsi`` listen address) served by
    the responder's own thread after ``start()``, or an ``InProcessTransport`` whose owner calls
    ``handle`` synchronously (the peer pin does not apply in-process). ``config`` replaces
    ``settings`` (the responder process passes one).
    """

    def __init__(
        self,
        settings: Settings | None,
        transport: UdpTransport | InProcessTransport | None = None,
        config: RsiConfig | None = None,
    ) -> None:
        if config is None:
            if settings is None:
                raise ValueError("RsiResponder: settings or config required")
            config = RsiConfig.from_settings(settings)
        self.settings = settings
        self.config = cfg = config
        self.transport = (
            transport if transport is not None else UdpTransport(cfg.listen_host, cfg.listen_port)
        )
        self.sen_type = cfg.sen_type
        self.relative = cfg.relative
        self.joint = cfg.joint
        self.tag = "AK" if cfg.joint else "RKorr"
        self.cycle_ms = cfg.cycle_ms
        self._to_si = joints_from_kuka_deg if cfg.joint else pose_from_mm_deg
        self._limit = 0.999 * np.array(cfg.limit_axes if cfg.joint else cfg.limit_cartesian)
        self._axis_lo = np.array(cfg.axis_lower_deg)
        self._axis_hi = np.array(cfg.axis_upper_deg)
        cycle_s = cfg.cycle_ms * 1e-3
        live = isinstance(self.transport, UdpTransport)
        self.gate = SessionGate(cfg.peer if live else None, cfg.timeout_cycles * cycle_s, cycle_s)
        self.meter = CycleMeter(cfg.cycle_ms)
        self._target: RacketSetpoint | None = None
        self._estop: str | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._subscribers: tuple[collections.deque, ...] = ()
        # per-session state (touched only by the serving thread)
        self._start: FloatArray | None = None  # wire units: mm / deg, or KUKA axis deg
        self._target_total: tuple[FloatArray, bool] | None = None
        self._sent_total = np.zeros(6)
        self._last_abs = np.zeros(6)
        self._last_target_sent: RacketSetpoint | None = None
        # counters
        self._cycles = self._malformed = self._late = self._skipped = 0
        self._sessions = self._clamped = self._internal = self._foreign = 0
        self._latency_us = np.zeros(_LATENCY_RING)  # the process shares its own ring here
        self._latency_n = 0
        self._last_frame: RobFrame | None = None
        self._missing: tuple[str, ...] = ()
        self._answered: RsiCycle | None = None  # the cycle just answered, not yet handed out
        self._last_rx_t: float | None = None
        self._last_error: str | None = None
        self._command_t: float | None = None
        self._command_ipoc: int | None = None

    # -- the controller side's interface ---------------------------------------------
    def publish(self, setpoint: RacketSetpoint | None) -> None:
        """Make ``setpoint`` the target from the next reply on (never blocks); None = hold.
        Joint mode needs its joints: a set-point without them is solved here (nearest the
        last target's), an unreachable one is refused (the target stays)."""
        if setpoint is not None and self.joint and setpoint.joints is None:
            solved = self.solve_joints(setpoint)
            if solved is None:
                self._last_error = f"set-point {setpoint.as_array()} unreachable: holding"
                return
            setpoint = solved
        self._target = setpoint

    def solve_joints(self, setpoint: RacketSetpoint) -> RacketSetpoint | None:
        """``setpoint`` with the joint solution nearest the last target's (or the robot's
        reported joints), or None when out of reach."""
        last, frame = self._target, self._last_frame
        q_ref = last.joints if last is not None else None
        if q_ref is None and frame is not None:
            q_ref = frame.joints
        return solve_joints(setpoint, self.config.tool_offset_m, q_ref)

    def estop(self, reason: str) -> None:
        """Latch an e-stop: every reply carries ``Error: reason`` (the robot stops) and holds."""
        self._estop = reason or "e-stop"
        log.warning("RSI e-stop: %s", self._estop)

    def clear_estop(self) -> None:
        self._estop = None

    def set_armed(self, armed: bool) -> None:
        """The runtime's arming state: while armed no new session starts (a controller
        restarting, or anyone else, is foreign until the operator disarms)."""
        self.gate.armed = bool(armed)

    def end_session(self) -> bool:
        """The controller stopped (RSI must be restarted on it): the next datagram from the
        pinned address starts a new session without waiting for the Timeout — for a
        restart the caller knows of, as the simulated rig's reset. False (nothing done) while
        armed."""
        return self.gate.end()

    def subscribe(self, maxlen: int = 4096) -> collections.deque[RsiCycle]:
        """A deque receiving an ``RsiCycle`` for every datagram of the session, after its
        reply left (oldest dropped when full) — also for one a newer datagram superseded
        before it was answered (``late``, the newer reply's correction); read it with
        ``popleft()``. Append and popleft are atomic in CPython."""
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
    def foreign_count(self) -> int:
        """Datagrams never answered because their source does not hold the session (cheap:
        read it every loop iteration; a rise while armed is a fault)."""
        return self._foreign

    @property
    def stats(self) -> RsiStats:
        n = min(self._latency_n, _LATENCY_RING)
        p50, p99, p999, lmax = _percentiles(self._latency_us[:n])
        frame = self._last_frame
        meter = self.meter
        listening = None
        if isinstance(self.transport, UdpTransport) and self.transport.is_open:
            listening = self.transport.address
        source = self.gate.source
        return RsiStats(
            cycles=self._cycles,
            malformed=self._malformed,
            late_replies=self._late,
            ipoc_gaps=meter.gaps_total,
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
            peer=tuple(source) if isinstance(source, tuple) else None,  # type: ignore[arg-type]
            cycle_ms_measured=None if meter.period_s is None else meter.period_s * 1e3,
            ipoc_step=meter.ipoc_step,
            cycle_mismatch=meter.mismatch,
            missing=self._missing,
            listening=listening,
            skipped=self._skipped,
            armed=self.gate.armed,
            last_joints=None if frame is None or frame.joints is None else frame.joints.copy(),
        )

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Listen (UDP: bind — OSError with errno when it cannot — and serve on the
        ``rsi-responder`` thread) or attach in-process; returns once listening."""
        if isinstance(self.transport, InProcessTransport):
            self.transport.attach(self)
            return
        if self._thread is not None:
            raise RuntimeError("RsiResponder: already started")
        if not self.transport.is_open:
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
        while not self._stop.is_set():
            self.serve_pending(0.05)

    def serve_pending(self, timeout_s: float, woken: Callable[[], None] | None = None) -> bool:
        """Wait up to ``timeout_s`` for datagrams, then answer the newest valid one of the
        session (older ones are superseded: the controller has moved on); foreign ones are
        counted. ``woken`` runs once datagrams are there, before they are judged (the
        responder process takes its parent's latest set-point and arming state then).
        True when a reply went out. Never raises."""
        try:
            return self._serve_batch(timeout_s, woken)
        except Exception:  # the link must outlive any one datagram
            self._internal += 1
            if self._internal <= 3:
                log.exception("RSI responder: serving failed")
            return False

    def _serve_batch(self, timeout_s: float, woken: Callable[[], None] | None) -> bool:
        transport = self.transport
        assert isinstance(transport, UdpTransport)
        pinned, others = transport.receive_batch(timeout_s)
        if not pinned and not others:
            return False
        if woken is not None:
            woken()
        now_ns, now = time.time_ns(), time.monotonic()
        gate = self.gate
        mine: list[tuple[int, bytes, Address, RobFrame | None]] = []
        for batch in (others, pinned):
            for data, source, arrival_ns in batch:
                t = now - (now_ns - arrival_ns) * 1e-9
                verdict = gate.classify(source, t)
                if verdict == FOREIGN:
                    self._foreign += 1
                    continue
                frame = None
                if verdict == NEW:  # only a valid <Rob> starts a session
                    try:
                        frame = parse_rob(data)
                    except RsiProtocolError as exc:
                        self._malformed += 1
                        self._last_error = str(exc)
                        continue
                    self._new_session(frame, source, t)
                else:
                    gate.seen(t)
                mine.append((arrival_ns, data, source, frame))
        if not mine:
            return False
        mine.sort(key=lambda m: m[0])
        while mine:
            arrival_ns, data, source, frame = mine.pop()
            if frame is None:
                try:
                    frame = parse_rob(data)
                except RsiProtocolError as exc:
                    self._malformed += 1
                    self._last_error = str(exc)
                    continue
            t = now - (now_ns - arrival_ns) * 1e-9
            correction = self._correction_or_hold(frame, t)
            transport.send(self._encode(frame, correction), source)
            sent_ns = time.time_ns()
            latency_us = max(0, sent_ns - arrival_ns) * 1e-3
            self._latency_us[self._latency_n % _LATENCY_RING] = latency_us
            self._latency_n += 1
            late = latency_us > self.meter.deadline_s * 1e6
            if late:
                self._late += 1
            cycle = self._answered
            self._answered = None
            self._superseded(mine, now, now_ns, sent_ns, cycle)
            self._meter(t, frame)
            if cycle is not None:
                self._hand_out(cycle._replace(reply_us=latency_us, late=late))
            return True
        return False

    def _superseded(
        self,
        older: list[tuple[int, bytes, Address, RobFrame | None]],
        now: float,
        now_ns: int,
        sent_ns: int,
        answer: RsiCycle | None,
    ) -> None:
        """The session's datagrams a newer one superseded (the robot has moved on: no reply
        for them), after the newer one's reply left: counted, and — what they carry is still
        the robot's state — handed out in order as late cycles with the correction in force
        (the newer reply's, ``reply_us`` until it left)."""
        self._skipped += len(older)
        for arrival_ns, data, _source, frame in older:
            try:
                frame = parse_rob(data) if frame is None else frame
            except RsiProtocolError:
                continue  # not counted malformed: it was never read as an answerable datagram
            t = now - (now_ns - arrival_ns) * 1e-9
            self._meter(t, frame)
            if answer is not None:
                self._hand_out(
                    RsiCycle(
                        t, frame, answer.correction, (sent_ns - arrival_ns) * 1e-3, True, self.tag
                    )
                )

    # -- the synchronous (in-process) path -------------------------------------------------
    def handle(self, datagram: bytes, t: float, source: object = None) -> bytes | None:
        """Answer one robot datagram received at ``t`` (monotonic or virtual s) from
        ``source``; None when it is not answered (foreign or malformed). Never raises."""
        frame = self._admit_bytes(datagram, t, source)
        if frame is None:
            return None
        reply = self._encode(frame, self._correction_or_hold(frame, t))
        self._meter(t, frame)
        self._flush_answered()
        return reply

    def handle_frame(self, frame: RobFrame, t: float, source: object = None) -> SenFrame | None:
        """:meth:`handle` for an already decoded datagram, answered with the reply's content
        (the in-process transport's path: no XML either way). Never raises."""
        self._answered = None
        if not self._admit(frame, t, source):
            return None
        correction = self._correction_or_hold(frame, t)
        self._meter(t, frame)
        self._flush_answered()
        estr = self._estr()
        si = self._to_si(correction)
        return SenFrame(
            frame.ipoc,
            self.sen_type,
            None if self.joint else si,
            None if estr is None else estr[:MAX_ESTR_CHARS],
            si if self.joint else None,
        )

    def _admit_bytes(self, datagram: bytes, t: float, source: object) -> RobFrame | None:
        self._answered = None
        verdict = self.gate.classify(source, t)
        if verdict == FOREIGN:
            self._foreign += 1
            return None
        try:
            frame = parse_rob(datagram)
        except RsiProtocolError as exc:
            self._malformed += 1
            self._last_error = str(exc)
            if verdict == CURRENT:
                self.gate.seen(t)
            return None
        if verdict == NEW:
            self._new_session(frame, source, t)
        else:
            self.gate.seen(t)
        return frame

    def _admit(self, frame: RobFrame, t: float, source: object) -> bool:
        verdict = self.gate.classify(source, t)
        if verdict == FOREIGN:
            self._foreign += 1
            return False
        if verdict == NEW:
            self._new_session(frame, source, t)
        else:
            self.gate.seen(t)
        return True

    def _meter(self, t: float, frame: RobFrame) -> None:
        """A valid datagram of the session, in arrival order: its time and IPOC teach the
        cycle (malformed ones do not: a controller sends its cycle's datagrams)."""
        self.meter.arrival(t)
        self.meter.ipoc(frame.ipoc)

    def _flush_answered(self) -> None:
        cycle = self._answered
        if cycle is not None:
            self._answered = None
            self._hand_out(cycle)

    def _hand_out(self, cycle: RsiCycle) -> None:
        for q in self._subscribers:
            q.append(cycle)

    # -- the hot path ------------------------------------------------------------------
    def _encode(self, frame: RobFrame, correction: FloatArray) -> bytes:
        estr = self._estr()
        if estr is not None:
            self.gate.stopped = True  # the controller stops on it: this session ends
        return build_sen(frame.ipoc, correction, self.sen_type, estr, self.tag)

    def _correction_or_hold(self, frame: RobFrame, t: float) -> FloatArray:
        """The correction (6,) in wire units answering ``frame``; an internal failure holds
        (zero correction, or the last total) instead of raising."""
        try:
            return self._correction(frame, t)
        except Exception as exc:  # the link must survive anything; count it and hold
            self._internal += 1
            self._last_error = f"internal: {type(exc).__name__}: {exc}"
            if self._internal <= 3:
                log.exception("RSI responder: reply failed")
            return np.zeros(6) if self.relative else self._last_abs

    def _estr(self) -> str | None:
        return None if self._estop is None else f"Error: {self._estop}"

    def _coordinates(self, frame: RobFrame, commanded: bool) -> FloatArray | None:
        """The frame's set-point (``commanded``: RSol / ASPos, falling back to the actual
        RIst / AIPos) or actual pose, in wire units."""
        if self.joint:
            q = frame.joint_setpoints if commanded else None
            q = frame.joints if q is None else q
            return None if q is None else joints_to_kuka_deg(q)
        p = frame.commanded if commanded else None
        p = frame.actual if p is None else p
        return None if p is None else pose_to_mm_deg(p)

    def _correction(self, frame: RobFrame, t: float) -> FloatArray:
        self._cycles += 1
        self._last_frame = frame
        self._last_rx_t = t
        self._missing = missing_elements(frame)
        if self._start is None:  # some controllers send their pose only once configured
            self._start = self._coordinates(frame, commanded=True)

        target = self._target
        start = self._start
        if self._estop is not None or target is None or start is None:
            correction = np.zeros(6) if self.relative else self._last_abs
        else:
            if target is not self._last_target_sent:
                self._last_target_sent = target
                self._command_t = t
                self._command_ipoc = frame.ipoc
                self._target_total = None
            if self._target_total is None:  # once per set-point and session
                self._target_total = self._total_for(target, start)
            clipped, was_clamped = self._target_total
            if was_clamped:
                self._clamped += 1
            self._last_abs = clipped
            if self.relative:
                now = self._coordinates(frame, commanded=True)
                current = self._sent_total if now is None else self._wrap(now - start)
                correction = clipped - current
                self._sent_total = current + correction
            else:
                correction = clipped
        if self._subscribers:
            self._answered = RsiCycle(t, frame, self._to_si(correction), 0.0, False, self.tag)
        return correction

    def _wrap(self, total: FloatArray) -> FloatArray:
        """Cartesian A, B, C differences into (−180°, 180°]; axis values stay as they are."""
        if not self.joint:
            total[3:] = (total[3:] + 180.0) % 360.0 - 180.0
        return total

    def _total_for(self, target: RacketSetpoint, start: FloatArray) -> tuple[FloatArray, bool]:
        """(the total correction clamped to the limits, read-only; whether it was clamped)."""
        if self.joint:
            if target.joints is None:  # publish solves it; a direct caller may not have
                raise ValueError("joint correction: the set-point carries no joint solution")
            total = joints_to_kuka_deg(target.joints) - start
            total = self._shortest_turns(total, start)
        else:
            wanted = pose_to_mm_deg(np.array([*target.position, 0.0, target.b, target.c]))
            total = self._wrap(wanted - start)
        clipped = np.clip(total, -self._limit, self._limit)
        clipped.setflags(write=False)
        return clipped, not np.array_equal(clipped, total)

    def _shortest_turns(self, total: FloatArray, start: FloatArray) -> FloatArray:
        """Per axis the equivalent correction (± a whole turn: the same pose) of least size
        that keeps the axis in its range — the envelope's joint solution may differ from
        the robot's own by a turn of A4 or A6 when RSI started elsewhere."""
        out = total.copy()
        for i in range(6):
            best = None
            for cand in (total[i], total[i] - 360.0, total[i] + 360.0):
                if self._axis_lo[i] <= start[i] + cand <= self._axis_hi[i]:
                    if best is None or abs(cand) < abs(best):
                        best = cand
            if best is not None:
                out[i] = best
        return out

    def _new_session(self, frame: RobFrame, source: object, t: float) -> None:
        self.gate.begin(source, t)
        self.meter.reset()
        self._sessions += 1
        self._start = self._coordinates(frame, commanded=True)
        self._target_total = None  # (clipped total, clamped) of the current set-point
        self._sent_total = np.zeros(6)
        self._last_abs = np.zeros(6)
        if isinstance(self.transport, UdpTransport) and isinstance(source, tuple):
            self.transport.pin(source)
        if self._sessions > 1:
            log.info("RSI: new session from %s (IPOC %d)", source, frame.ipoc)
