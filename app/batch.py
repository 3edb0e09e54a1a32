"""Batch runs on virtual time: the live loop's code driven by an event schedule.

Events: camera triggers (60 Hz), RSI cycles (12 or 4 ms, the simulated controller's own
clock), and frame results that become available ``sim.frame_latency_s`` after their
trigger (the live loop's measured transfer + processing time). At each trigger the world is
integrated up to it (≤ 1 ms steps, numba) with the racket on the path the simulated robot
recorded meanwhile. The RSI exchange goes through the in-process transport: the same
responder and controller model as live, without sockets, threads or (by default) XML.

Two camera paths: fast (default) projects the true ball into both cameras with the rig's
pixel noise and triangulates those centres (``StereoPipeline.from_pixels``); ``rendered``
renders both images and runs the real detection, pairing and desync handling.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from core.settings import Settings
from core.throws import Throw
from core.vision import StereoMeasurement
from hardware.cameras import SimulatedCameraPair
from hardware.rsi import InProcessTransport, RsiResponder
from hardware.sim import FaultPlan, SimKukaController, SimWorld

from .clock import VirtualClock
from .loop import ControlLoop, Recorder

FloatArray = npt.NDArray[np.float64]

_CAMERA, _FRAME, _RSI = 0, 1, 2


@dataclass
class FaultCounts:
    """Faults injected in a batch run and how many the system came back from."""

    injected: dict[str, int] = field(default_factory=dict)
    recovered: dict[str, int] = field(default_factory=dict)

    def add(self, name: str, recovered: bool) -> None:
        self.injected[name] = self.injected.get(name, 0) + 1
        if recovered:
            self.recovered[name] = self.recovered.get(name, 0) + 1


class BatchSim:
    """The simulated rig and the control loop on one virtual clock.

    ``rng`` seeds everything (world, robot, cameras) through independent child streams.
    """

    def __init__(
        self,
        settings: Settings,
        seed: int = 0,
        rendered: bool = False,
        faults: FaultPlan | None = None,
        recorder: Recorder | None = None,
    ) -> None:
        self.settings = settings
        self.faults = faults if faults is not None else FaultPlan()
        streams = np.random.default_rng(seed).spawn(4)
        self.rng_faults = streams[3]
        self.clock = VirtualClock()
        self.world = SimWorld(settings, streams[0])
        self.robot = SimKukaController(settings, streams[1], self.faults)
        self.transport = InProcessTransport()
        self.responder = RsiResponder(settings, self.transport)
        self.responder.start()
        self.loop = ControlLoop(settings, self.responder, recorder, publish_on_frame=False)
        self.rendered = rendered
        rig_settings = settings.camera_rig.model_copy(update={"drop_probability": self.faults.drop})
        cam_settings = settings.model_copy(update={"camera_rig": rig_settings})
        self.cameras = SimulatedCameraPair(cam_settings, streams[2], rig=self.loop.rig)
        self.rng_pixels = streams[2]
        self.pixel_std = settings.camera_rig.centroid_std_px
        self.size = np.array([settings.camera_rig.width, settings.camera_rig.height])
        self.camera_period = 1.0 / settings.camera_rig.rate_hz
        self.rsi_period = settings.robot.rsi.cycle_ms * 1e-3
        self.latency = settings.sim.frame_latency_s
        self.fault_counts = FaultCounts()
        self._events: list[tuple[float, int, int, object]] = []
        self._seq = itertools.count()
        self._next_desync = self.faults.desync_interval_s if self.faults.desync else np.inf
        self._pending_recovery: list[tuple[float, str]] = []
        self._trigger = 0
        self._push(0.0, _CAMERA, None)
        self._push(0.0, _RSI, None)
        self.on_event: Callable[[float], None] | None = None
        self.cost_s = {"world": 0.0, "camera": 0.0, "loop": 0.0, "rsi": 0.0}
        """Wall time spent per kind of work: world integration (incl. the robot's motion
        model queried for racket poses), camera (measurement or rendering + detection),
        loop (predictor, controller), rsi (envelope, codec, responder, robot model)."""

    # -- running --------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.clock.now()

    def throw(self, throw: Throw | None = None) -> Throw:
        """Release a ball now (the world is brought up to now first)."""
        self.world.advance_to(self.t, self.robot)
        return self.world.throw(throw)

    def run_until(self, t_end: float, stop: Callable[[], bool] | None = None) -> None:
        """Process every event up to ``t_end`` (s), or until ``stop()`` returns True."""
        cost = self.cost_s
        clock = time.perf_counter
        while self._events and self._events[0][0] <= t_end:
            t, _, kind, payload = heapq.heappop(self._events)
            self.clock.advance_to(t)
            c1 = clock()
            if kind == _CAMERA:
                # only the cameras look at the world: integrate it up to each trigger, the
                # racket on the path the arm recorded meanwhile
                self.world.advance_to(t, self.robot)
                c0, c1 = c1, clock()
                cost["world"] += c1 - c0
                self._camera(t)
                cost["camera"] += clock() - c1
            elif kind == _FRAME:
                t_trigger, m = payload  # type: ignore[misc]
                self.loop.on_measurement(t_trigger, m, now=t)
                cost["loop"] += clock() - c1
            else:
                self._rsi(t)
                cost["rsi"] += clock() - c1
            if self.on_event is not None:
                self.on_event(t)
            if stop is not None and stop():
                return
        self.world.advance_to(t_end, self.robot)
        self.clock.advance_to(max(self.t, t_end))

    def close(self) -> None:
        self.responder.stop()

    # -- events ---------------------------------------------------------------------------
    def _push(self, t: float, kind: int, payload: object) -> None:
        heapq.heappush(self._events, (t, next(self._seq), kind, payload))

    def _camera(self, t: float) -> None:
        self._trigger += 1
        self._push(self._trigger * self.camera_period, _CAMERA, None)
        self._settle_recoveries(t)
        desync = t >= self._next_desync
        if desync:
            self._next_desync += self.faults.desync_interval_s
            self._pending_recovery.append((t, "desync"))
        state = self.world.state
        if self.rendered:
            if desync:
                self.cameras.inject("desync")
            for frame in self.cameras.capture(t, state):
                m = self.loop.pipeline.process(frame.left, frame.right, self.loop.hint(t))
                self._push(frame.t_trigger + self.latency, _FRAME, (frame.t_trigger, m))
            return
        # fast path: a desynced or dropped frame never reaches the loop
        lost = desync or (
            self.faults.drop > 0.0 and self.rng_faults.random() > (1.0 - self.faults.drop) ** 2
        )
        if lost:
            if not desync:
                self._pending_recovery.append((t, "drop"))
            return
        self._push(t + self.latency, _FRAME, (t, self._measure(state)))

    def _measure(self, state: FloatArray | None) -> StereoMeasurement | None:
        """The ball's projection in both cameras with centroid noise, triangulated."""
        if state is None:
            return None
        p = state[:3]
        px = np.empty((2, 2))
        for i, cam in enumerate(self.loop.rig.cameras):
            u, v, depth = cam.project_one(p)
            if not (depth > 0.0 and 0.0 <= u < self.size[0] and 0.0 <= v < self.size[1]):
                return None
            px[i] = u, v
        px = px + self.rng_pixels.normal(scale=self.pixel_std, size=px.shape)
        return self.loop.pipeline.from_pixels(px[0], px[1])

    def _rsi(self, t: float) -> None:
        self._push(t + self.rsi_period, _RSI, None)
        self.loop.tick(t)
        reply = self.transport.exchange(self.robot, t)
        if reply is not None:
            self.loop.on_robot(t)

    def _settle_recoveries(self, t: float) -> None:
        """A fault counts as recovered once the loop has had a frame after it and is still
        armed (or was never armed): judged 0.5 s after the fault."""
        keep = []
        for t_fault, name in self._pending_recovery:
            if t - t_fault < 0.5:
                keep.append((t_fault, name))
                continue
            self.fault_counts.add(name, self.loop.watchdog.expired(t) is None)
        self._pending_recovery = keep
