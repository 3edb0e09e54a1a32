"""The simulated rig as hardware: world, two triggered cameras and a KUKA controller that
meet the runtime only through the interfaces real devices have — a camera pair delivering
frames, and RSI datagrams over UDP to the PC's responder.

``SimulatedRig`` owns the ``sim-world`` thread (the ball, its contacts with the racket on
the path the simulated arm really moved, the floor), the ``sim-cameras`` trigger thread
and the ``sim-kuka`` controller thread. The same object runs embedded in ``juggler serve``
(the default rig) and inside ``juggler twin`` (the rig as a separate process). Besides what
real hardware offers it has what a simulator can do: throw balls, inject faults, tell the
truth, and play the operator at the pendant (restart RSI, hold a ball on the racket).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from core.faults import FaultPlan, parse_faults
from core.settings import Settings
from core.throws import Throw

from ..cameras import SimulatedCameraPair
from ._controller import ControllerStats, SimKukaController
from ._world import BallSnapshot, RacketHit, SimWorld

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger(__name__)

# wall-clock period of the world thread: each camera trigger advances the world to its own
# time, so the thread only carries it on between frames (floor, hits, automatic throws);
# waking at 500 Hz took 4x the CPU (2.9 s against 0.6 s in 40 s) from the runtime's interpreter
WORLD_STEP_S = 0.008
# The world thread stays this many camera periods behind the clock, so a camera trigger that
# wakes a little late still finds the world before its trigger time and sees the ball where
# it was then (a world already past it would show a later ball under an earlier time stamp)
WORLD_LAG_PERIODS = 2.0


class SimulatedRig:
    """World + cameras + controller on ``clock`` (s, monotonic); see the module docstring.

    ``auto_throw``: throw a random ball ``sim.throw_interval_s`` after the last one left play.
    """

    def __init__(self, settings: Settings, clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.clock = clock
        rngs = np.random.default_rng(settings.sim.seed).spawn(3)
        self.world = SimWorld(settings, rngs[0])
        self.robot = SimKukaController(settings, rngs[1])
        self.cameras = SimulatedCameraPair(settings, rngs[2], ball_at=self._ball_at, clock=clock)
        self.auto_throw = settings.sim.auto_throw
        self.faults = FaultPlan()
        self._lock = threading.Lock()  # the world vs the threads that advance or read it
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ball_on_racket = False
        self._hits: list[RacketHit] = []
        self._address: tuple[str, int] | None = None
        self._restart_at: float | None = None
        self._world_lag_s = WORLD_LAG_PERIODS / settings.camera_rig.rate_hz

    # -- lifecycle ---------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Load the world's and the renderer's compiled kernels before the threads start, so
        the first ball is not integrated late while they load."""
        world = SimWorld(self.settings, np.random.default_rng(0))
        world.throw(Throw(np.array([2.8, 0.0, 1.4]), np.array([-3.0, 0.0, 2.0]), np.zeros(3)))
        racket = np.eye(4)
        racket[:3, 3] = self.settings.work_zone.home_m
        world.advance_to(0.1, lambda _t: racket)
        # the arm's motion model and the path the world reads from it (their own kernels)
        robot = SimKukaController(self.settings, np.random.default_rng(0))
        world.advance_to(0.2, robot)
        robot.racket_pose_at(0.2)  # a ball held on the racket (the robot-to-camera tour)
        self.cameras.render(0.2, world.state)

    def start(self, rsi_address: tuple[str, int]) -> None:
        """Switch RSI on towards the PC at ``rsi_address``, start the cameras and the world."""
        if self._thread is not None:
            return
        self._address = rsi_address
        self._stop.clear()
        self.robot.start(rsi_address, clock=self.clock)
        self.cameras.start()
        self._thread = threading.Thread(target=self._world_main, name="sim-world", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.cameras.stop()
        self.robot.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None

    # -- what a simulator can do ---------------------------------------------------------------
    def throw(self, throw: Throw | None = None) -> Throw:
        """Release a ball now (a random human throw unless given)."""
        with self._lock:
            self._ball_on_racket = False
            self.world.advance_to(self.clock(), self.robot)
            return self.world.throw(throw)

    def remove_ball(self) -> None:
        """The operator catches the ball: out of play."""
        with self._lock:
            self._ball_on_racket = False
            self.world.remove_ball()

    def hold_ball_on_racket(self, on: bool = True) -> None:
        """A ball lying at the centre of the racket face (robot-to-camera calibration)."""
        with self._lock:
            self.world.remove_ball()
            self._ball_on_racket = on

    def inject_fault(self, spec: str) -> FaultPlan:
        """Faults of SPEC Sec. 5 (``FaultSpecError`` names a bad part). ``desync`` makes one
        camera miss its next trigger (once per call); ``stall:S`` silences both cameras for S
        seconds (once per call); ``drop:P`` and ``udp-loss:P`` set loss probabilities,
        ``deadtime-jitter:S`` the controller's extra jitter."""
        given = parse_faults(spec)
        plan = parse_faults(spec, self.faults)
        if given.desync:
            self.cameras.inject("desync")
        if given.stall_s > 0.0:
            self.cameras.stall(given.stall_s)
        self.cameras.drop_probability = plan.drop
        self.robot.faults = plan  # udp-loss and deadtime-jitter act there
        self.faults = plan
        return plan

    @property
    def robot_stats(self) -> ControllerStats:
        """The simulated controller's counters (its RSI session, why it stopped)."""
        return self.robot.stats

    def halt_robot(self, reason: str, jog_m: FloatArray | None = None) -> None:
        """The controller stops its RSI session for ``reason`` (as at an axis limit), the
        flange first moved by ``jog_m`` (3,) m: the robot stopping on its own, for tests."""
        self.robot.halt(reason, jog_m)

    @property
    def robot_stopped(self) -> bool:
        """The simulated controller has stopped its RSI session (limit, timeout, e-stop)."""
        return not self.robot.stats.running

    def restart_robot(self, wait_timeout: bool = True) -> bool:
        """The operator restarts RSI on the pendant after the controller stopped: a new
        session, once the old one has been silent for the controller's Timeout (as a
        responder that pins its peer requires) — at once with ``wait_timeout=False``, when
        the responder was told the session ended. True when it had stopped."""
        if self.robot.stats.running:
            return False
        rsi = self.settings.robot.rsi
        wait = rsi.timeout_cycles * rsi.cycle_ms * 1e-3 if wait_timeout else 0.0
        self._restart_at = self.clock() + wait
        return True

    def snapshot(self) -> BallSnapshot:
        """The truth: the ball now (state None when none is in play)."""
        with self._lock:
            return self.world.snapshot()

    def take_hits(self) -> list[RacketHit]:
        """Racket hits since the last call, oldest first."""
        with self._lock:
            hits, self._hits = self._hits, []
            return hits

    # -- threads ------------------------------------------------------------------------------
    def _ball_at(self, t: float) -> FloatArray | None:
        """What the cameras see at trigger time ``t``: the ball's state (9,) or None."""
        with self._lock:
            if self._ball_on_racket:
                T = self.robot.racket_pose_at(t)
                out = np.zeros(9)
                out[:3] = T[:3, 3] + T[:3, 2] * self.settings.ball.radius_m
                return out
            self.world.advance_to(t, self.robot)
            return None if self.world.state is None else self.world.state.copy()

    def _world_main(self) -> None:
        next_auto = self.clock() + 0.5
        interval = self.settings.sim.throw_interval_s
        while not self._stop.wait(WORLD_STEP_S):
            try:
                now = self.clock()
                if self._restart_at is not None and now >= self._restart_at:
                    self._restart_at = None
                    if not self.robot.stats.running:
                        self.robot.restart()
                with self._lock:
                    self.world.advance_to(now - self._world_lag_s, self.robot)
                    self._hits += self.world.take_hits()
                    in_play = self.world.state is not None or self._ball_on_racket
                    if in_play:
                        next_auto = now + interval
                    elif self.auto_throw and now >= next_auto:
                        self.world.throw()
            except Exception:  # the world must keep running; the error is logged
                log.exception("world step failed")
