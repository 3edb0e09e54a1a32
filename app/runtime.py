"""The running system (live, wall clock): owns the devices and the loop thread, publishes
snapshots.

The contract its readers use is in :mod:`app.state`. The runtime is built from devices
(:mod:`app.devices`) and knows the robot only from what the robot reports over RSI (``RIst``,
``AIPos``, ``Delay``, IPOC) and the ball only from the cameras — on the simulated rig as on the
real one; the simulated world behind the devices adds only what a simulator can (throws, faults,
the truth drawn beside the measurement).

Commands (``arm`` … ``inject_fault``) may come from any thread; they take the runtime's lock
briefly, and the loop thread applies settings between frames. ``estop()`` reaches the robot
link before taking any lock.

Threads (all stopped and joined by ``stop()``, sockets closed):
* ``juggler-loop`` — frames → :class:`app.loop.ControlLoop` → set-points; drains the link's
  answered cycles (the robot's pose, the watchdog, ``/rsi``); wakes for every frame, every RSI
  cycle while the robot is armed or moving, and at every stroke command; publishes a new
  :class:`SystemState` per iteration;
* ``rsi-responder`` (a process or a thread, ``robot.rsi.responder``), ``recorder`` (MCAP);
* the cameras' own threads (``opencv-camera-*``, ``genicam-*``); the simulated rig is a process
  of its own (``hardware.sim.SimulatedRigProcess``: its world, cameras and controller threads
  in another interpreter, frames through shared memory), as real devices are.

The 3D view is not the runtime's: ``app.scene.Scene3D(settings, runtime)`` owns its thread and
the server's lifespan starts and stops it.
"""

from __future__ import annotations

import errno
import gc
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from numba.core import event as numba_event

from core.control import MoveScript, calibration_poses, home_script, step_script, tour_script
from core.frames import abc_to_matrix
from core.kinematics import analyse_strokes
from core.prediction import ImpactPrediction
from core.safety import RacketSetpoint
from core.settings import Settings
from core.throws import Throw
from core.vision import StereoMeasurement, StereoPipeline
from hardware.cameras import CameraError
from hardware.rsi import RsiCycle
from hardware.rsi.experiment import HOLD_S, DeadTimeResult, check_stroke, deadtime_result
from hardware.sim import SimulatedRigProcess

from .calibration import settings_with_calibration
from .clock import WallClock
from .devices import DeviceError, Devices, open_devices
from .loop import ControlLoop, apply_params, params_from_settings
from .metrics import RuntimeMetrics
from .recording import channels as msg
from .recording.writer import Recorder
from .state import (
    CameraHealth,
    Mode,
    RsiHealth,
    SimulatorOnly,
    SystemState,
    TransitionRefused,
    TunableParams,
)
from .throws import ThrowRecord

log = logging.getLogger(__name__)


class _LateCompiles(numba_event.Listener):
    """Kernels compiled while the runtime runs: the warm-up missed them, and a compile holds
    the GIL (a few hundred ms) from the loop and the simulated devices: a watchdog trip."""

    def __init__(self) -> None:
        self.names: list[str] = []

    def on_start(self, event: numba_event.Event) -> None:
        name = event.data["dispatcher"].py_func.__qualname__
        self.names.append(name)
        log.warning("compiling %s while running: the warm-up missed it", name)

    def on_end(self, event: numba_event.Event) -> None:
        pass


FloatArray = npt.NDArray[np.float64]

HEALTH_PERIOD_S = 0.5  # link/camera health and the arming checks are recomputed this often
IDLE_WAIT_S = 0.05  # longest wait for a frame before the loop checks its timers
FRAME_FRESH_S = 0.5  # arming needs a paired frame this recent
MOVE_TEST_HOLD_S = 0.6
# the state snapshot (what the server, the 3D view and the telemetry read) is taken on every
# frame, on a mode change, and otherwise at least this often: between frames the loop also
# wakes on each RSI cycle, and a snapshot there would only repeat the last one
SNAPSHOT_PERIOD_S = 1.0 / 30.0
STOPPED_SESSION = (
    "robot link: RSI stopped on the e-stop; restart the RSI program on the controller (waiting "
    "for the first datagram of its new session)"
)
THROW_UNSEEN_S = 3.0  # a simulated throw not tracked this long is over: never seen
TOUR_HOLD_S = 1.0  # the robot-to-camera tour stands this long at each pose ...
TOUR_SETTLE_S = 0.4  # ... and looks at the ball after this long (the arm and ball settled)


@dataclass(frozen=True)
class RobotReport:
    """What the robot said last: arrival ``t`` (runtime clock, s), IPOC (ms), ``RIst`` pose
    (6,) m / rad, ``AIPos`` joints (6,) rad, ``Delay``; None where it does not send them."""

    t: float
    ipoc: int
    pose: FloatArray | None
    joints: FloatArray | None
    delay: int | None


class _MoveRecording:
    """The robot's answers while a move runs: ``(IPOC, z, arrival t)`` of every cycle with
    an ``RIst``."""

    def __init__(self, script: MoveScript) -> None:
        self.script = script
        self.samples: list[tuple[int, float, float]] = []
        self.done = threading.Event()
        self.end_reason = ""

        self.seen: dict[int, list[tuple[FloatArray, FloatArray, FloatArray]]] = {}

    def add(self, cycle: RsiCycle, t: float) -> None:
        if cycle.frame.actual is not None:
            self.samples.append((cycle.frame.ipoc, float(cycle.frame.actual[2]), t))

    def see(self, t: float, m: StereoMeasurement | None, pose: FloatArray | None) -> None:
        """A frame during the move: kept (pixel centres and the robot's pose) when the
        racket has stood still at a waypoint for ``TOUR_SETTLE_S``."""
        script = self.script
        if m is None or pose is None or script.held_for(t) < TOUR_SETTLE_S:
            return
        k = script.waypoint_index(t)
        self.seen.setdefault(k, []).append((m.px_left.copy(), m.px_right.copy(), pose.copy()))

    def robot_samples(self, min_frames: int = 5) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per calibration pose seen in at least ``min_frames`` frames: the robot's
        ``T_world_racket`` (N, 4, 4) and the median pixel centres (N, 2) in each camera."""
        T, left, right = [], [], []
        for k, wp in enumerate(self.script.waypoints):
            got = self.seen.get(k, [])
            if not wp.label.startswith("pose") or len(got) < min_frames:
                continue
            pl, pr, poses = (np.array(x) for x in zip(*got, strict=True))
            T.append(_pose_matrix(np.median(poses, axis=0)))
            left.append(np.median(pl, axis=0))
            right.append(np.median(pr, axis=0))
        return np.array(T), np.array(left), np.array(right)

    def strokes(self, published: list[float], cycle_s: float):
        """Up and down step responses, each command timed by the IPOC of the first datagram
        that arrived after the loop published it (the controller's clock, free of PC jitter)."""
        commands: list[tuple[int, bool]] = []
        arrivals = np.array([s[2] for s in self.samples])
        for t_step, wp in self.script.steps():
            later = [t for t in published if t >= t_step - 1e-9]
            if not later:
                continue
            k = int(np.searchsorted(arrivals, later[0], side="right"))
            if k < len(self.samples):
                commands.append((self.samples[k][0], wp.label.startswith("up")))
        samples = [(ipoc, z) for ipoc, z, _ in self.samples]
        return analyse_strokes(samples, commands, cycle_s)


def _pose_matrix(pose: FloatArray) -> FloatArray:
    """(6,) x, y, z, A, B, C → (4, 4) ``T_world_racket``."""
    T = np.eye(4)
    T[:3, :3] = abc_to_matrix(float(pose[3]), float(pose[4]), float(pose[5]))
    T[:3, 3] = pose[:3]
    return T


class Runtime:
    """The live system on ``settings`` (the simulated rig by default), built from
    ``devices`` (default: the ones the settings name)."""

    def __init__(self, settings: Settings, devices: Devices | None = None) -> None:
        settings = settings_with_calibration(settings)  # the calibration file, if one is set
        self.settings = settings
        self.clock = WallClock()
        self.devices = devices if devices is not None else open_devices(settings, self.clock.now)
        self.link = self.devices.link
        self.cameras = self.devices.cameras
        self.sim = self.devices.sim
        self.recorder: Recorder | None = (
            Recorder(settings.recordings, settings) if settings.recordings.enabled else None
        )
        self.loop = ControlLoop(settings, self.link, self.recorder)
        self._images = self.recorder is not None and settings.recordings.images
        self.metrics = RuntimeMetrics()
        self._metrics_base = (0, 0, 0.0)  # the loop's faults, watchdog trips, t at reset
        self._params = params_from_settings(settings)
        self._pending_settings: Settings | None = None
        self._lock = threading.Lock()  # commands vs the loop thread
        self._throw_lock = threading.Lock()  # throws vs each other
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._robot_feed = None
        self._robot: RobotReport | None = None
        self._frame_t: float | None = None  # arrival (runtime clock) of the last paired frame
        self._foreign_seen = 0
        self._link_armed = False  # what the link was last told (set_armed)
        self._moves: _MoveRecording | None = None
        self._estop_t: float | None = None
        # the e-stop's Error: EStr stopped the controller's RSI session: cycles up to the
        # reset that followed are that session's, never a link up (a restarted RSI's are)
        self._stopped_session_t: float | None = None
        self._state = SystemState(rig=settings.rig)
        self._snapped: tuple[Mode, str] | None = None  # mode and reason of the last snapshot
        self._ticked_t = -math.inf  # when the loop last ticked without a frame, runtime clock
        self._rsi = RsiHealth()
        self._cams = CameraHealth(source=settings.camera_rig.source)
        self._blockers: tuple[str, ...] = ("starting",)
        self._health_t = -math.inf
        self._cycle_s = settings.robot.rsi.cycle_ms * 1e-3
        self.started_at: float | None = None
        self.late_compiles = _LateCompiles()

    # -- lifecycle ------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return bool(self._threads)

    def start(self) -> None:
        """Start the devices and the loop (idempotent): the link listens before the robot
        (simulated or real) sends, the cameras deliver before the loop reads them.
        ``DeviceError`` (one line naming the setting) when a device cannot be used."""
        if self._threads:
            return
        self._warm_up()
        self._stop.clear()
        self.clock.restart()
        self.started_at = time.time()
        self._robot_feed = self.link.subscribe(maxlen=4096)
        rsi = self.settings.robot.rsi
        try:
            self.link.start()
        except OSError as exc:
            self.link.unsubscribe(self._robot_feed)
            self._robot_feed = None
            busy = exc.errno == errno.EADDRINUSE
            raise DeviceError(
                "RSI",
                f"cannot listen on {rsi.listen_host}:{rsi.listen_port} (UDP): "
                + ("the port is in use (another juggler serve?)" if busy else str(exc.strerror))
                + "; set robot.rsi.listen_port (0 = any free port) and the controller's PORT",
            ) from None
        try:
            if self.sim is not None:
                self.sim.start(self.link.address)
            elif self.cameras is not None:
                self.cameras.start()
        except CameraError as exc:
            self._stop_devices()
            raise DeviceError("cameras", str(exc)) from None
        if self.recorder is not None:
            self.recorder.start()
        # Everything built so far (modules, compiled kernels, settings, devices) lives as long
        # as the runtime: out of the collector's sight, a full collection while juggling walks
        # ~2k objects instead of ~175k
        gc.collect()
        gc.freeze()
        numba_event.register("numba:compile", self.late_compiles)
        self._threads = [threading.Thread(target=self._loop_main, name="juggler-loop", daemon=True)]
        for th in self._threads:
            th.start()

    def _warm_up(self) -> None:
        """Load the compiled kernels (predictor, vision, the simulated world) before any
        thread starts: the first ball must not wait for them (seconds on a fresh checkout)."""
        self.loop.warm_up()
        self.warm_up_devices()

    def warm_up_devices(self) -> None:
        """The devices' share of the warm-up: the simulated world and the vision pipeline
        (the loop's own is ``loop.warm_up``); a fresh checkout's tests compile it apart."""
        if self.sim is not None:
            self.sim.warm_up()
        rig = self.settings.camera_rig
        if rig.source != "none":
            ball = np.array(self.settings.work_zone.home_m) + [0.0, 0.0, 0.3]
            StereoPipeline(self.loop.rig, rig, self.settings.ball.radius_m).warm_up(ball)

    def stop(self) -> None:
        """Disarm, stop the loop and every device, join them, close the sockets."""
        with self._lock:
            if self.loop.moving:
                self._disarm_locked("shutdown")
        self._end_recording()
        self._stop.set()
        for th in self._threads:
            th.join(timeout=5.0)
            if th.is_alive():
                log.error("thread %s did not stop", th.name)
        if self._threads:
            numba_event.unregister("numba:compile", self.late_compiles)
        self._threads = []
        self._stop_devices()
        if self.recorder is not None:
            self.recorder.stop()

    def _stop_devices(self) -> None:
        if self.sim is not None:
            self.sim.stop()
        elif self.cameras is not None:
            self.cameras.stop()
        self.link.stop()
        if self._robot_feed is not None:
            self.link.unsubscribe(self._robot_feed)
            self._robot_feed = None

    def now(self) -> float:
        """Seconds since ``start()`` on the monotonic clock."""
        return self.clock.now()

    # -- the contract of app.state ----------------------------------------------------
    def state(self) -> SystemState:
        return self._state

    @property
    def mode(self) -> Mode:
        return self.loop.mode

    @property
    def robot(self) -> RobotReport | None:
        """What the robot reported last (None before its first datagram)."""
        return self._robot

    def wait_ready(self, timeout_s: float = 10.0) -> tuple[str, ...]:
        """Wait until arming would be allowed (link up, frames paired, racket home); returns
        what still stands in the way after ``timeout_s`` (empty: ready)."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                blockers = self._arm_blockers(self.now()) if self.running else ("not running",)
            if not blockers or time.monotonic() >= deadline:
                return blockers
            time.sleep(0.02)

    def arm(self) -> None:
        """Disarmed → armed; refused with every reason that stands in the way (the link, the
        cameras, the robot away from home, a wrong cycle)."""
        if not self.running:
            raise TransitionRefused("cannot arm: the loop is not running")
        with self._lock:
            now = self.now()
            if self.loop.mode in (Mode.ESTOPPED, Mode.FAULT):
                raise TransitionRefused(f"cannot arm while {self.loop.mode.value}: reset first")
            if self.loop.armed:
                raise TransitionRefused(f"already armed ({self.loop.mode.value})")
            blockers = self._arm_blockers(now)
            if blockers:
                raise TransitionRefused("cannot arm: " + "; ".join(blockers))
            if self.recorder is not None:  # the run's file opens first so it holds the arm
                self.recorder.begin_run(
                    {
                        "params": self._params.model_dump(),
                        "predictor": self.settings.predictor.kind,
                    },
                    t_run=now,
                )
                self.recorder.record("/params", now, msg.Params(params=self._params.model_dump()))
            start, joints = self._robot_setpoint()
            self._foreign_before_motion()
            self.loop.arm(now, start, joints)
            self._publish_mode()

    def disarm(self) -> None:
        """Armed or moving → disarmed (the robot holds); a no-op when already disarmed.
        Returns once the run's recording is finished and listed."""
        with self._lock:
            self._disarm_locked("disarmed by operator")
        self._end_recording()  # waits for the writer: never under the loop's lock

    def estop(self, reason: str = "operator e-stop") -> None:
        """Always works, from any mode: the link latches the e-stop first."""
        self.link.estop(reason)
        with self._lock:
            self._estop_t = self.now()
            self.loop.estop(self.now(), reason)
            self._publish_mode()
        self._end_recording()

    def reset(self) -> None:
        """E-stopped or fault → disarmed; the link's e-stop is cleared. On the real rig the
        operator restarts the RSI program after the controller stopped; the simulated rig's
        operator does it here (and jogs the arm back inside its limits)."""
        # An e-stop on its way must reach the controller before the link is cleared, or the
        # controller would stop on it after the reset (the responder may be a process).
        deadline = time.monotonic() + 6 * self._cycle_s + 0.05
        while self.loop.mode is Mode.ESTOPPED and time.monotonic() < deadline:
            robot, t_estop = self._robot, self._estop_t
            delivered = robot is not None and t_estop is not None and robot.t > t_estop
            silent = robot is None or self.now() - robot.t > 3 * self._cycle_s
            sim_stopped = self.sim is None or self.sim.robot_stopped
            if (delivered or silent) and sim_stopped:
                break
            time.sleep(self._cycle_s / 4)
        with self._lock:
            if self.loop.mode is Mode.ESTOPPED:
                self._stopped_session_t = self.now()
            self.loop.reset(self.now())
            self.link.clear_estop()
            self._foreign_seen = self._foreign_count()
            if self.sim is not None and self.sim.robot_stopped:
                # the controller stopped: its restart (the operator's, on the pendant) needs no
                # Timeout wait, as the responder is told the session ended
                at_once = self.link.end_session()
                self.sim.restart_robot(wait_timeout=not at_once)
            self._publish_mode()

    @property
    def params(self) -> TunableParams:
        return self._params

    def set_params(self, params: TunableParams) -> None:
        """Validated by the model (and again by the settings); in force from the next frame."""
        new_settings = apply_params(self.settings, params)
        with self._lock:
            self._params = params
            self._pending_settings = new_settings

    def throw(self, throw: Throw | None = None) -> tuple[Throw, int | None]:
        """Release a ball in the simulated world now (a random human throw unless given);
        returns it and, when the armed loop waits for it, the id its record will have
        (``GET /api/throws/{id}``). Refused while a ball is in play; one that has reached
        the floor is out of play (the thrower picks it up)."""
        sim = self._simulator("throw")
        if not self.running:
            raise TransitionRefused("cannot throw: the loop is not running")
        with self._throw_lock:  # one throw at a time; the rig's calls not under the loop's lock
            return self._throw_locked(sim, throw)

    def _throw_locked(
        self, sim: SimulatedRigProcess, throw: Throw | None
    ) -> tuple[Throw, int | None]:
        ball = sim.snapshot()
        with self._lock:
            cur = self.loop.throws.current
            if cur is not None:
                raise TransitionRefused(
                    f"a ball is in play (throw {cur.id}, {cur.state.value}, {cur.bounces} "
                    f"bounces): wait until GET /api/throws/{cur.id} says it is over"
                )
            if ball.state is not None and ball.floor_hits == 0:
                raise TransitionRefused("a ball is in play: wait until it has landed")
            throw_id = None
            if self.loop.mode is Mode.WAITING:
                throw_id = self.loop.throw_id + 1
                self.loop.throws.thrown(throw_id, self.now())
        return sim.throw(throw), throw_id

    def throw_records(self, limit: int = 50) -> list[ThrowRecord]:
        """The recent throws the armed loop followed, newest first."""
        return self.loop.throws.recent(limit)

    def throw_record(self, throw_id: int) -> ThrowRecord | None:
        return self.loop.throws.get(throw_id)

    @property
    def rsi_address(self) -> tuple[str, int]:
        """Where the RSI responder listens (UDP)."""
        return self.link.address

    def set_auto_throw(self, on: bool) -> None:
        """The simulated rig throws a random ball a few seconds after the last one left play."""
        self._simulator("auto-throw").auto_throw = bool(on)

    @property
    def auto_throw(self) -> bool | None:
        return None if self.sim is None else self.sim.auto_throw

    def inject_fault(self, spec: str) -> None:
        """Inject faults (SPEC Sec. 5) on the simulated rig; bad specs raise FaultSpecError."""
        sim = self._simulator("fault injection")
        sim.inject_fault(spec)  # a call to the rig's process: not under the loop's lock
        with self._lock:
            self.loop.record("/fault", self.now(), msg.Fault(fault="injected", detail=spec))

    def _simulator(self, what: str) -> SimulatedRigProcess:
        if self.sim is None:
            raise SimulatorOnly(
                f"{what} exists only on the simulated rig; this runtime drives a real robot "
                f"(robot.controller = {self.settings.robot.controller!r}, "
                f"camera_rig.source = {self.settings.camera_rig.source!r})"
            )
        return self.sim

    def reset_metrics(self) -> None:
        """Start a new measurement for ``metrics_snapshot``."""
        with self._lock:
            self.metrics.reset()
            self._metrics_base = (self.loop.faults, self.loop.watchdog_trips, self.now())

    def metrics_snapshot(self) -> dict[str, object]:
        """Latencies, faults, throws and the RSI link since start or the last reset."""
        faults0, trips0, t0 = self._metrics_base
        out = self.metrics.snapshot()
        out["faults"] = self.loop.faults - faults0
        out["watchdog_trips"] = self.loop.watchdog_trips - trips0
        out["watchdog_limits_s"] = self.loop.watchdog_limits
        # the throws in play since the reset: still going, or ended after it (a ball juggled
        # from before the reset counts with all its bounces)
        throws = [
            r
            for r in self.loop.throws.recent(10_000)
            if r.ended_t is None or r.ended_t >= t0 or (r.started_t or r.thrown_t or 0.0) >= t0
        ]
        out["throws"] = {
            "total": len(throws),
            "caught": sum(r.caught for r in throws),
            "lost": sum(r.lost for r in throws),
            "bounces": sum(r.bounces for r in throws),
            # why each one that is over ended, oldest first (the same throws as "lost")
            "ended": [r.end for r in reversed(throws) if r.ended_t is not None],
        }
        st = self.link.stats
        out["rsi"] = {
            "cycle_ms": self.settings.robot.rsi.cycle_ms,
            "cycles": st.cycles,
            "late": st.late_replies,
            "reply_us_p50": st.reply_us_p50,
            "reply_us_p99": st.reply_us_p99,
            "reply_us_p999": st.reply_us_p999,
            "reply_us_max": st.reply_us_max,
            "foreign": st.foreign,
            "responder": type(self.link).__name__,
        }
        out["duration_s"] = self.now() - t0
        return out

    # -- operator moves of a disarmed robot ---------------------------------------------
    def home(self) -> None:
        """Move the racket from where it stands back to home, face up, at
        ``safety.home_speed_m_s`` (returns at once; the mode is COMMISSIONING meanwhile)."""
        with self._lock:
            now = self.now()
            start, joints = self._move_start("home")
            script = home_script(start, self.loop.envelope.home, now, self._move_speed())
            self._foreign_before_motion()
            self.loop.start_moves(now, script, start, joints)
            self._publish_mode()

    def move_test(self, delta_z_m: float = 0.01, timeout_s: float = 10.0) -> dict[str, object]:
        """The commissioning step: ``delta_z_m`` up from where the racket stands and back,
        watched in ``RIst``; blocks until done and returns the measured response."""
        if not 0.002 <= abs(delta_z_m) <= 0.05:
            raise ValueError(f"move test: delta_z_m must be 2–50 mm, got {delta_z_m * 1e3:.1f} mm")
        rec = self._run_steps("move test", delta_z_m, 1, MOVE_TEST_HOLD_S, timeout_s)
        up, down = rec.strokes(self.loop.move_log, self._cycle_s)
        if not up:
            raise TransitionRefused("move test: the robot's RIst did not show the step")
        z = np.array([s[1] for s in rec.samples])
        r = up[0]
        return {
            "delta_z_m": delta_z_m,
            "dead_time_s": r.dead_time_s,
            "t_peak_speed_s": r.t0_s,
            "peak_speed_m_s": r.peak_speed_m_s,
            "reached_m": r.stroke_m,
            "returned": bool(down) and abs(float(z[-1] - z[0])) < 1e-3,
            "samples": len(rec.samples),
        }

    def deadtime_experiment(
        self,
        steps: int,
        delta_z_m: float,
        progress: Callable[[int], None] | None = None,
    ) -> DeadTimeResult:
        """The dead-time experiment (SPEC Sec. 4.3) on this rig's robot: ``steps`` strokes of
        ``delta_z_m`` from where the racket stands, timed on the controller's IPOC."""
        timeout = 5.0 + steps * 2 * (HOLD_S + 0.1)
        rec = self._run_steps("dead-time experiment", delta_z_m, steps, HOLD_S, timeout, progress)
        up, down = rec.strokes(self.loop.move_log, self._cycle_s)
        return deadtime_result(self.settings, delta_z_m, up, down)

    def robot_camera_tour(
        self,
        ball_placed: bool,
        grid: tuple[int, int, int] = (3, 3, 2),
        progress: Callable[[int], None] | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The robot-to-camera calibration's data: the racket, a ball lying on it, visits
        level poses over the work zone by itself; at each the cameras' view of the ball and
        the robot's own RIst are kept. Returns ``T_world_racket`` (N, 4, 4) and the pixel
        centres (N, 2) of both cameras. ``ball_placed``: the operator has put the ball on the
        racket (the simulated rig's operator does it here)."""
        if self.cameras is None:
            raise TransitionRefused("the robot-to-camera calibration needs the cameras")
        if not ball_placed:
            raise TransitionRefused("put a ball on the racket first (and confirm it)")
        z = self.settings.work_zone
        home = self.loop.envelope.home
        margin = 0.05
        poses = calibration_poses(
            home,
            0.6 * z.half_extent_x_m,
            0.6 * z.half_extent_y_m,
            z.z_min_m + margin,
            z.z_max_m - margin,
            grid,
        )
        if self.sim is not None:
            self.sim.hold_ball_on_racket(True)
        try:
            with self._lock:
                now = self.now()
                start, joints = self._move_start("robot-to-camera calibration")
                script = tour_script(
                    "robot-to-camera calibration", start, now, poses,
                    self._move_speed(), TOUR_HOLD_S, home,
                )  # fmt: skip
                rec = _MoveRecording(script)
                self._moves = rec
                self._foreign_before_motion()
                self.loop.start_moves(now, script, start, joints)
                self._publish_mode()
            self._await_moves(rec, script.end_t - now + 10.0, len(poses), progress)
        finally:
            if self.sim is not None:
                self.sim.hold_ball_on_racket(False)
        T, left, right = rec.robot_samples()
        if len(T) < min(6, len(poses)):
            raise TransitionRefused(
                f"robot-to-camera calibration: the ball was seen at only {len(T)} of "
                f"{len(poses)} poses (is it on the racket, in both cameras' view?)"
            )
        return T, left, right

    def _await_moves(
        self,
        rec: _MoveRecording,
        timeout_s: float,
        total: int,
        progress: Callable[[int], None] | None,
    ) -> None:
        deadline = time.monotonic() + timeout_s
        try:
            while not rec.done.wait(0.05):
                if progress is not None:
                    progress(min(total, rec.script.waypoint_index(self.now())))
                if time.monotonic() > deadline:
                    self.disarm()
                    raise TransitionRefused(
                        f"{rec.script.name}: did not finish in {timeout_s:.0f} s"
                    )
        finally:
            with self._lock:
                self._moves = None
        if not rec.end_reason.endswith("finished"):
            raise TransitionRefused(f"{rec.script.name} stopped: {rec.end_reason}")

    def _run_steps(
        self,
        name: str,
        delta_z_m: float,
        steps: int,
        hold_s: float,
        timeout_s: float,
        progress: Callable[[int], None] | None = None,
    ) -> _MoveRecording:
        with self._lock:
            now = self.now()
            start, joints = self._move_start(name)
            try:
                check_stroke(self.settings, start, delta_z_m)
            except ValueError as exc:
                raise TransitionRefused(str(exc)) from None
            script = step_script(name, start, now, delta_z_m, steps, hold_s)
            rec = _MoveRecording(script)
            self._moves = rec
            self._foreign_before_motion()
            self.loop.start_moves(now, script, start, joints)
            self._publish_mode()
        steps_done = None if progress is None else (lambda i: progress(i // 2))
        self._await_moves(rec, timeout_s, 2 * steps + 1, steps_done)
        return rec

    def _move_speed(self) -> float:
        return self.settings.safety.home_speed_m_s

    def check_move(self, what: str) -> None:
        """``TransitionRefused`` saying why an operator move cannot start now."""
        with self._lock:
            self._move_start(what)

    def _move_start(self, what: str) -> tuple[RacketSetpoint, FloatArray | None]:
        if not self.running:
            raise TransitionRefused(f"cannot start the {what}: the loop is not running")
        if self.loop.mode is Mode.COMMISSIONING:
            raise TransitionRefused(
                f"cannot start the {what}: the {self.loop.script_name} is running"
            )
        if self.loop.mode is not Mode.DISARMED:
            raise TransitionRefused(
                f"cannot start the {what} while {self.loop.mode.value}: disarm (or reset) first"
            )
        why = self._link_problem(self.now())
        if why is not None:
            raise TransitionRefused(f"cannot start the {what}: {why}")
        return self._robot_setpoint()

    def _robot_setpoint(self) -> tuple[RacketSetpoint | None, FloatArray | None]:
        robot = self._robot
        if robot is None or robot.pose is None:
            return None, None
        p = robot.pose
        return RacketSetpoint(p[:3], float(p[4]), float(p[5])), robot.joints

    # -- internals --------------------------------------------------------------------
    def _disarm_locked(self, reason: str) -> None:
        self.loop.disarm(self.now(), reason)
        self._publish_mode()

    def _end_recording(self, wait: bool = True) -> None:
        """End the run's recording; ``wait`` until it is listed (never on the loop thread)."""
        if self.recorder is not None:
            if wait:
                self.recorder.end_run()
            else:
                self.recorder.end_run(timeout=0.0)

    def _publish_mode(self) -> None:
        """The mode into the published state, and into the link: while set-points go to the
        robot the responder starts no new session (whoever sends)."""
        moving = self.loop.moving
        if moving != self._link_armed:
            self.link.set_armed(moving)
            self._link_armed = moving
        # what stands in the way of arming changes with the mode (an e-stop, a reset): never
        # the last health period's list beside the new mode
        self._blockers = self._current_blockers(self.now())
        self._state = replace(
            self._state,
            mode=self.loop.mode,
            mode_reason=self.loop.mode_reason,
            arm_blockers=self._blockers,
        )

    def _foreign_count(self) -> int:
        return self.link.foreign_count

    def _foreign_before_motion(self) -> None:
        """Under the lock, as the robot starts to move: foreign datagrams counted while it
        stood (e.g. a restarted controller's first ones, before the responder took its new
        session) never met a moving robot, and the loop may not have looked since."""
        self._foreign_seen = self._foreign_count()

    def _link_problem(self, now: float) -> str | None:
        """Why the robot link cannot carry a move now, or None."""
        robot = self._robot
        if not self.settings.simulated and self.settings.robot.rsi.peer is None:
            seen = self.link.stats.peer
            hint = f" (the session's is {seen[0]})" if seen else ""
            return (
                "robot.rsi.peer is not set: pin the controller's IP address in the settings"
                f"{hint}, so that nobody else can hold the robot link"
            )
        if robot is None:
            host, port = self.link.address
            return f"robot link down: waiting for the first RSI datagram on {host}:{port}"
        if self._session_stopped(robot):
            return STOPPED_SESSION
        silent = now - robot.t
        if silent > max(0.1, 10 * self._cycle_s):
            return f"robot link silent for {silent:.1f} s (RSI stopped on the controller?)"
        if robot.pose is None:
            return (
                "the controller sends no <RIst>: add DEF_RIst to SEND in its Ethernet configuration"
            )
        mismatch = self.link.stats.cycle_mismatch
        if mismatch:
            return mismatch
        return None

    def _session_stopped(self, robot: RobotReport) -> bool:
        """Whether ``robot`` is the last word of the session an e-stop stopped."""
        return self._stopped_session_t is not None and robot.t <= self._stopped_session_t

    def _current_blockers(self, now: float) -> tuple[str, ...]:
        """What the published state lists against arming (nothing while armed)."""
        if self.loop.armed:
            return ()
        return self._arm_blockers(now) if self.running else ("not running",)

    def _arm_blockers(self, now: float) -> tuple[str, ...]:
        out: list[str] = []
        mode = self.loop.mode
        if mode in (Mode.ESTOPPED, Mode.FAULT):
            out.append(f"{mode.value}: reset first")
        elif mode is Mode.COMMISSIONING:
            out.append(f"the {self.loop.script_name} is running")
        link = self._link_problem(now)
        if link is not None:
            out.append(link)
        elif self._robot is not None and self._robot.pose is not None:
            out += self._home_problem(self._robot.pose)
        if self.cameras is None:
            out.append(
                "no cameras (camera_rig.source = 'none' runs the robot link alone): juggling "
                "needs both"
            )
        elif self._frame_t is None or now - self._frame_t > FRAME_FRESH_S:
            problem = self.cameras.stats.problem
            out.append("cameras deliver no paired frames" + (f": {problem}" if problem else ""))
        return tuple(out)

    def _home_problem(self, pose: FloatArray) -> list[str]:
        s = self.settings.safety
        home = np.array(self.settings.work_zone.home_m)
        dist = float(np.linalg.norm(pose[:3] - home))
        tilt = math.degrees(max(abs(pose[3]), abs(pose[4]), abs(pose[5])))
        if dist <= s.home_tolerance_m and tilt <= s.home_tolerance_deg:
            return []
        where = ", ".join(f"{v:.3f}" for v in home)
        return [
            f"the racket stands {dist * 1e3:.0f} mm / {tilt:.1f}° from home ({where}) m, face up "
            f"(tolerance {s.home_tolerance_m * 1e3:.0f} mm / {s.home_tolerance_deg:g}°): "
            "move it home first (Home button, POST /api/home)"
        ]

    def _loop_main(self) -> None:
        loop = self.loop
        cameras = self.cameras
        while not self._stop.is_set():
            now = self.now()
            change = loop.next_change(now)
            # armed or moving, the set-point is re-checked every RSI cycle (the envelope
            # limits the step per cycle), and right at each stroke command
            wait = self._cycle_s if loop.moving else IDLE_WAIT_S
            if change is not None:
                # a set-point that changes continuously (a move's ramp: ``change`` is now) is
                # recomputed every half RSI cycle: the link sends the newest once a cycle,
                # and recomputing it back to back starved the simulated devices of the GIL
                due = change if change > now else self._ticked_t + 0.5 * self._cycle_s
                wait = min(wait, max(0.0, due - now))
            if cameras is not None:
                frame = cameras.read(wait)
            else:
                frame = None
                self._stop.wait(wait)
            t_read = time.perf_counter()
            try:
                with self._lock:
                    now = self.now()
                    if self._pending_settings is not None:
                        self.settings = self._pending_settings
                        self._pending_settings = None
                        loop.configure(self.settings, now)
                    if frame is not None:
                        self._frame_t = now
                        loop.latency.add("frame_age", 1e3 * (now - frame.t_trigger))
                        loop.on_frame(frame.t_trigger, frame.left, frame.right, now=now)
                        # frame in hand → its set-point out; the frame's records come after
                        self.metrics.loop_latency.add(max(0.0, loop.frame_done - t_read))
                        self.metrics.frame_age.add(max(0.0, now - frame.t_trigger))
                    # the link's cycles after the frame: the robot's pose waits, the set-point
                    # not (its watchdog is fed every cycle while moving either way)
                    self._feed_robot(now)
                    if frame is not None:
                        if self._images:  # every Nth frame, copied and queued: never blocks
                            self.recorder.record_image("left", frame.t_trigger, frame.left)
                            self.recorder.record_image("right", frame.t_trigger, frame.right)
                        if self._moves is not None:
                            robot = self._robot
                            pose = None if robot is None else robot.pose
                            self._moves.see(frame.t_trigger, loop.measurement, pose)
                    else:
                        loop.tick(now)
                        self._ticked_t = now
                    self._check_devices(now)
                    if (
                        frame is not None
                        or self._snapped != (loop.mode, loop.mode_reason)
                        or now - self._state.t >= SNAPSHOT_PERIOD_S
                    ):
                        self._state = self._snapshot(now)
                        self._snapped = (loop.mode, loop.mode_reason)
                if frame is not None and self.recorder is not None:
                    self.recorder.idle()  # its writer runs in the gap before the next frame
            except Exception:  # the loop survives anything; the error is logged and counted
                loop.errors += 1
                log.exception("loop iteration failed")

    def _check_devices(self, now: float) -> None:
        """Faults the loop cannot see by itself: a foreign sender while the robot moves, a
        move that ended."""
        loop = self.loop
        foreign = self._foreign_count()
        if foreign != self._foreign_seen:
            if loop.moving:
                loop.fault(
                    now,
                    f"foreign RSI sender: {foreign - self._foreign_seen} datagram(s) from a "
                    "source that is not the robot controller",
                    kind="foreign",
                )
            self._foreign_seen = foreign
        if loop.mode is Mode.FAULT and self.recorder is not None and self.recorder.armed:
            self._end_recording(wait=False)  # the loop thread: the writer finishes it
        cur = loop.throws.current
        if cur is not None and cur.thrown_t is not None and cur.started_t is None:
            if now - cur.thrown_t > THROW_UNSEEN_S:
                loop.throws.ended(cur.id, now, "never seen by the cameras")
        rec = self._moves
        if rec is not None and not rec.done.is_set() and loop.mode is not Mode.COMMISSIONING:
            rec.end_reason = loop.mode_reason
            rec.done.set()
        if self._state.mode is not loop.mode:
            self._publish_mode()

    def _feed_robot(self, now: float) -> None:
        """RSI cycles the link answered since the last look: the robot's pose, the watchdog's
        input, a running move's record and, while recording, one ``/rsi`` message each (only
        queued: the recorder never blocks)."""
        feed = self._robot_feed
        if not feed:
            return
        recording = self.recorder is not None and self.recorder.armed
        moves = self._moves
        t0 = self.clock.to_monotonic(0.0)  # cycles carry monotonic arrival times
        last = None
        while feed:
            cycle = feed.popleft()
            last = cycle
            t = cycle.t - t0
            if recording:
                payload = msg.rsi_message(cycle)
                if payload is not None:
                    self.loop.record("/rsi", t, payload)
            if moves is not None:
                moves.add(cycle, t)
        if last is None:
            return
        frame = last.frame
        prev = self._robot
        self._robot = RobotReport(
            last.t - t0,
            frame.ipoc,
            frame.actual if frame.actual is not None else None,
            frame.joints if frame.joints is not None else (prev.joints if prev else None),
            frame.delay,
        )
        self.loop.on_robot(last.t - t0)

    def _health(self, now: float) -> None:
        if now - self._health_t < HEALTH_PERIOD_S:
            return
        self._health_t = now
        st = self.link.stats
        try:
            host, port = self.link.address
            listening = f"{host}:{port}"
        except RuntimeError:
            listening = ""
        peer = st.peer
        missing = tuple(getattr(st, "missing", ()) or ())
        robot = self._robot
        if robot is None:
            status = (
                f"waiting for the first datagram on {listening} — check IP_NUMBER and PORT in "
                "the controller's Ethernet configuration and that the RSI program runs"
            )
        elif self._session_stopped(robot):
            status = STOPPED_SESSION
        elif now - robot.t > max(0.1, 10 * self._cycle_s):
            status = f"no datagram for {now - robot.t:.1f} s: RSI stopped on the controller?"
        elif missing:
            status = "the controller does not send " + ", ".join(missing)
        else:
            status = "up"
        mismatch = st.cycle_mismatch
        if mismatch:
            status += f"; {mismatch}"
        self._rsi = RsiHealth(
            connected=(
                robot is not None and now - robot.t < 0.5 and not self._session_stopped(robot)
            ),
            cycle_ms=float(self.settings.robot.rsi.cycle_ms),
            cycles=st.cycles,
            late_replies=st.late_replies,
            delay=st.delay or 0,
            malformed=st.malformed,
            reply_us_p99=st.reply_us_p99,
            listening=listening,
            peer=None if not peer else f"{peer[0]}:{peer[1]}",
            cycle_ms_measured=st.cycle_ms_measured,
            ipoc=st.last_ipoc,
            foreign=st.foreign,
            missing=missing,
            status=status,
        )
        if self.cameras is not None:
            cs = self.cameras.stats
            self._cams = CameraHealth(
                cs.fps, cs.frames, cs.desyncs, cs.dropped, self.settings.camera_rig.source,
                cs.problem,
            )  # fmt: skip
        self._blockers = self._current_blockers(now)

    def _snapshot(self, now: float) -> SystemState:
        self._health(now)
        loop = self.loop
        truth = None
        sim_faults: list[str] = []
        sim = None if self.sim is None else self.sim.status  # reported with each frame
        if sim is not None:
            ball = sim.ball.state
            if ball is not None:
                truth = ball[:3]
                loop.record("/truth", now, msg.Truth(p=ball[:3], v=ball[3:6], spin=ball[6:9]))
            if not sim.robot.running:
                sim_faults.append(f"simulated controller stopped: {sim.robot.stop_reason}")
        robot = self._robot
        pose = None if robot is None or robot.pose is None else robot.pose
        m = loop.measurement
        estimate = loop.juggler.predictor.mean if loop.armed else None
        pred = loop.prediction if isinstance(loop.prediction, ImpactPrediction) else None
        faults = list(sim.faults.names) if sim is not None else []
        if loop.mode in (Mode.FAULT, Mode.ESTOPPED):
            faults.append(loop.mode_reason)
        faults += sim_faults
        if self.recorder is not None and self.recorder.stats.fault:
            faults.append(f"recording stopped: {self.recorder.stats.fault}")
        return SystemState(
            t=now,
            mode=loop.mode,
            bounces=loop.juggler.bounces if loop.armed else 0,
            ball=None if m is None else m.p_world.copy(),
            ball_truth=truth,
            estimate=estimate,
            prediction=pred if loop.armed else None,
            setpoint=loop.setpoint.as_array(),
            racket_pose=None if pose is None else _pose_matrix(pose),
            joints=None if robot is None else robot.joints,
            latency_ms=loop.latency.snapshot(),
            rsi=self._rsi,
            cameras=self._cams,
            faults=tuple(faults),
            throw_id=loop.throw_id,
            rig=self.settings.rig,
            mode_reason=loop.mode_reason,
            arm_blockers=self._blockers,
            robot_pose=pose,
            move=loop.script_name if loop.mode is Mode.COMMISSIONING else "",
        )


__all__ = ["DeviceError", "RobotReport", "Runtime"]
