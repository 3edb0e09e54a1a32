"""The simulated rig in its own process: the runtime meets it as it meets real devices.

A real rig's world, cameras and controller spend none of the PC's interpreter: the cameras
fill buffers from their own hardware, the controller is another computer. Embedded in the
runtime's process, the simulated rig's threads shared its GIL with the loop (controller,
renderer and world: 3.4, 3.2 and 0.6 s of CPU in 35 s beside the loop's 5.3 s), which no
real device does. ``SimulatedRigProcess`` runs ``SimulatedRig`` in a child interpreter
(``hardware.sim._process_child``); the runtime sees:

* the robot: the child's simulated KR C4 sends RSI datagrams to the runtime's responder over
  UDP, as before (and as a real one does);
* the cameras: ``ProcessCameraPair``, a ``CameraPair`` whose frames the child writes into a
  shared ring (``FrameRing``: a memfd both map, ``RING`` slots of two images and a header
  with a sequence number) and announces on a Unix SEQPACKET socket; ``read()`` copies the
  announced slot out and checks the sequence number again, so a slot the child overwrote
  meanwhile is a dropped frame, never a torn image;
* the simulator's own powers (throw, faults, the truth, the pendant): calls over a second
  SEQPACKET socket, answered by the child's main thread; each answer and each frame carries
  the rig's status (ball, controller counters, camera counters, faults), so the loop reads
  the truth without asking.

Start-up: the constructor launches the child, which imports, builds and warms its kernels
while the runtime warms its own (``warm_up()`` waits for it); ``start()`` hands it the
responder's address and the runtime's clock origin (``time.monotonic()`` is one clock for
every process of the machine). The child leaves when its command socket closes, so it never
outlives the runtime; with ``reuse_rig_processes(True)`` (the test suite) a stopped rig's
child waits for the interpreter's next rig instead, until that interpreter exits.
"""

from __future__ import annotations

import atexit
import itertools
import logging
import mmap
import os
import pickle
import select
import socket
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from core.errors import JugglerError
from core.faults import FaultPlan
from core.settings import Settings
from core.throws import Throw

from ..cameras import CameraPairStats, StereoFrame
from ._controller import ControllerStats
from ._world import BallSnapshot, RacketHit

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger(__name__)

RING = 8  # frame slots: 133 ms of frames at 60 Hz before the child reuses one
STATUS_PERIOD_S = 0.05  # the child's status between frames (cameras stalled, none running)
READY_TIMEOUT_S = 300.0  # a fresh checkout compiles the world's kernels in the child first
CALL_TIMEOUT_S = 10.0
_MAX_MESSAGE = 1 << 20
_HEADER = np.dtype([("seq", "<i8"), ("t", "<f8"), ("counter", "<i8"), ("c0", "<i8"), ("c1", "<i8")])
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])  # the directory holding `hardware`


class SimProcessError(JugglerError, RuntimeError):
    """The simulated rig's process is gone or does not answer."""


@dataclass(frozen=True)
class RigStatus:
    """What the child reports with every frame and answer: ``n`` orders the reports."""

    n: int
    ball: BallSnapshot
    robot: ControllerStats
    cameras: CameraPairStats
    faults: FaultPlan
    auto_throw: bool
    undelivered: int  # frames the runtime did not take in time (its socket was full)


class FrameRing:
    """``RING`` slots of a stereo frame in a shared mapping of ``fd`` (see the module
    docstring); ``shapes`` the (H, W) of the left and right images."""

    def __init__(self, fd: int, shapes: tuple[tuple[int, int], tuple[int, int]]) -> None:
        self.shapes = shapes
        self._map = mmap.mmap(fd, self.size(shapes))
        self.header = np.ndarray((RING,), dtype=_HEADER, buffer=self._map)
        offset = 64 * RING
        self.images = []
        for h, w in shapes:
            self.images.append(np.ndarray((RING, h, w), np.uint8, buffer=self._map, offset=offset))
            offset += RING * h * w

    @staticmethod
    def size(shapes: tuple[tuple[int, int], tuple[int, int]]) -> int:
        return 64 * RING + RING * sum(h * w for h, w in shapes)

    def write(self, seq: int, frame: StereoFrame) -> None:
        """Frame number ``seq`` (1, 2, ...) into its slot; the slot reads as being written
        (seq −1) until it is complete."""
        slot = seq % RING
        seqs = self.header["seq"]
        seqs[slot] = -1
        for k, image in enumerate(frame.images):
            if image.shape != self.shapes[k]:
                raise ValueError(f"camera {k} image {image.shape}, the ring holds {self.shapes[k]}")
            self.images[k][slot] = image
        h = self.header[slot : slot + 1]
        h["t"], h["counter"] = frame.t_trigger, frame.counter
        h["c0"], h["c1"] = frame.counters
        seqs[slot] = seq

    def read(self, seq: int) -> StereoFrame | None:
        """Frame ``seq`` copied out of the ring; None when its slot holds another by now."""
        slot = seq % RING
        seqs = self.header["seq"]
        if seqs[slot] != seq:
            return None
        row = self.header[slot].copy()
        left, right = (np.array(images[slot]) for images in self.images)
        if seqs[slot] != seq:
            return None  # overwritten while we copied
        return StereoFrame(
            float(row["t"]), int(row["counter"]), (left, right), (int(row["c0"]), int(row["c1"]))
        )

    def close(self) -> None:
        self.header = None  # type: ignore[assignment]
        self.images = []
        try:
            self._map.close()
        except BufferError:  # a frame view still alive: the mapping goes with it
            pass


class ProcessCameraPair:
    """The rig process's cameras as a ``CameraPair`` (frames from the shared ring). Started
    and stopped with the rig (``SimulatedRigProcess.start``/``stop``)."""

    def __init__(self, rig: SimulatedRigProcess) -> None:
        self._rig = rig
        self._dropped = 0  # announced frames overwritten before they were read

    def start(self) -> None:
        """Nothing of its own: the rig's process triggers the cameras."""

    def stop(self) -> None:
        """Nothing of its own: the rig's process stops the cameras."""

    def read(self, timeout_s: float) -> StereoFrame | None:
        deadline = time.monotonic() + max(timeout_s, 0.0)
        rig = self._rig
        while True:
            child, ring = rig._child, rig._ring
            if child is None or ring is None:
                time.sleep(max(0.0, deadline - time.monotonic()))
                return None
            sock = child.frames
            try:
                data = sock.recv(_MAX_MESSAGE, socket.MSG_DONTWAIT)
            except BlockingIOError:
                wait = deadline - time.monotonic()
                if wait <= 0.0:
                    return None
                try:
                    ready, _, _ = select.select([sock], [], [], wait)
                except (OSError, ValueError):  # closed by stop() meanwhile
                    return None
                if not ready:
                    return None
                continue
            except OSError:
                return None
            if not data:  # the child is gone
                time.sleep(max(0.0, deadline - time.monotonic()))
                return None
            kind, seq, status = pickle.loads(data)
            rig._take_status(status)
            if kind == "frame":
                frame = ring.read(seq)
                if frame is not None:
                    return frame
                self._dropped += 1

    @property
    def stats(self) -> CameraPairStats:
        status = self._rig.status
        problem = self._rig.problem
        if status is None:
            return CameraPairStats(problem=problem)
        c = status.cameras
        dropped = c.dropped + status.undelivered + self._dropped
        return CameraPairStats(c.frames, c.desyncs, dropped, c.fps, problem or c.problem)


class SimulatedRigProcess:
    """``SimulatedRig`` in a child process on the runtime's ``clock`` (s, monotonic); see the
    module docstring. The same simulator's powers as the embedded rig, as calls."""

    def __init__(self, settings: Settings, clock: Callable[[], float] = time.monotonic) -> None:
        from core.vision import StereoRig

        self.settings = settings
        self.clock = clock
        cams = StereoRig.from_settings(settings.camera_rig).cameras
        self._shapes = tuple((c.height, c.width) for c in cams)
        self.cameras = ProcessCameraPair(self)
        self._status: RigStatus | None = None
        self._status_lock = threading.Lock()
        self._call_lock = threading.Lock()
        self._child: _Child | None = None  # the process and our ends of its sockets
        self._ring: FrameRing | None = None
        self._ready = False
        self._running = False
        self._launch()

    # -- lifecycle ---------------------------------------------------------------------------
    def _launch(self) -> None:
        fd = os.memfd_create("juggler-sim-frames", 0)
        try:
            os.ftruncate(fd, FrameRing.size(self._shapes))
            self._ring = FrameRing(fd, self._shapes)
            child = _POOL.take() or _Child.launch()
            try:
                payload = pickle.dumps((self.settings.model_dump_json(), self._shapes))
                socket.send_fds(child.commands, [payload], [fd])
            except OSError:  # a pooled child that died meanwhile: a fresh one
                child.close()
                child = _Child.launch()
                socket.send_fds(child.commands, [payload], [fd])
        finally:
            os.close(fd)
        self._child = child
        self._ready = False
        self._reaper = weakref.finalize(self, child.close)

    def warm_up(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Wait until the child has built the rig and loaded its kernels (it began at
        construction); ``SimProcessError`` if it failed."""
        with self._call_lock:
            self._await_ready(timeout_s)

    def _await_ready(self, timeout_s: float) -> None:
        if self._ready:
            return
        if self._child is None:
            self._launch()
        kind, value, status = self._receive(timeout_s, "start")
        if kind != "ready":
            raise SimProcessError(f"simulated rig process failed to start: {value}")
        self._take_status(status)
        self._ready = True

    def start(self, rsi_address: tuple[str, int]) -> None:
        """Switch RSI on towards the PC at ``rsi_address``, start the cameras and the world
        (a stopped rig's process is launched again)."""
        if self._running:
            return
        self.warm_up()
        origin = time.monotonic() - self.clock()  # the runtime's clock in the child
        self._call("start", (str(rsi_address[0]), int(rsi_address[1])), origin)
        self._running = True

    def stop(self) -> None:
        """Stop the rig and its process (idempotent); with ``reuse_rig_processes(True)`` the
        process waits, rig-less, for this interpreter's next ``SimulatedRigProcess``."""
        if self._child is None:
            return
        if self._running and self._child.proc.poll() is None:
            try:
                self._call("stop", timeout_s=5.0)
            except SimProcessError as exc:
                log.warning("simulated rig process: %s", exc)
        self._running = False
        if _POOL.enabled and self._ready and self._release():
            self._reaper.detach()  # the child serves the next rig of this process
            _POOL.give(self._child)
        else:
            self._reaper()  # closes the sockets (the child leaves on it) and waits for it
        ring, self._ring = self._ring, None
        if ring is not None:
            ring.close()
        self._child = None
        self._ready = False

    def _release(self) -> bool:
        """Ask the child to forget its rig and wait for the next; its frame socket drained.
        False when it cannot (the caller closes it then)."""
        try:
            self._call("release", timeout_s=5.0)
        except Exception as exc:  # noqa: BLE001 - any failure: the child is not reused
            log.debug("simulated rig process not reused: %s", exc)
            return False
        assert self._child is not None
        try:
            while self._child.frames.recv(_MAX_MESSAGE, socket.MSG_DONTWAIT):
                pass  # the last session's frames, announced before its forwarder stopped
        except BlockingIOError:
            return True
        except OSError:
            pass
        return False

    @property
    def running(self) -> bool:
        return self._running

    @property
    def pid(self) -> int | None:
        return None if self._child is None else self._child.proc.pid

    @property
    def problem(self) -> str | None:
        """Why the rig delivers nothing (its process died), else None."""
        child = self._child
        if child is not None and child.proc.poll() is not None:
            return f"simulated rig process exited (status {child.proc.returncode})"
        return None

    # -- the simulator's powers ----------------------------------------------------------------
    @property
    def status(self) -> RigStatus | None:
        """The newest status the child reported (every frame, and between frames)."""
        return self._status

    def throw(self, throw: Throw | None = None) -> Throw:
        return self._call("throw", throw)

    def remove_ball(self) -> None:
        self._call("remove_ball")

    def hold_ball_on_racket(self, on: bool = True) -> None:
        self._call("hold_ball_on_racket", bool(on))

    def inject_fault(self, spec: str) -> FaultPlan:
        return self._call("inject_fault", str(spec))

    def restart_robot(self, wait_timeout: bool = True) -> bool:
        return self._call("restart_robot", bool(wait_timeout))

    def halt_robot(self, reason: str, jog_m: FloatArray | None = None) -> None:
        self._call("halt_robot", str(reason), None if jog_m is None else np.asarray(jog_m, float))

    def snapshot(self) -> BallSnapshot:
        """The truth now (asked of the child; ``status.ball`` is the last one reported)."""
        return self._call("snapshot")

    def take_hits(self) -> list[RacketHit]:
        return self._call("take_hits")

    @property
    def robot_stats(self) -> ControllerStats:
        return self._call("robot_stats")

    @property
    def robot_stopped(self) -> bool:
        return not self.robot_stats.running

    @property
    def faults(self) -> FaultPlan:
        status = self._status
        return FaultPlan() if status is None else status.faults

    @property
    def auto_throw(self) -> bool:
        status = self._status
        return self.settings.sim.auto_throw if status is None else status.auto_throw

    @auto_throw.setter
    def auto_throw(self, on: bool) -> None:
        self._call("set_auto_throw", bool(on))

    # -- internals -----------------------------------------------------------------------------
    def _take_status(self, status: RigStatus | None) -> None:
        if status is None:
            return
        with self._status_lock:
            if self._status is None or status.n > self._status.n:
                self._status = status

    def _call(self, name: str, *args: Any, timeout_s: float = CALL_TIMEOUT_S) -> Any:
        with self._call_lock:
            if self._child is None:
                raise SimProcessError(f"{name}: the simulated rig's process is not running")
            self._await_ready(READY_TIMEOUT_S)
            try:
                self._child.commands.sendall(pickle.dumps((name, args)))
            except OSError as exc:
                raise SimProcessError(f"{name}: {self.problem or exc}") from None
            kind, value, status = self._receive(timeout_s, name)
        self._take_status(status)
        if kind == "err":
            raise value
        return value

    def _receive(self, timeout_s: float, what: str) -> tuple[str, Any, RigStatus | None]:
        assert self._child is not None
        sock, proc = self._child.commands, self._child.proc
        deadline = time.monotonic() + timeout_s
        while True:
            ready, _, _ = select.select([sock], [], [], min(0.5, timeout_s))
            if ready:
                data = sock.recv(_MAX_MESSAGE)
                if data:
                    return pickle.loads(data)
                proc.wait(timeout=5.0)
            if proc.poll() is not None:
                raise SimProcessError(f"{what}: {self.problem}")
            if time.monotonic() > deadline:
                raise SimProcessError(f"{what}: no answer from the simulated rig's process")

    def __enter__(self) -> SimulatedRigProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@dataclass
class _Child:
    """One rig process and the parent's ends of its sockets."""

    proc: subprocess.Popen
    commands: socket.socket
    frames: socket.socket

    @classmethod
    def launch(cls) -> _Child:
        cmd_parent, cmd_child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        frames_parent, frames_child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_PACKAGE_ROOT, env.get("PYTHONPATH")) if p)
        fds = (cmd_child.fileno(), frames_child.fileno())
        try:
            proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "hardware.sim._process_child",
                    *(str(f) for f in fds),
                    str(logging.getLogger().getEffectiveLevel()),
                ],
                pass_fds=fds,
                env=env,
                stdin=subprocess.DEVNULL,
            )
        except BaseException:
            cmd_parent.close()
            frames_parent.close()
            raise
        finally:
            cmd_child.close()
            frames_child.close()
        return cls(proc, cmd_parent, frames_parent)

    def close(self) -> None:
        """Close our ends (the child leaves on it) and wait for it to exit."""
        for sock in (self.commands, self.frames):
            try:
                sock.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class _ChildPool:
    """Idle rig processes of this interpreter, for the next ``SimulatedRigProcess`` (off
    unless ``reuse_rig_processes(True)``): a child imports for seconds, a rig builds in a
    fraction of one. A process that builds one runtime (``juggler serve``) has no use for it;
    one that builds many in a row (a test session) does."""

    def __init__(self, size: int = 2) -> None:
        self.enabled = False
        self._size = size
        self._idle: list[_Child] = []
        self._lock = threading.Lock()

    def take(self) -> _Child | None:
        with self._lock:
            while self._idle:
                child = self._idle.pop()
                if child.proc.poll() is None:
                    return child
                child.close()
        return None

    def give(self, child: _Child) -> None:
        with self._lock:
            if self.enabled and len(self._idle) < self._size:
                self._idle.append(child)
                return
        child.close()

    def clear(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for child in idle:
            child.close()


_POOL = _ChildPool()
atexit.register(_POOL.clear)


def reuse_rig_processes(on: bool) -> None:
    """Keep the processes of stopped simulated rigs for the next ones (see ``_ChildPool``);
    off closes the idle ones."""
    _POOL.enabled = bool(on)
    if not on:
        _POOL.clear()


class ChildServer:
    """The child's side: the rig, its frame forwarder and the command table."""

    def __init__(self, rig: Any, ring: FrameRing, frames: socket.socket, clock: Any) -> None:
        self.rig = rig
        self.ring = ring
        self.frames = frames
        self.clock = clock
        self.undelivered = 0
        self._n = itertools.count(1)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def status(self) -> RigStatus:
        rig = self.rig
        return RigStatus(
            next(self._n),
            rig.snapshot(),
            rig.robot_stats,
            rig.cameras.stats,
            rig.faults,
            bool(rig.auto_throw),
            self.undelivered,
        )

    def handle(self, name: str, args: tuple) -> Any:
        rig = self.rig
        if name == "start":
            address, origin = args
            self.clock.origin = float(origin)
            rig.start(tuple(address))
            self._stop.clear()
            self._thread = threading.Thread(target=self._forward, name="sim-frames", daemon=True)
            self._thread.start()
            return None
        if name in ("stop", "release"):
            self.stop()
            return None
        if name == "set_auto_throw":
            rig.auto_throw = bool(args[0])
            return None
        if name in ("robot_stats", "robot_stopped"):
            return getattr(rig, name)
        if name in _CALLS:
            return getattr(rig, name)(*args)
        raise ValueError(f"simulated rig process: unknown call {name!r}")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.rig.stop()

    def _forward(self) -> None:
        seq = 0
        last = -1.0
        cameras = self.rig.cameras
        while not self._stop.is_set():
            frame = cameras.read(STATUS_PERIOD_S)
            now = time.monotonic()
            if frame is not None:
                seq += 1
                self.ring.write(seq, frame)
                message = ("frame", seq, self.status())
            elif now - last >= STATUS_PERIOD_S:
                message = ("status", 0, self.status())
            else:
                continue
            last = now
            try:
                self.frames.send(pickle.dumps(message), socket.MSG_DONTWAIT)
            except BlockingIOError:  # the runtime is not reading: the frame is lost
                self.undelivered += frame is not None
            except OSError:
                return  # the runtime is gone


_CALLS = frozenset(
    {
        "throw",
        "remove_ball",
        "hold_ball_on_racket",
        "inject_fault",
        "restart_robot",
        "halt_robot",
        "snapshot",
        "take_hits",
    }
)
