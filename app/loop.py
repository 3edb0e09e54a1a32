"""The real-time loop, independent of the clock that drives it (live threads or batch events).

    frame → detection/triangulation → predictor → controllers → safety envelope → link

:class:`ControlLoop` is called by its driver: ``on_frame`` (rendered or real images) or
``on_measurement`` (the batch fast path: pixel centres already known) for every camera
trigger, ``on_robot`` for every robot packet seen, and ``tick`` whenever the set-point may
change (every RSI cycle in batch; at frames and stroke times live). Every stage's latency is
measured. Arming, disarming, e-stop, faults and the operator's moves of a disarmed robot
(``start_moves``: home, move test, step experiments, calibration tours) live here so both
drivers share one state machine. Only armed or moving does the loop publish set-points; any
other mode publishes None, which the link answers by holding where the robot stands.
Nothing in here blocks: the recorder only queues.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from core.control import Juggler, MoveScript, Phase
from core.events import THROW_EVENTS, EventKind, LossReason
from core.prediction import ImpactPrediction, NoPrediction
from core.safety import GapTracker, RacketSetpoint, SafetyEnvelope, Watchdog, derived_timeout
from core.settings import Settings
from core.vision import Blob, StereoMeasurement, StereoPipeline, StereoRig

from .recording import channels as msg
from .state import Mode, TransitionRefused, TunableParams
from .throws import ThrowLog

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]

PHASE_MODE = {
    Phase.WAITING: Mode.WAITING,
    Phase.TRACKING: Mode.TRACKING,
    Phase.JUGGLING: Mode.JUGGLING,
    Phase.LOST: Mode.LOST,
}
ARMED_MODES = frozenset({Mode.ARMED, Mode.WAITING, Mode.TRACKING, Mode.JUGGLING, Mode.LOST})
MOVING_MODES = ARMED_MODES | {Mode.COMMISSIONING}


class SetpointLink(Protocol):
    """What the loop needs of the robot link (``hardware.rsi.RsiResponder``)."""

    def publish(self, setpoint: RacketSetpoint | None) -> None: ...

    def estop(self, reason: str) -> None: ...


class Recorder(Protocol):
    def record(self, channel: str, t: float, payload: dict) -> bool: ...


# -- parameters ---------------------------------------------------------------------------


def params_from_settings(settings: Settings) -> TunableParams:
    """The operator-tunable subset of ``settings``."""
    c, a = settings.controller, settings.air
    return TunableParams(
        pid_kp=c.pid_kp,
        pid_ki=c.pid_ki,
        pid_kd=c.pid_kd,
        t0_s=c.t0_s,
        delta_t_s=c.delta_t_s,
        delta_z_m=c.delta_z_m,
        impact_height_m=c.impact_height_m,
        target_x_m=c.target_m[0],
        target_y_m=c.target_m[1],
        drag_coefficient=a.drag_coefficient,
        magnus_coefficient=a.magnus_coefficient,
        converge_pos_std_m=c.converge_pos_std_m,
        converge_time_std_s=c.converge_time_std_s,
        apex_height_m=c.apex_height_m,
        predictor=settings.predictor.kind,
    )


def apply_params(settings: Settings, p: TunableParams) -> Settings:
    """A copy of ``settings`` with ``p`` in force (validated again by the settings models)."""
    controller = settings.controller.model_validate(
        settings.controller.model_dump()
        | {
            "pid_kp": p.pid_kp,
            "pid_ki": p.pid_ki,
            "pid_kd": p.pid_kd,
            "t0_s": p.t0_s,
            "delta_t_s": p.delta_t_s,
            "delta_z_m": p.delta_z_m,
            "impact_height_m": p.impact_height_m,
            "target_m": (p.target_x_m, p.target_y_m),
            "converge_pos_std_m": p.converge_pos_std_m,
            "converge_time_std_s": p.converge_time_std_s,
            "apex_height_m": p.apex_height_m,
        }
    )
    air = settings.air.model_validate(
        settings.air.model_dump()
        | {"drag_coefficient": p.drag_coefficient, "magnus_coefficient": p.magnus_coefficient}
    )
    predictor = settings.predictor.model_validate(
        settings.predictor.model_dump() | {"kind": p.predictor}
    )
    return settings.model_copy(
        update={"controller": controller, "air": air, "predictor": predictor}
    )


# -- latency ------------------------------------------------------------------------------


class LatencyStats:
    """Per stage: the last value and the median of the last ``window`` values, ms.

    The medians are for people (the dashboard, ``/api/metrics``): ``snapshot`` refreshes
    them every ``refresh`` values added, not on every call. The loop takes a snapshot each
    iteration, and sorting every window each time cost the loop thread as much CPU as the
    frames themselves (py-spy: 28 % of its samples against 48 % in ``on_frame``)."""

    def __init__(self, window: int = 256, refresh: int = 256) -> None:
        self._window = window
        self._refresh = refresh
        self._values: dict[str, deque[float]] = {}
        self._medians: dict[str, float] = {}
        self._added = refresh  # the first snapshot computes them

    def add(self, stage: str, ms: float) -> None:
        q = self._values.get(stage)
        if q is None:
            q = self._values[stage] = deque(maxlen=self._window)
        q.append(ms)
        self._added += 1

    def median(self, stage: str) -> float:
        q = self._values.get(stage)
        return float(np.median(q)) if q else 0.0

    def snapshot(self) -> dict[str, float]:
        """``{stage: last_ms, stage + "_p50": median_ms}``; a median at most ``refresh``
        values old."""
        if self._added >= self._refresh:
            self._medians = {stage: float(np.median(q)) for stage, q in self._values.items()}
            self._added = 0
        out: dict[str, float] = {}
        for stage, q in self._values.items():
            out[stage] = q[-1]
            out[stage + "_p50"] = self._medians.get(stage, q[-1])
        return out


# -- the loop -----------------------------------------------------------------------------


def _blob_payload(blob: Blob | None, px: FloatArray | None, roi: bool) -> msg.Detection:
    if px is None:
        return msg.Detection(found=False, u=None, v=None, area=None, aspect=None, roi=roi)
    return msg.Detection(
        found=True,
        u=float(px[0]),
        v=float(px[1]),
        area=None if blob is None else float(blob.area_px),
        aspect=None if blob is None else float(blob.aspect),
        roi=roi,
    )


@dataclass(frozen=True)
class ModeChange:
    t: float
    mode: Mode
    reason: str


class ControlLoop:
    """One instance per run; not thread-safe (the driver serialises calls).

    ``publish_on_frame``: publish a new set-point right after each frame (live); a batch
    driver that ticks before every RSI exchange does not need it.
    """

    def __init__(
        self,
        settings: Settings,
        link: SetpointLink,
        recorder: Recorder | None = None,
        rig: StereoRig | None = None,
        publish_on_frame: bool = True,
    ) -> None:
        self.settings = settings
        self.publish_on_frame = publish_on_frame
        self.link = link
        self.recorder = recorder
        self.rig = rig if rig is not None else StereoRig.from_settings(settings.camera_rig)
        self.pipeline = StereoPipeline(self.rig, settings.camera_rig, settings.ball.radius_m)
        self.juggler = Juggler(settings)
        self.envelope = SafetyEnvelope(settings)
        limit = settings.safety.watchdog_s
        self.watchdog = Watchdog(limit or 0.25, ("camera", "robot"))
        self.robot_watchdog = Watchdog(limit or 0.25, ("robot",))  # moves: the link only
        self._gaps = {"camera": GapTracker(), "robot": GapTracker()}
        self._periods = {
            "camera": 1.0 / settings.camera_rig.rate_hz,
            "robot": settings.robot.rsi.cycle_ms * 1e-3,
        }
        self._watchdog_tuned = -math.inf
        self._retune_watchdogs(0.0)
        self.script: MoveScript | None = None
        self.move_log: list[float] = []  # times the set-point changed during the current move
        self.latency = LatencyStats()
        self.frame_done = 0.0  # perf_counter when the last frame's set-point was out
        self.mode = Mode.DISARMED
        self.mode_reason = "start"
        self.mode_changes: list[ModeChange] = []
        self.setpoint = self.envelope.home
        self.requested: FloatArray | None = None
        self._passed: RacketSetpoint | None = None  # last request the envelope let through as is
        self.refusals = 0
        self.last_refusal = ""
        self.measurement: StereoMeasurement | None = None
        self.prediction: ImpactPrediction | NoPrediction | None = None
        self.throw_id = 0
        self.throws = ThrowLog()
        self.lost_reason: LossReason | None = None  # why the juggler last lost the ball
        self.t = 0.0
        self.frames = 0
        self.errors = 0
        self.faults = 0  # disarms nobody asked for ...
        self.watchdog_trips = 0  # ... of them by the watchdog
        self._dirty = True  # something may have changed the set-point since the last tick
        self._quiet_until = -math.inf  # ... or nothing did, and nothing will before this

    def warm_up(self) -> None:
        """Run a synthetic flight through a throwaway controller, so the first real ball
        does not wait for compiled kernels to load (hundreds of ms, seconds if stale)."""
        juggler = Juggler(self.settings)
        g = self.settings.air.gravity_m_s2
        z_i = self.settings.controller.impact_height_m
        p0 = np.array([2.8, 0.0, z_i + 0.9])
        v0 = np.array([-3.0, 0.0, 2.0])
        for k in range(40):
            t = k / self.settings.camera_rig.rate_hz
            p = p0 + v0 * t - np.array([0.0, 0.0, 0.5 * g * t * t])
            juggler.on_frame(t, p)
            juggler.setpoint(t)

    # -- commands (the state machine of app.state) ---------------------------------------
    @property
    def armed(self) -> bool:
        return self.mode in ARMED_MODES

    @property
    def moving(self) -> bool:
        """Armed, or running an operator's move: set-points go to the robot."""
        return self.mode in MOVING_MODES

    def _take_over(self, t: float, start: RacketSetpoint | None, joints: FloatArray | None) -> None:
        """Begin from where the robot reports it stands (None: home, as batch runs start)."""
        self.setpoint = start if start is not None else self.envelope.home
        if joints is not None:
            self.envelope.joints = np.asarray(joints, dtype=np.float64).copy()
        self._passed = None
        self._dirty = True

    def arm(
        self, t: float, start: RacketSetpoint | None = None, joints: FloatArray | None = None
    ) -> None:
        """Disarmed → armed, the set-point taken over from ``start`` (the pose the robot
        reports, A = 0) and the envelope's joints from ``joints`` (6,) rad when given."""
        if self.mode in (Mode.ESTOPPED, Mode.FAULT):
            raise TransitionRefused(f"cannot arm while {self.mode.value}: reset first")
        if self.armed:
            raise TransitionRefused(f"already armed ({self.mode.value})")
        if self.mode is Mode.COMMISSIONING:
            raise TransitionRefused(f"cannot arm during the {self.script_name}: disarm to stop it")
        self.watchdog.reset(t)  # a grace period for both sensors
        self.juggler.reset(t)
        self.juggler.take_events()
        self._take_over(t, start, joints)
        self._set_mode(t, Mode.ARMED, "armed by operator")

    @property
    def script_name(self) -> str:
        return "" if self.script is None else self.script.name

    def start_moves(
        self, t: float, script: MoveScript, start: RacketSetpoint, joints: FloatArray | None
    ) -> None:
        """Disarmed → commissioning: the robot follows ``script`` through the envelope (work
        zone, tilt, step per cycle, joints) until it ends, a disarm, a fault or an e-stop."""
        if self.mode is not Mode.DISARMED:
            raise TransitionRefused(f"a move needs a disarmed robot (mode is {self.mode.value})")
        self.robot_watchdog.reset(t)
        self._take_over(t, start, joints)
        self.script = script
        self.move_log = []
        self._set_mode(t, Mode.COMMISSIONING, script.name)

    def disarm(self, t: float, reason: str = "disarmed by operator") -> None:
        """Armed or moving → disarmed (the robot holds where it stands); a no-op when
        already disarmed."""
        if self.mode in (Mode.ESTOPPED, Mode.FAULT):
            raise TransitionRefused(f"cannot disarm while {self.mode.value}: reset instead")
        if self.mode != Mode.DISARMED:
            self.script = None
            self._set_mode(t, Mode.DISARMED, reason)

    def estop(self, t: float, reason: str = "operator e-stop") -> None:
        """Always works: the link first, then the mode."""
        try:
            self.link.estop(reason)
        finally:
            if self.mode != Mode.ESTOPPED:
                self._set_mode(t, Mode.ESTOPPED, reason)

    def fault(self, t: float, reason: str, kind: str = "link") -> None:
        """A disarm nobody asked for (a silent sensor, the link lost, a foreign sender, the
        recorder failing): the robot holds, nothing moves until reset."""
        if self.mode not in (Mode.ESTOPPED, Mode.FAULT):
            self.faults += 1
            self.watchdog_trips += kind == "watchdog"
            self.script = None
            self._set_mode(t, Mode.FAULT, reason)
            self.record("/fault", t, msg.Fault(fault=kind, detail=reason))

    def reset(self, t: float) -> None:
        if self.mode not in (Mode.ESTOPPED, Mode.FAULT):
            raise TransitionRefused(
                f"reset only from e-stopped or fault (mode is {self.mode.value})"
            )
        self.setpoint = self.envelope.home
        self._set_mode(t, Mode.DISARMED, "reset by operator")

    def configure(self, settings: Settings, t: float) -> None:
        """New settings between frames (operator parameters)."""
        self.settings = settings
        self._dirty = True
        self.juggler.configure(settings)
        self.record("/params", t, msg.Params(params=params_from_settings(settings).model_dump()))

    # -- inputs ---------------------------------------------------------------------------
    def on_robot(self, t: float) -> None:
        """A robot packet arrived at ``t`` (the link is alive)."""
        self.watchdog.feed("robot", t)
        self.robot_watchdog.feed("robot", t)
        self._gaps["robot"].add(t)

    def _retune_watchdogs(self, t: float) -> None:
        """Derived limits (``safety.watchdog_s`` None): from each sensor's period and gaps."""
        if self.settings.safety.watchdog_s is not None or t - self._watchdog_tuned < 1.0:
            return
        self._watchdog_tuned = t
        for source, gaps in self._gaps.items():
            limit = derived_timeout(self._periods[source], gaps.quantile(0.99))
            self.watchdog.set_timeout(source, limit)
            if source == "robot":
                self.robot_watchdog.set_timeout(source, limit)

    @property
    def watchdog_limits(self) -> dict[str, float]:
        """The silence limit in force per sensor, s."""
        return {s: self.watchdog.timeout(s) for s in ("camera", "robot")}

    def hint(self, t: float) -> FloatArray | None:
        """Where the ball should be at ``t`` (for the detector's ROI), from the predictor."""
        juggler = self.juggler
        if juggler.phase is Phase.WAITING or juggler.prediction is None:
            return None
        dt = t - getattr(juggler.prediction, "t_measurement", t)
        if not 0.0 <= dt < 0.2:
            return None
        mean = juggler.predictor.mean
        if mean is None:
            return None
        x, y, z, vx, vy, vz = mean[:6].tolist()  # plain floats: six numpy operations cost more
        drop = 0.5 * self.settings.air.gravity_m_s2 * dt * dt
        return np.array([x + vx * dt, y + vy * dt, z + vz * dt - drop])

    def on_frame(
        self, t: float, left: npt.NDArray, right: npt.NDArray, now: float | None = None
    ) -> None:
        """A paired frame triggered at ``t``, processed at ``now`` (default ``t``): detect,
        triangulate, then as ``on_measurement``."""
        t0 = time.perf_counter()
        hint = self.hint(t)
        try:
            m = self.pipeline.process(left, right, hint)
        except Exception as exc:  # a broken frame must not kill the loop
            self.errors += 1
            log.warning("frame at %.3f s: vision failed: %s", t, exc)
            m = None
        self.latency.add("vision", 1e3 * (time.perf_counter() - t0))
        self._process(t, m, t0, t if now is None else now)
        self._detections(t, m, roi=hint is not None)  # after the set-point: off its path

    def on_measurement(
        self, t: float, m: StereoMeasurement | None, now: float | None = None
    ) -> None:
        """A frame triggered at ``t`` whose triangulation is already done (None: ball not
        seen), processed at ``now`` (default ``t``)."""
        t0 = time.perf_counter()
        self._process(t, m, t0, t if now is None else now)
        self._detections(t, m, roi=False)

    def tick(self, t: float) -> RacketSetpoint:
        """Compute, clamp and publish the set-point for ``t``; check the watchdog."""
        self._retune_watchdogs(t)
        return self._tick(t)

    def _tick(self, t: float) -> RacketSetpoint:
        """:meth:`tick` without re-deriving the watchdog limits (a frame's tick: the frame
        re-derives them after its set-point is out)."""
        self.t = max(self.t, t)
        if self.armed:
            why = self.watchdog.expired(t)
            if why is not None:
                self.fault(t, f"watchdog: {why}", kind="watchdog")
            elif self.mode is Mode.ARMED:
                self._set_mode(t, Mode.WAITING, "link up, waiting for a throw")
        elif self.mode is Mode.COMMISSIONING:
            why = self.robot_watchdog.expired(t)
            if why is not None:
                self.fault(t, f"watchdog: {why}", kind="watchdog")
            elif self.script is not None and self.script.done(t):
                self._set_mode(t, Mode.DISARMED, f"{self.script.name} finished")
                self.script = None
        if not self.moving:
            self.link.publish(None)  # hold where the robot stands
            return self.setpoint
        if not self._dirty and t < self._quiet_until:
            # no frame, command or mode change since the last tick, which the envelope let
            # through unchanged, and no stroke command due: the set-point stands
            self.link.publish(self.setpoint)
            return self.setpoint
        self._dirty = False
        self._sync_phase(t)
        requested = None
        if self.armed:
            self.requested = self.juggler.setpoint(t)
            requested = RacketSetpoint.from_array(self.requested)
        elif self.script is not None:
            requested = self.script.setpoint(t)
            self.requested = requested.as_array()
        if requested is not None and requested == self._passed == self.setpoint:
            # let through unchanged last time and still in force: the envelope's answer (and
            # its inverse kinematics) would be the same
            setpoint = self.setpoint
        else:
            setpoint, refusals = self.envelope.apply(
                requested, self.setpoint, self.moving, self.mode is Mode.ESTOPPED
            )
            if refusals:
                self.refusals += 1
                self.last_refusal = refusals[-1]
            self._passed = requested if requested is not None and setpoint == requested else None
        if self.script is not None and setpoint != self.setpoint:
            self.move_log.append(t)
        self.setpoint = setpoint
        self.link.publish(setpoint)
        if self._passed is not None and not self._dirty:
            change = self.next_change(t)
            self._quiet_until = math.inf if change is None else change
        else:
            self._quiet_until = -math.inf
        return setpoint

    def next_change(self, t: float) -> float | None:
        """When the set-point changes next by itself (a stroke command, a move's next step or
        its end), if armed or moving."""
        if self.armed:
            return self.juggler.next_change(t)
        if self.script is not None:
            change = self.script.next_change(t)
            return self.script.end_t if change is None else change
        return None

    # -- internals ------------------------------------------------------------------------
    def _process(self, t: float, m: StereoMeasurement | None, t0: float, now: float) -> None:
        self.frames += 1
        self._dirty = True
        self.t = max(self.t, t)
        self.watchdog.feed("camera", t)
        # the gaps as frames arrive, not on their trigger grid: the limit must cover how
        # late a frame can come (a busy stream, a decoder), which the trigger times hide
        self._gaps["camera"].add(now)
        self.measurement = m
        if self.mode is Mode.ARMED:
            self._tick(now)  # the link check that moves an armed loop to waiting
        if not self.armed or self.mode is Mode.ARMED:
            self.frame_done = time.perf_counter()
            self._retune_watchdogs(now)
            return
        t1 = time.perf_counter()
        before = self.juggler.phase
        try:
            if m is None:
                result = self.juggler.on_frame(t, None)
            else:
                result = self.juggler.on_frame(t, m.p_world, m.cov)
        except Exception as exc:  # a predictor blow-up loses this ball, not the loop
            self.errors += 1
            log.exception("controller failed at %.3f s", t)
            self.juggler.reset(t)
            self.record("/fault", t, msg.Fault(fault="controller", detail=str(exc)))
            result = None
        if before is Phase.WAITING and self.juggler.phase is Phase.TRACKING:
            self.throw_id += 1
            self.throws.started(self.throw_id, t)
        self.latency.add("predict", 1e3 * (time.perf_counter() - t1))
        if result is not None:
            self.prediction = result
        if self.publish_on_frame:
            t2 = time.perf_counter()
            self._tick(now)
            self.latency.add("control", 1e3 * (time.perf_counter() - t2))
        self.frame_done = time.perf_counter()
        self.latency.add("frame", 1e3 * (self.frame_done - t0))
        # recorded after the set-point is out: the frame's own messages wait, the robot not
        self._record_flight(t, m, result)
        # and the watchdogs' limits (once a second, the gaps' quantile: 0.2-0.5 ms that were
        # on one frame's path in sixty, a tail of the loop's latency)
        self._retune_watchdogs(now)

    def _sync_phase(self, t: float) -> None:
        """Mirror the juggler's phase into the mode and record its events."""
        for ev in self.juggler.take_events():
            if ev.kind is EventKind.BOUNCE:
                self.throws.bounced(self.throw_id, self.juggler.bounces)
            elif ev.kind is EventKind.LOST:
                self.lost_reason = ev.loss
                self.throws.ended(self.throw_id, ev.t, ev.detail, lost=True)
            if ev.kind in THROW_EVENTS:
                bounces = 0 if ev.kind is EventKind.START else self.juggler.bounces
                self.record(
                    "/throw",
                    ev.t,
                    msg.ThrowEvent(throw_id=self.throw_id, event=ev.kind, bounces=bounces),
                )
            if ev.phase is not None and self.armed and self.mode is not Mode.ARMED:
                self._set_mode(ev.t, PHASE_MODE[self.juggler.phase], ev.detail)
        if self.armed and self.mode is not Mode.ARMED:
            mode = PHASE_MODE[self.juggler.phase]
            if mode is not self.mode:
                self._set_mode(t, mode, "phase")

    def _set_mode(self, t: float, mode: Mode, reason: str) -> None:
        if mode is self.mode:
            return
        self._dirty = True
        if self.armed and mode not in ARMED_MODES:
            self.throws.end_current(t, reason)
        log.debug("%.3f s: mode %s → %s (%s)", t, self.mode.value, mode.value, reason)
        self.mode = mode
        self.mode_reason = reason
        self.mode_changes.append(ModeChange(t, mode, reason))
        del self.mode_changes[:-64]
        self.record("/mode", t, msg.ModeChange(mode=mode, reason=reason))

    def record(self, channel: str, t: float, payload: dict) -> None:
        """Queue one message for the recorder, if there is one (never blocks)."""
        if self.recorder is not None:
            self.recorder.record(channel, t, payload)

    def _detections(self, t: float, m: StereoMeasurement | None, roi: bool) -> None:
        if self.recorder is None:
            return
        blobs = (None, None) if m is None else (m.blob_left, m.blob_right)
        pxs = (None, None) if m is None else (m.px_left, m.px_right)
        for name, blob, px in zip(("left", "right"), blobs, pxs, strict=True):
            self.record(f"/camera/{name}/detection", t, _blob_payload(blob, px, roi))

    def _record_flight(
        self, t: float, m: StereoMeasurement | None, result: ImpactPrediction | NoPrediction | None
    ) -> None:
        if self.recorder is None:
            return
        if m is not None:
            self.record(
                "/measurement",
                t,
                msg.Measurement(
                    throw_id=self.throw_id,
                    p=m.p_world,
                    cov=m.cov.reshape(-1),
                    residual_px=m.residual_px,
                ),
            )
        if isinstance(result, ImpactPrediction):
            self.record(
                "/prediction",
                t,
                msg.ImpactPrediction(
                    throw_id=self.throw_id,
                    predictor=self.settings.predictor.kind,
                    n=result.n,
                    ok=True,
                    reason="",
                    position=result.position,
                    velocity=result.velocity,
                    time=result.time,
                    cov=result.cov.reshape(-1),
                ),
            )
        elif isinstance(result, NoPrediction):
            self.record(
                "/prediction",
                t,
                msg.ImpactPrediction(
                    throw_id=self.throw_id,
                    predictor=self.settings.predictor.kind,
                    n=result.n,
                    ok=False,
                    reason=result.reason,
                    position=None,
                    velocity=None,
                    time=None,
                    cov=None,
                ),
            )
        stroke = self.juggler.stroke
        self.record(
            "/controller",
            t,
            msg.ControllerOutput(
                mode=self.mode,
                setpoint=self.setpoint.as_array(),
                stroke=None
                if stroke is None
                else msg.Stroke(
                    t_impact=stroke.t_impact,
                    t_up=stroke.t_up,
                    t_down=stroke.t_down,
                    racket_speed=stroke.racket_speed,
                ),
                pid=self.juggler.pid.integral,
            ),
        )
