"""A camera pair from two OpenCV ``VideoCapture`` sources: V4L2/UVC devices (an index such as
``"0"`` or a path such as ``/dev/video0``), network streams (``http://…`` MJPEG, ``rtsp://…``,
``udp://…``, through FFmpeg), GStreamer pipelines (text containing ``!``, where OpenCV has
GStreamer) or video files.

Live sources run one ``opencv-camera-<i>`` thread each: grab, stamp with the host clock at
the grab minus ``camera_rig.latency_s`` (exposure → arrival, measured for the set-up), decode,
then pair by timestamp within the tolerance (free-running cameras), so neither camera waits for
the other. Cameras whose images carry their frame counter (``camera_rig.embedded_counter``,
see ``_embedded``) are stamped on their trigger grid instead, which a busy reader or a
buffering stream cannot skew, and paired as triggered cameras (a counter step is a desync). A source that stops delivering is reported in ``stats.problem``, released and
reopened until it is back (an unplugged camera or a cut network only needs a reset of the
runtime once it returns). Devices get the configured size, rate, exposure and pixel format;
the first frame of every source must have the configured size.

Video files are read by one thread, both back to back, stamped with their own position
(``CAP_PROP_POS_MSEC``), so a replay pairs exactly as it was recorded.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2

from core.settings import CameraRigSettings

from ._embedded import TriggerClock, blank_counter, read_counter
from ._frame import CameraError, CameraImage, CameraPairStats, StereoFrame, to_mono8
from ._pairing import FramePairer

log = logging.getLogger(__name__)

NAMES = ("left", "right")
_REOPEN_S = (0.05, 0.2, 0.5, 1.0, 2.0)  # back-off between reopening a lost source


def source_kind(source: str) -> str:
    """``"device"``, ``"stream"``, ``"pipeline"`` or ``"file"`` for a ``camera_rig.devices`` entry."""
    s = source.strip()
    if s.isdigit() or s.startswith("/dev/"):
        return "device"
    if "://" in s:
        return "stream"
    if "!" in s:
        return "pipeline"
    return "file"


def _open_capture(source: str, open_timeout_s: float, read_timeout_s: float) -> cv2.VideoCapture:
    kind = source_kind(source)
    if kind == "device":
        target: int | str = int(source) if source.isdigit() else source
        if isinstance(target, str) and not os.path.exists(target):
            raise CameraError(source, "no such device (is the camera plugged in?)")
        cap = cv2.VideoCapture(target, cv2.CAP_V4L2 if os.name == "posix" else cv2.CAP_ANY)
    elif kind == "stream":
        ms = [
            cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
            int(open_timeout_s * 1e3),
            cv2.CAP_PROP_READ_TIMEOUT_MSEC,
            int(read_timeout_s * 1e3),
        ]
        cap = cv2.VideoCapture(source, cv2.CAP_FFMPEG, ms)
    elif kind == "pipeline":
        cap = cv2.VideoCapture(source, cv2.CAP_GSTREAMER)
    else:
        if not Path(source).is_file():
            raise CameraError(source, "no such video file")
        cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        cap.release()
        hint = {
            "device": "check the device index/path and that this user may open it (group video)",
            "stream": "check the URL and that the camera or stream server is up",
            "pipeline": "this OpenCV build may lack GStreamer",
            "file": "not a video OpenCV can read",
        }[kind]
        raise CameraError(source, f"OpenCV cannot open it ({hint})")
    return cap


def _configure_device(cap: cv2.VideoCapture, rig: CameraRigSettings, name: str) -> list[str]:
    """Ask a device for the configured format; returns what it refused (for the log)."""
    refused = []
    if rig.fourcc is not None:
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*rig.fourcc))
    cap.set(cv2.CAP_PROP_FRAME_WIDTH, rig.width)
    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, rig.height)
    cap.set(cv2.CAP_PROP_FPS, rig.rate_hz)
    if abs(cap.get(cv2.CAP_PROP_FPS) - rig.rate_hz) > 0.5:
        refused.append(f"{rig.rate_hz:g} fps (gives {cap.get(cv2.CAP_PROP_FPS):g})")
    # V4L2: manual exposure (menu value 1), exposure_time_absolute in units of 100 µs
    cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)
    if not cap.set(cv2.CAP_PROP_EXPOSURE, rig.exposure_s * 1e4):
        refused.append(f"exposure {rig.exposure_s * 1e3:g} ms")
    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
    if refused:
        log.warning("camera %s: the device refused %s", name, ", ".join(refused))
    return refused


class OpenCvCameraPair:
    """``sources = (left, right)`` (``camera_rig.devices``); see the module docstring.

    ``rig``: the camera settings (size, rate, exposure, pixel format, pairing tolerance,
    latency); a bare ``rate_hz`` is enough for files. Files are read as fast as the reader
    consumes them unless ``realtime``; the pair is ``finished`` when a file ends (``read``
    then returns None at once).
    """

    def __init__(
        self,
        sources: tuple[str, str],
        rate_hz: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        realtime: bool = False,
        queue_size: int = 8,
        rig: CameraRigSettings | None = None,
    ) -> None:
        if rig is None:
            rig = CameraRigSettings(rate_hz=rate_hz if rate_hz is not None else 60.0)
        self.rig = rig
        self.sources = tuple(str(s) for s in sources)
        self.rate_hz = rig.rate_hz if rate_hz is None else rate_hz
        self.realtime = realtime
        self._clock = clock
        kinds = {source_kind(s) == "file" for s in self.sources}
        if len(kinds) != 1:
            raise CameraError(
                "camera_rig.devices", "a mix of a video file and a live source cannot be paired"
            )
        self._is_file = kinds == {True}
        self._embedded = rig.embedded_counter and not self._is_file
        self._pairer = FramePairer(
            1.0 / self.rate_hz,
            tolerance_s=rig.pair_tolerance_s,
            triggered=self._is_file or self._embedded or rig.trigger != "free",
        )
        # embedded counters number the triggers: both cameras' frames lie on one grid
        self._trigger_clock = TriggerClock(1.0 / self.rate_hz, window=480, lock_frames=60)
        self._caps: list[cv2.VideoCapture | None] = [None, None]
        self._queue: queue.Queue[StereoFrame] = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._done = threading.Event()
        self._threads: list[threading.Thread] = []
        self._counters = [0, 0]
        self._lock = threading.Lock()
        self._fps = 0.0
        self._last_t: float | None = None
        self._problems: list[str | None] = [None, None]
        self.error: str | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Open both sources (``CameraError`` naming the source and what to check) and start
        reading; live sources must deliver a first frame of the configured size."""
        if self._threads:
            return
        opened: list[cv2.VideoCapture] = []
        try:
            for cam, source in enumerate(self.sources):
                opened.append(self._open(cam, source))
                if not self._is_file:
                    self._check_first_frame(cam, opened[-1])
        except CameraError:
            for cap in opened:
                cap.release()
            raise
        self._caps = list(opened)
        self._stop.clear()
        self._done.clear()
        if self._is_file:
            self._threads = [threading.Thread(target=self._run_files, name="opencv-cameras")]
        else:
            self._threads = [
                threading.Thread(target=self._run_live, args=(cam,), name=f"opencv-camera-{cam}")
                for cam in (0, 1)
            ]
        for th in self._threads:
            th.daemon = True
            th.start()

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=5.0)
        self._threads = []
        for cap in self._caps:
            if cap is not None:
                cap.release()
        self._caps = [None, None]

    @property
    def finished(self) -> bool:
        return self._done.is_set() and self._queue.empty()

    def read(self, timeout_s: float) -> StereoFrame | None:
        if not self._is_file:
            try:
                return self._queue.get(timeout=max(timeout_s, 0.0))
            except queue.Empty:
                return None
        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:  # a file pair also returns once the files have ended
            try:
                return self._queue.get(timeout=0.01)
            except queue.Empty:
                if self._done.is_set() or time.monotonic() >= deadline:
                    try:
                        return self._queue.get_nowait()
                    except queue.Empty:
                        return None

    @property
    def stats(self) -> CameraPairStats:
        with self._lock:
            base = self._pairer.stats(self._fps)
        problems = [p for p in self._problems if p]
        return CameraPairStats(
            base.frames, base.desyncs, base.dropped, base.fps, "; ".join(problems) or None
        )

    # -- opening ------------------------------------------------------------------------------
    def _label(self, cam: int) -> str:
        return f"camera {NAMES[cam]} (camera_rig.devices[{cam}] = {self.sources[cam]!r})"

    def _open(self, cam: int, source: str) -> cv2.VideoCapture:
        rig = self.rig
        try:
            # a stream that stalls for less than read_timeout_s goes on where it was: a
            # reconnect would add its back-off and the first frame's wait to the stall
            cap = _open_capture(source, rig.open_timeout_s, rig.read_timeout_s)
        except CameraError as exc:
            raise CameraError(self._label(cam), str(exc)) from None
        if source_kind(source) == "device":
            _configure_device(cap, rig, NAMES[cam])
        return cap

    def _check_first_frame(self, cam: int, cap: cv2.VideoCapture) -> None:
        ok, image = cap.read()
        if not ok or image is None:
            raise CameraError(self._label(cam), "opened, but no frame came")
        h, w = image.shape[:2]
        if (w, h) != (self.rig.width, self.rig.height):
            raise CameraError(
                self._label(cam),
                f"delivers {w}×{h} images, camera_rig.width/height say "
                f"{self.rig.width}×{self.rig.height}",
            )

    # -- reading ------------------------------------------------------------------------------
    def _run_live(self, cam: int) -> None:
        latency = self.rig.latency_s
        failures = 0
        while not self._stop.is_set():
            cap = self._caps[cam]
            if cap is None:
                wait = _REOPEN_S[min(failures, len(_REOPEN_S) - 1)]
                if self._stop.wait(wait):
                    return
                try:
                    cap = self._open(cam, self.sources[cam])
                    self._check_first_frame(cam, cap)
                except CameraError as exc:
                    failures += 1
                    self._problems[cam] = f"{NAMES[cam]}: {exc}; retrying"
                    continue
                self._caps[cam] = cap
                log.info("%s is back", self._label(cam))
            if not cap.grab():
                self._lost(cam, "no frame")
                failures = 0
                continue
            t = self._clock() - latency
            ok, image = cap.retrieve()
            if not ok or image is None:
                self._lost(cam, "frame could not be decoded")
                continue
            try:
                mono = to_mono8(image)
            except CameraError as exc:
                self._lost(cam, str(exc))
                continue
            if mono.shape != (self.rig.height, self.rig.width):
                self._lost(cam, f"image size changed to {mono.shape[1]}×{mono.shape[0]}")
                continue
            self._problems[cam] = None
            if self._embedded:
                counter = read_counter(mono)
                if counter is None:
                    with self._lock:
                        self._pairer.dropped += 1  # no readable counter: cannot be paired
                    continue
                with self._lock:
                    grid = self._trigger_clock
                    t = grid.trigger_time(counter, t + latency) - latency
                    if not grid.locked:
                        continue  # the grid's offset is not known yet: no usable stamp
                mono = blank_counter(mono if mono.flags.writeable else mono.copy())
            else:
                self._counters[cam] += 1
                counter = self._counters[cam]
            frame = CameraImage(cam, counter, t, mono)
            with self._lock:
                done = self._pairer.push(frame)
            for pair in done:
                self._deliver(pair, 0.0)

    def _lost(self, cam: int, why: str) -> None:
        self._problems[cam] = f"{NAMES[cam]}: {why} from {self.sources[cam]}, reconnecting"
        log.warning("%s: %s; reopening", self._label(cam), why)
        cap = self._caps[cam]
        self._caps[cam] = None
        if cap is not None:
            cap.release()

    def _run_files(self) -> None:
        t_start = time.monotonic()
        caps = [c for c in self._caps if c is not None]
        try:
            while not self._stop.is_set():
                if not all(cap.grab() for cap in caps):
                    return  # the end of a file
                for cam, cap in enumerate(caps):
                    ok, image = cap.retrieve()
                    if not ok:
                        return
                    t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                    self._counters[cam] += 1
                    frame = CameraImage(cam, self._counters[cam], t, to_mono8(image))
                    with self._lock:
                        done = self._pairer.push(frame)
                    for pair in done:
                        self._deliver(pair, t_start)
        except CameraError as exc:
            self.error = str(exc)
        finally:
            self._done.set()

    def _deliver(self, frame: StereoFrame, t_start: float) -> None:
        if self._last_t is not None and frame.t_trigger > self._last_t:
            dt = frame.t_trigger - self._last_t
            self._fps = 1.0 / dt if self._fps == 0.0 else 0.9 * self._fps + 0.1 / dt
        self._last_t = frame.t_trigger
        if self._is_file and self.realtime:
            wait = t_start + frame.t_trigger - time.monotonic()
            if wait > 0.0:
                self._stop.wait(wait)
        while not self._stop.is_set():  # a file replay waits for the reader, never drops
            try:
                self._queue.put(frame, timeout=0.05)
                return
            except queue.Full:
                if not self._is_file:
                    # live: the newest frame matters; drop the oldest
                    try:
                        self._queue.get_nowait()
                        with self._lock:
                            self._pairer.dropped += 1
                    except queue.Empty:
                        pass
