"""A simulated KUKA controller speaking RSI (SPEC Sec. 4.1–4.3, 5 "Robot"): the robot side.

It sends ``<Rob>`` every cycle, counts late or missing replies in ``Delay`` and stops with
RSITimeout after ``timeout_cycles`` of them in a row (RSI XML's consecutive-late criterion;
the percentage-over-a-window criterion is not modelled); a late, missing or malformed reply
(one without the correction element its configuration reads) repeats the last correction, as
``HOLDON="1"`` does — in relative mode the last increment is applied again. It stops on an
``Error:`` EStr, on a total correction beyond its limits (POSCORR / AXISCORR) and on a pose
the arm cannot take; a stopped controller stays stopped until ``restart()``, which after a
limit stop first jogs the arm home (what the operator does).

Corrections as ``robot.rsi.correction`` configures it: Cartesian ``RKorr`` added to the
racket pose where RSI started, or joint ``AK`` added to the joints there (the commanded
joints' forward kinematics then give the commanded pose). Motion: every new commanded pose
becomes the goal after its own dead time, then the racket approaches it as fast as speed and
acceleration limits allow, with a small random bend of the path and speed per command;
joints from inverse kinematics. Every motion step goes to a ring the simulated world reads
the racket's path from (``track``).

Batch: the owner calls ``step(t)`` each cycle and hands the reply to ``receive`` (or, without
the XML, ``step_frame`` and ``receive_frame``). Live: ``start(address)`` runs the same on the
``sim-kuka`` thread over UDP.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core.faults import FaultPlan
from core.frames import matrix_to_abc
from core.kinematics import HOME_JOINTS, JOINT_LOWER, JOINT_UPPER, racket_joints, racket_pose
from core.settings import Settings

from ..rsi import Address, RobFrame, RsiProtocolError, SenFrame, UdpTransport, build_rob, parse_sen
from ._motion import advance_motion, pose_matrix, record_pose, track_window

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger(__name__)

_SUBSTEP_S = 0.0005  # motion integration step
_SPEED_SCATTER = 0.02  # relative per-command spread of the top speed (repeatability)
_COMMAND_EPS = 1e-7  # m / rad: smaller changes of the commanded pose are not new commands
_ZERO3 = np.zeros(3)
_HISTORY = 8192  # motion steps kept for the racket's path (≥ 4 s at _SUBSTEP_S)


@dataclass(frozen=True)
class CommandRecord:
    """Ground truth of one command: when its reply arrived, when motion towards it began, and
    when the racket was fastest while it was the goal (None while not yet known)."""

    t_received: float
    t_onset: float
    target: FloatArray  # (6,) m / rad
    t_peak: float | None
    peak_speed_m_s: float


@dataclass(frozen=True)
class ControllerStats:
    session: int
    cycles: int
    delay: int  # late or missing replies this session (the <Delay D> counter)
    consecutive_late: int
    running: bool
    stop_reason: str | None
    bad_replies: int  # unparsable or wrong Sen Type
    stale_replies: int  # IPOC not the one awaited, or later than the cycle
    lost_replies: int  # dropped by the udp-loss fault
    overruns: int  # live: ticks the controller thread itself missed (oversleeping)
    accepted: int = 0  # valid replies in time this session


class _Command:
    __slots__ = ("t_received", "t_onset", "target", "peak", "offset", "scale", "dist0")

    def __init__(
        self,
        t_received: float,
        t_onset: float,
        target: FloatArray,
        offset: FloatArray,
        scale: float,
    ) -> None:
        self.t_received, self.t_onset, self.target = t_received, t_onset, target
        self.peak = np.zeros(2)  # top speed while this was the goal, and when
        self.offset, self.scale = offset, scale
        self.dist0 = 0.0

    def record(self) -> CommandRecord:
        speed, t_peak = float(self.peak[0]), float(self.peak[1])
        return CommandRecord(
            self.t_received, self.t_onset, self.target.copy(), t_peak if speed > 0 else None, speed
        )


class SimKukaController:
    """The robot side of RSI with a motion model; see the module docstring."""

    def __init__(
        self,
        settings: Settings,
        rng: np.random.Generator | None = None,
        faults: FaultPlan | None = None,
    ) -> None:
        r, rsi = settings.robot, settings.robot.rsi
        self.settings = settings
        self.rng = rng if rng is not None else np.random.default_rng(settings.sim.seed)
        self.faults = faults if faults is not None else FaultPlan()  # udp-loss, deadtime-jitter
        self.cycle_s = rsi.cycle_ms * 1e-3
        self.cycle_ms = rsi.cycle_ms
        self.relative = rsi.correction_mode == "relative"
        self.joint = rsi.correction == "joint"
        self.sen_type = rsi.sen_type
        self.timeout_cycles = rsi.timeout_cycles
        self._limit = np.array(
            3 * [rsi.max_total_correction_mm * 1e-3]
            + 3 * [math.radians(rsi.max_total_correction_deg)]
        )
        self._limits = tuple((self._limit + 1e-9).tolist())
        self._axis_limits = tuple(math.radians(v) + 1e-9 for v in rsi.max_axis_correction_deg)
        self.tool_offset_m = r.tool_offset_m
        self._a_max = r.max_accel_m_s2
        self._w_max = math.radians(r.max_angular_speed_deg_s)
        self._v_max = r.max_speed_m_s
        self._idle_peak = np.zeros(2)
        self._lock = threading.RLock()
        home = np.array([*settings.work_zone.home_m, 0.0, 0.0, 0.0])
        q = self._joints_for(home, HOME_JOINTS)
        if q is None:
            raise ValueError(
                f"work_zone.home_m {settings.work_zone.home_m} is out of the arm's reach face up"
            )
        self._home, self._q_home = home, q.copy()
        self._q = q
        self._q_cmd = q.copy()
        self._pose = home.copy()  # actual racket pose (6,) m / rad
        self._pose_solved = home.copy()  # the pose self._q belongs to
        self._vel = np.zeros(3)
        self._t_motion = 0.0
        self._history = np.zeros((_HISTORY, 7))
        self._written = record_pose(self._history, 0, 0.0, self._pose)
        self._ipoc = int(self.rng.integers(1_000_000_000, 4_000_000_000))
        self.session = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._udp: UdpTransport | None = None
        self._log: collections.deque[_Command] = collections.deque(maxlen=2000)
        self._overruns = 0
        self._lost = 0
        self.restart()

    # -- RSI session ---------------------------------------------------------------------
    def restart(self) -> None:
        """(Re-)arm RSI: a new session starting at the current pose, counters cleared. After
        a stop on an axis or correction limit the arm is first jogged home (the operator's
        move), or the new session would start at the limit and stop again at once."""
        with self._lock:
            if self._stopped_on_limit():
                self._pose, self._q = self._home.copy(), self._q_home.copy()
                self._pose_solved = self._pose.copy()
                self._vel[:] = 0.0
                self._written = record_pose(
                    self._history, self._written, self._t_motion, self._pose
                )
            self.session += 1
            self.running = True
            self.stop_reason: str | None = None
            self._start = self._pose.copy()
            self._total = np.zeros(6)
            self._commanded = self._pose.copy()
            self._q_cmd = self._q.copy()
            self._pending: collections.deque[_Command] = collections.deque()
            self._active: _Command | None = None
            self._goal = self._pose.copy()
            self._awaiting: tuple[int, float] | None = None
            self._cycles = self._delay = self._consecutive = 0
            self._bad = self._stale = self._accepted = 0
            self._q_start = self._q.copy()
            self._last_correction = np.zeros(6)  # HOLDON repeats it

    def _stopped_on_limit(self) -> bool:
        reason = getattr(self, "stop_reason", None) or ""
        return reason.startswith(("axis limit", "correction limit"))

    def halt(self, reason: str, jog_m: FloatArray | None = None) -> None:
        """Stop the RSI session for ``reason`` as the controller does by itself (an axis at its
        software limit), after moving the flange by ``jog_m`` (3,) m if given: for tests of
        what the PC does when the robot stops on its own."""
        with self._lock:
            if jog_m is not None:
                self._pose = self._pose + np.concatenate([np.asarray(jog_m, float), np.zeros(3)])
            self._halt(reason)

    def _halt(self, reason: str) -> None:
        self.running = False
        self.stop_reason = reason
        self._pending.clear()
        self._active = None
        self._goal = self._pose.copy()
        self._vel[:] = 0.0  # the controller brakes the arm

    @property
    def stats(self) -> ControllerStats:
        return ControllerStats(
            self.session,
            self._cycles,
            self._delay,
            self._consecutive,
            self.running,
            self.stop_reason,
            self._bad,
            self._stale,
            self._lost,
            self._overruns,
            self._accepted,
        )

    def command_log(self) -> tuple[CommandRecord, ...]:
        """Ground truth of the recent commands (the dead-time experiment is tested on it)."""
        with self._lock:
            return tuple(c.record() for c in self._log)

    def step(self, t: float) -> bytes | None:
        """The ``<Rob>`` datagram for the cycle at ``t`` s, or None once RSI has stopped."""
        frame = self.step_frame(t)
        if frame is None:
            return None
        assert frame.actual is not None and frame.commanded is not None
        assert frame.joints is not None and frame.joint_setpoints is not None
        return build_rob(
            frame.ipoc,
            frame.actual,
            frame.commanded,
            frame.joints,
            frame.joint_setpoints,
            frame.delay or 0,
        )

    def step_frame(self, t: float) -> RobFrame | None:
        """:meth:`step` before encoding: what the ``<Rob>`` datagram carries, in SI."""
        with self._lock:
            if not self.running:
                return None
            if self._awaiting is not None:
                self._delay += 1
                self._consecutive += 1
                if self._consecutive >= self.timeout_cycles:
                    self._halt(f"RSITimeout: {self._consecutive} late or missing replies in a row")
                    return None
                if self.relative:  # HOLDON="1": the last value again (absolute: the same total)
                    self._apply(self._last_correction, self._awaiting[1])
                    if not self.running:
                        return None
            self._advance(t)
            if not np.array_equal(self._pose, self._pose_solved):  # IK only after motion
                q = self._joints_for(self._pose, self._q)
                if q is None:
                    self._halt("axis limit: the racket pose left the arm's range")
                    return None
                self._q = q
                self._pose_solved = self._pose.copy()
            self._cycles += 1
            self._ipoc += self.cycle_ms
            self._awaiting = (self._ipoc, t)
            return RobFrame(
                self._ipoc,
                "KUKA",
                self._pose.copy(),
                self._commanded.copy(),
                self._q.copy(),
                self._q_cmd.copy(),
                self._delay,
            )

    def receive(self, reply: bytes | None, t: float) -> None:
        """The PC's reply (None: nothing came) arriving at ``t`` s."""
        with self._lock:
            if not self._delivered(reply):
                return
            assert reply is not None
            try:
                sen = parse_sen(reply)
            except RsiProtocolError:
                self._bad += 1
                return
            self._accept(sen, t)

    def receive_frame(self, sen: SenFrame | None, t: float) -> None:
        """:meth:`receive` after decoding: the reply's content, in SI."""
        with self._lock:
            if self._delivered(sen):
                assert sen is not None
                self._accept(sen, t)

    def _delivered(self, reply: object) -> bool:
        """A reply came while RSI runs and the udp-loss fault did not eat it."""
        if not self.running or reply is None:
            return False
        loss = self.faults.udp_loss
        if loss > 0.0 and self.rng.random() < loss:
            self._lost += 1
            return False
        return True

    def _accept(self, sen: SenFrame, t: float) -> None:
        if sen.sen_type != self.sen_type:
            self._bad += 1
            return
        if (
            self._awaiting is None
            or sen.ipoc != self._awaiting[0]
            or t - self._awaiting[1] > self.cycle_s
        ):
            self._stale += 1
            return
        if sen.estr is not None and sen.estr.startswith("Error:"):
            self._awaiting = None
            self._halt(f"EStr: {sen.estr}")
            return
        correction = sen.axes if self.joint else sen.correction
        if correction is None:  # not what RECEIVE lists: no valid reply, as if none came
            self._bad += 1
            return
        self._awaiting = None
        self._consecutive = 0
        self._accepted += 1
        self._apply(correction, t)

    def _apply(self, correction: FloatArray, t: float) -> None:
        """One correction value (RKorr m / rad or AK rad) in force from ``t``."""
        self._last_correction = correction
        total = correction if not self.relative else self._total + correction
        values = total.tolist()  # plain floats: six comparisons, not six array operations
        names = ("A1", "A2", "A3", "A4", "A5", "A6") if self.joint else "XYZABC"
        limits = self._axis_limits if self.joint else self._limits
        for name, v, limit in zip(names, values, limits, strict=True):
            if abs(v) > limit:
                self._halt(f"correction limit: total {name} correction beyond the configured limit")
                return
        if (
            max(abs(a - b) for a, b in zip(values, self._total.tolist(), strict=True))
            <= _COMMAND_EPS
        ):
            return
        self._total = total.copy()
        if self.joint:
            q_cmd = self._q_start + total
            if np.any(q_cmd < JOINT_LOWER) or np.any(q_cmd > JOINT_UPPER):
                self._halt("axis limit: commanded joints beyond an axis limit")
                return
            T = racket_pose(q_cmd, self.tool_offset_m)
            commanded = np.array([*T[:3, 3], *matrix_to_abc(T[:3, :3])])
        else:
            commanded = self._start + total
            q_cmd = self._joints_for(commanded, self._q_cmd)
            if q_cmd is None:
                self._halt("axis limit: commanded pose out of reach or beyond an axis limit")
                return
        self._commanded, self._q_cmd = commanded, q_cmd
        self._schedule(commanded, t)

    def _schedule(self, target: FloatArray, t: float) -> None:
        r = self.settings.robot
        spread = r.dead_time_jitter_s * self.rng.uniform(-1.0, 1.0)
        spread += (self.faults.deadtime_jitter_s or 0.0) * self.rng.uniform(-1.0, 1.0)
        onset = t + max(0.0, r.dead_time_s + spread)
        if self._pending:  # commands never overtake each other
            onset = max(onset, self._pending[-1].t_onset)
        offset = self.rng.normal(0.0, r.path_variation_m, 3)
        scale = 1.0 + _SPEED_SCATTER * float(self.rng.standard_normal())
        cmd = _Command(t, onset, target.copy(), offset, scale)
        self._pending.append(cmd)
        self._log.append(cmd)

    # -- motion ----------------------------------------------------------------------------
    def _joints_for(self, pose: FloatArray, q_ref: FloatArray) -> FloatArray | None:
        """Joints (6,) nearest ``q_ref`` that put the racket at ``pose`` (6,), or None."""
        return racket_joints(pose, self.tool_offset_m, q_ref)

    def _advance(self, t: float) -> None:
        """Integrate the motion to ``t`` (compiled, in ``_SUBSTEP_S`` steps), each pending
        command becoming the goal at its onset."""
        tm = self._t_motion
        pending = self._pending
        while tm < t - 1e-12:
            while pending and pending[0].t_onset <= tm + 1e-12:
                cmd = pending.popleft()
                cmd.dist0 = math.dist(cmd.target[:3], self._pose[:3])
                self._active = cmd
                self._goal = cmd.target
            t_stop = min(t, pending[0].t_onset) if pending else t
            cmd = self._active
            if cmd is None:
                offset, dist0, v_top, peak = _ZERO3, 0.0, self._v_max, self._idle_peak
            else:
                offset, dist0, v_top, peak = (
                    cmd.offset,
                    cmd.dist0,
                    self._v_max * cmd.scale,
                    cmd.peak,
                )
            tm, self._written = advance_motion(
                self._pose, self._vel, tm, t_stop, self._goal, offset, dist0, v_top,
                self._a_max, self._w_max, _SUBSTEP_S, peak, self._history, self._written,
            )  # fmt: skip
        self._t_motion = tm

    def track(self, t0: float, t1: float) -> FloatArray:
        """The racket's path over ``[t0, t1]`` s: samples (M, 7) of ``t, face centre (3),
        face normal (3)`` (world frame) bracketing the interval, linear in between — the
        simulated world's ``RacketTrack``. Moves the arm's own clock on to ``t1`` if behind."""
        with self._lock:
            self._advance(t1)
            return track_window(self._history, self._written, t0, t1)

    def racket_pose_at(self, t: float) -> FloatArray:
        """``T_world_racket`` (4, 4) at ``t`` s (world frame), for ball–racket contact."""
        with self._lock:
            self._advance(t)
            out = np.empty((4, 4))
            pose_matrix(self._pose, self._vel, max(0.0, self._t_motion - t), out)  # just behind
            return out

    def racket_velocity_at(self, t: float) -> FloatArray:
        """(3,) racket face centre velocity, m/s, world frame, at ``t`` s."""
        with self._lock:
            self._advance(t)
            return self._vel.copy()

    @property
    def joints(self) -> FloatArray:
        """(6,) rad at the last cycle."""
        with self._lock:
            return self._q.copy()

    # -- live --------------------------------------------------------------------------------
    def start(self, address: Address, clock: Callable[[], float] = time.monotonic) -> None:
        """Send to the responder at ``address`` every cycle from the ``sim-kuka`` thread,
        from a fresh source port (as a real controller does per RSI start)."""
        if self._thread is not None:
            raise RuntimeError("SimKukaController: already started")
        self._udp = UdpTransport("127.0.0.1", 0)
        self._udp.open()
        self._stop.clear()
        with self._lock:
            self._t_motion = clock()
            self._written = record_pose(self._history, self._written, self._t_motion, self._pose)
        self._thread = threading.Thread(
            target=self._run, args=(address, clock), name="sim-kuka", daemon=True
        )
        self._thread.start()

    @property
    def local_address(self) -> Address | None:
        """Live: the (host, port) the controller sends from (a new port per session)."""
        udp = self._udp
        return None if udp is None or not udp.is_open else udp.address

    def send_raw(self, data: bytes, address: Address) -> None:
        """Live: send arbitrary bytes from the controller's own socket (tests and the bench
        mix malformed datagrams into the robot's stream)."""
        if self._udp is None:
            raise RuntimeError("SimKukaController: not started")
        self._udp.send(data, address)

    def stop(self) -> None:
        """Stop the live thread and close its socket; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._udp is not None:
            self._udp.close()
            self._udp = None

    def _take(self, got: tuple[bytes, Address, int] | None, clock: Callable[[], float]) -> bool:
        """A received reply, at its arrival time (kernel stamp) on ``clock``; False if none."""
        if got is None:
            return False
        data, _addr, arrival_ns = got
        self.receive(data, clock() - max(0, time.time_ns() - arrival_ns) * 1e-9)
        return True

    def _run(self, address: Address, clock: Callable[[], float]) -> None:
        udp = self._udp
        assert udp is not None
        next_tick = clock()
        session = self.session
        while not self._stop.is_set():
            if self.session != session:  # restarted: RSI sends from a fresh port, as a real one
                session = self.session
                udp.close()
                udp.open()
            now = clock()
            if now < next_tick:
                self._take(udp.receive(next_tick - now), clock)
                continue
            # the tick: first every reply already here (this thread may have woken late to
            # read it; its kernel stamp judges whether it came in time)
            while self._take(udp.receive(0.0), clock):
                pass
            if now - next_tick > self.cycle_s:
                # this thread overslept: the missed ticks are skipped, but IPOC stays the
                # controller's clock (ms), so the PC sees a gap, as after lost datagrams
                missed = int((now - next_tick) // self.cycle_s)
                self._overruns += missed
                with self._lock:
                    self._ipoc += missed * self.cycle_ms
                next_tick += missed * self.cycle_s
            try:
                data = self.step(next_tick)
            except Exception as exc:  # a controller fault stops RSI, as on the real one
                log.exception("simulated controller: cycle failed")
                with self._lock:
                    self._halt(f"controller fault: {type(exc).__name__}: {exc}")
                data = None
            if data is not None and self.session != session:
                data = None  # restarted meanwhile: the new session sends from its fresh port
            if data is not None:
                udp.send(data, address)
                sent = clock()
                with self._lock:  # a tick this thread took late is judged from when it left:
                    awaiting = self._awaiting  # a real controller's clock never oversleeps
                    if awaiting is not None and sent > awaiting[1]:
                        self._awaiting = (awaiting[0], sent)
            next_tick += self.cycle_s
