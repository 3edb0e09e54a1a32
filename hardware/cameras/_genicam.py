"""A camera pair of GenICam cameras (GigE Vision, USB3 Vision): one engine, two backends.

``camera_rig.genicam_backend`` picks the library, each an optional extra imported only when
chosen: ``"aravis"`` (``_aravis``: Aravis through PyGObject, no vendor software) or
``"harvesters"`` (a vendor's GenTL producer ``camera_rig.genicam_cti_file`` through
``harvesters``, below). Both open the two cameras by serial (``camera_rig.devices``) and set
Mono8 at the configured size and exposure in the configured trigger mode: ``hardware``
(FrameStart on ``camera_rig.trigger_line``, rising edge), ``software`` (the ``genicam-trigger``
thread fires TriggerSoftware on both cameras at ``rate_hz``), ``free`` (TriggerMode Off,
AcquisitionFrameRate ``rate_hz``).

One ``genicam-<i>`` thread per camera blocks in the library until a buffer arrives, maps the
buffer's device timestamp to the host clock (``DeviceClock``), counts its frame id on
(``FrameCounter``) and pairs by time (``FramePairer``; triggered modes count a frame-id offset
change as a desync). A camera that stops answering is reported in ``stats.problem`` and
reopened until it is back; the ``genicam-release`` thread lets go of the lost one, which for a
vanished GigE camera takes seconds of protocol timeouts.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

from core.settings import CameraRigSettings

from ._frame import CameraError, CameraImage, CameraPairStats, StereoFrame
from ._genicam_api import GenICamBackend, GenICamCamera, Grab
from ._pairing import FramePairer

log = logging.getLogger(__name__)

NAMES = ("left", "right")
_REOPEN_S = (0.2, 0.5, 1.0, 2.0)  # back-off between attempts to reopen a lost camera
_GRAB_TIMEOUT_S = 0.25  # one wait for a buffer: bounds how long stop() waits for a thread
_SILENCE_S = 1.0  # this long without a frame and the camera is asked whether it is still there
_CLOCK_WINDOW_S = 4.0  # the running minimum's window: a 50 ppm drift lags 0.2 ms behind
_JOIN_S = 30.0  # a vanished GigE camera takes ~10 s of timeouts to release


class DeviceClock:
    """A camera's timestamps on the host clock: ``host = device + offset``, the offset being the
    least delayed arrival over the last ``window_s`` of device time (a running minimum, like
    ``TriggerClock``). Transport and a busy host only ever delay an arrival, and a camera clock
    drifting against the host's (tens of ppm) is followed within one window."""

    def __init__(self, window_s: float = _CLOCK_WINDOW_S) -> None:
        self.window_s = window_s
        self._window: deque[tuple[float, float]] = deque()  # (device s, offset s), offsets rising
        self._last_device: float | None = None

    def reset(self) -> None:
        self._window.clear()
        self._last_device = None

    @property
    def offset(self) -> float | None:
        """host − device (s), None before the first frame."""
        return self._window[0][1] if self._window else None

    def to_host(self, t_device: float, t_arrival: float) -> float:
        """The host time of device time ``t_device`` whose buffer arrived at ``t_arrival``."""
        w = self._window
        if self._last_device is not None and t_device <= self._last_device:
            w.clear()  # the camera's clock went back (restarted, reset) or stands still
        self._last_device = t_device
        offset = t_arrival - t_device
        while w and w[-1][1] >= offset:
            w.pop()
        w.append((t_device, offset))
        while w[0][0] < t_device - self.window_s:
            w.popleft()
        return t_device + w[0][1]


class FrameCounter:
    """A camera's frame ids as one count that only grows. GigE Vision's 16-bit block ids wrap
    from 65535 to 1 (0 is reserved); a reopened camera numbers its frames anew and goes on
    from the last count (its partner's frames meanwhile are counted as dropped, and the
    changed offset between the two counts as one desync: the pair re-locked)."""

    def __init__(self) -> None:
        self._count: int | None = None
        self._raw: int | None = None

    def resume(self) -> None:
        """The camera was reopened: its next id starts a new numbering."""
        self._raw = None

    def next(self, raw: int) -> int:
        """The count of the frame with id ``raw``."""
        if self._count is None:
            self._count = raw
        elif self._raw is None:
            self._count += 1
        else:
            step = raw - self._raw
            if step <= 0:
                wrapped = self._raw <= 0xFFFF and self._raw - raw > 0x7FFF
                step = (raw - self._raw) % 0xFFFF if wrapped else 1  # else: the count restarted
            self._count += step
        self._raw = raw
        return self._count


def open_backend(rig: CameraRigSettings) -> GenICamBackend:
    """The library ``camera_rig.genicam_backend`` names; ``CameraError`` says what to install."""
    if rig.genicam_backend == "aravis":
        from ._aravis import AravisBackend

        return AravisBackend()
    return HarvestersBackend(rig.genicam_cti_file)


class GenICamCameraPair:
    """The two GenICam cameras ``rig.devices`` (serials); see the module docstring.

    ``backend``: the library to use (default: the one ``rig.genicam_backend`` names)."""

    def __init__(
        self,
        rig: CameraRigSettings,
        clock: Callable[[], float] = time.monotonic,
        backend: GenICamBackend | None = None,
        queue_size: int = 8,
    ) -> None:
        self.rig = rig
        self.serials = tuple(str(s) for s in rig.devices)
        if self.serials[0] == self.serials[1]:
            raise CameraError(
                "camera_rig.devices",
                f"both cameras have serial {self.serials[0]!r}; name two cameras",
            )
        self._backend = backend if backend is not None else open_backend(rig)
        self._clock = clock
        self._pairer = FramePairer(
            1.0 / rig.rate_hz, tolerance_s=rig.pair_tolerance_s, triggered=rig.trigger != "free"
        )
        self._device_clocks = (DeviceClock(), DeviceClock())
        self._counters = (FrameCounter(), FrameCounter())
        self._cams: list[GenICamCamera | None] = [None, None]
        # held while the trigger thread uses a camera, so a lost one is never closed under it
        self._cam_locks = (threading.Lock(), threading.Lock())
        self._trigger_failed: list[str | None] = [None, None]
        self._triggered_at = [0.0, 0.0]
        self._problems: list[str | None] = [None, None]
        self._queue: queue.Queue[StereoFrame] = queue.Queue(maxsize=queue_size)
        self._released: queue.Queue[GenICamCamera | None] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()  # the pairer and the fps estimate
        self._fps = 0.0
        self._last_t: float | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Open both cameras (``CameraError`` naming ``camera_rig.devices[i]`` and what was
        found instead) and start acquiring. Frames need not have come yet: a hardware-triggered
        pair waits for its trigger, and ``stats.problem`` says when none comes."""
        if self._threads:
            return
        found = self._backend.discover()
        for cam, serial in enumerate(self.serials):
            if serial not in found:
                raise CameraError(self._label(cam), self._not_found(found))
        opened: list[GenICamCamera] = []
        try:
            for cam in (0, 1):
                opened.append(self._open(cam))
            for cam, dev in enumerate(opened):
                self._start(cam, dev)
        except CameraError:
            for dev in opened:
                dev.close()
            self._backend.close()
            raise
        self._cams = list(opened)
        self._problems = [None, None]
        self._trigger_failed = [None, None]
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._run_camera, args=(cam,), name=f"genicam-{cam}")
            for cam in (0, 1)
        ]
        if self.rig.trigger == "software":
            self._threads.append(threading.Thread(target=self._run_trigger, name="genicam-trigger"))
        self._threads.append(threading.Thread(target=self._run_release, name="genicam-release"))
        for th in self._threads:
            th.daemon = True
            th.start()

    def stop(self) -> None:
        """Stop acquiring and release both cameras; returns once every thread has ended."""
        self._stop.set()
        workers = [th for th in self._threads if th.name != "genicam-release"]
        for th in workers:
            th.join(timeout=_JOIN_S)
        for cam in (0, 1):
            with self._cam_locks[cam]:
                dev, self._cams[cam] = self._cams[cam], None
            if dev is not None:
                self._released.put(dev)
        self._released.put(None)
        for th in self._threads:
            th.join(timeout=_JOIN_S)
            if th.is_alive():
                log.error("GenICam: thread %s did not end within %.0f s", th.name, _JOIN_S)
        self._threads = []
        self._backend.close()

    def read(self, timeout_s: float) -> StereoFrame | None:
        try:
            return self._queue.get(timeout=max(timeout_s, 0.0))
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

    @property
    def clock_offsets(self) -> tuple[float | None, float | None]:
        """Each camera's host − device clock offset (s; None before its first frame)."""
        return self._device_clocks[0].offset, self._device_clocks[1].offset

    # -- opening -----------------------------------------------------------------------------
    def _label(self, cam: int) -> str:
        return f"camera {NAMES[cam]} (camera_rig.devices[{cam}] = {self.serials[cam]!r})"

    def _not_found(self, found: list[str]) -> str:
        return (
            f"no {self._backend.name} camera has this serial (found: "
            f"{', '.join(found) if found else 'none'}); check the serial, the cable and, for "
            "GigE Vision, that the camera and this PC are in one subnet"
        )

    def _open(self, cam: int) -> GenICamCamera:
        try:
            return self._backend.open(self.serials[cam], self.rig)
        except CameraError as exc:
            raise CameraError(self._label(cam), str(exc)) from None

    def _start(self, cam: int, dev: GenICamCamera) -> None:
        try:
            dev.start()
        except CameraError as exc:
            raise CameraError(self._label(cam), str(exc)) from None

    def _reopen(self, cam: int) -> GenICamCamera | None:
        try:
            found = self._backend.discover()
            if self.serials[cam] not in found:
                raise CameraError(self._label(cam), self._not_found(found))
            dev = self._open(cam)
            try:
                self._start(cam, dev)
            except CameraError:
                dev.close()
                raise
        except CameraError as exc:
            self._problems[cam] = f"{exc}; retrying"
            return None
        self._device_clocks[cam].reset()
        self._counters[cam].resume()
        self._trigger_failed[cam] = None
        with self._cam_locks[cam]:
            self._cams[cam] = dev
        self._problems[cam] = f"{self._label(cam)}: reopened, waiting for its first frame"
        log.info("%s is back", self._label(cam))
        return dev

    def _lose(self, cam: int, why: str) -> None:
        with self._cam_locks[cam]:
            dev, self._cams[cam] = self._cams[cam], None
        self._problems[cam] = f"{self._label(cam)}: {why}; reconnecting"
        log.warning("%s: %s; reopening", self._label(cam), why)
        if dev is not None:
            self._released.put(dev)

    # -- threads -----------------------------------------------------------------------------
    def _run_camera(self, cam: int) -> None:
        while not self._stop.is_set():
            try:
                self._acquire(cam)
            except Exception as exc:  # a library's surprise must not end the camera's thread
                log.exception("%s: unexpected error", self._label(cam))
                self._lose(cam, f"unexpected {type(exc).__name__}: {exc}")

    def _acquire(self, cam: int) -> None:
        failures = 0
        last_frame = next_probe = time.monotonic()
        unusable: str | None = None
        while not self._stop.is_set():
            dev = self._cams[cam]
            if dev is None:
                if self._stop.wait(_REOPEN_S[min(failures, len(_REOPEN_S) - 1)]):
                    return
                if self._reopen(cam) is None:
                    failures += 1
                else:
                    failures, unusable = 0, None
                    last_frame = next_probe = time.monotonic()
                continue
            failed = self._trigger_failed[cam]
            if failed is not None:
                self._lose(cam, failed)
                continue
            try:
                grab = dev.grab(_GRAB_TIMEOUT_S)
            except CameraError as exc:
                self._lose(cam, str(exc))
                continue
            now = time.monotonic()
            if grab is not None and grab.image is not None:
                shape = grab.image.shape
                if shape == (self.rig.height, self.rig.width):
                    last_frame = next_probe = now
                    unusable = None
                    self._problems[cam] = None
                    self._push(cam, grab)
                    continue
                unusable = (
                    f"{shape[1]}×{shape[0]} images, camera_rig.width/height say "
                    f"{self.rig.width}×{self.rig.height}"
                )
            elif grab is not None:
                unusable = grab.status
            if now - last_frame >= _SILENCE_S and now >= next_probe:
                next_probe = now + _SILENCE_S
                self._check_silent(cam, dev, now - last_frame, unusable)

    def _check_silent(
        self, cam: int, dev: GenICamCamera, silent_s: float, unusable: str | None
    ) -> None:
        software = self.rig.trigger == "software"
        # every software trigger is a register write, which fails on a camera that is gone;
        # else ask it (behind a vanished GigE camera's timeouts this takes seconds)
        if not software and not dev.alive():
            self._lose(cam, f"stopped answering ({silent_s:.0f} s without a frame)")
            return
        if unusable is not None:
            why = f"its frames are unusable ({unusable})"
        elif self.rig.trigger == "hardware":
            why = (
                f"no frame for {silent_s:.0f} s: is the trigger signal on "
                f"{self.rig.trigger_line} (camera_rig.trigger_line) running?"
            )
        elif software:
            if time.monotonic() - self._triggered_at[cam] > _SILENCE_S:
                return  # it was not triggered: the trigger thread waits on the other camera
            why = f"no frame for {silent_s:.0f} s although triggered"
        else:
            why = f"no frame for {silent_s:.0f} s"
        self._problems[cam] = f"{self._label(cam)}: {why}"

    def _push(self, cam: int, grab: Grab) -> None:
        assert grab.image is not None
        arrival = self._clock() - grab.age_s
        t = self._device_clocks[cam].to_host(grab.t_device_s, arrival) - self.rig.latency_s
        counter = self._counters[cam].next(grab.frame_id)
        with self._lock:
            pairs = self._pairer.push(CameraImage(cam, counter, t, grab.image))
            for pair in pairs:
                if self._last_t is not None and pair.t_trigger > self._last_t:
                    dt = pair.t_trigger - self._last_t
                    self._fps = 1.0 / dt if self._fps == 0.0 else 0.9 * self._fps + 0.1 / dt
                self._last_t = pair.t_trigger
        for pair in pairs:
            while True:
                try:
                    self._queue.put_nowait(pair)
                    break
                except queue.Full:
                    try:  # the reader is behind: the newest frame matters, drop the oldest
                        self._queue.get_nowait()
                        with self._lock:
                            self._pairer.dropped += 1
                    except queue.Empty:
                        pass

    def _run_trigger(self) -> None:
        """TriggerSoftware on both cameras, one right after the other, on a fixed grid."""
        period = 1.0 / self.rig.rate_hz
        next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            for cam in (0, 1):
                with self._cam_locks[cam]:
                    dev = self._cams[cam]
                    if dev is None or self._trigger_failed[cam] is not None:
                        continue
                    try:
                        dev.trigger()
                    except Exception as exc:  # CameraError, or a library's surprise
                        self._trigger_failed[cam] = f"the software trigger failed ({exc})"
                    else:
                        self._triggered_at[cam] = time.monotonic()
            next_t += period
            late = time.monotonic() - next_t
            if late > period:  # a stalled camera cost triggers: skip them, never fire a burst
                next_t += period * math.ceil(late / period)

    def _run_release(self) -> None:
        while (dev := self._released.get()) is not None:
            try:
                dev.close()
            except Exception:  # what is lost: only the release of a camera already given up
                log.exception("GenICam: releasing a camera failed")


# -- the harvesters backend ------------------------------------------------------------------


def _harvesters_module():
    try:
        import harvesters.core
    except ModuleNotFoundError as exc:
        if exc.name is not None and exc.name.split(".")[0] in ("harvesters", "genicam"):
            raise CameraError(
                "camera_rig.genicam_backend = 'harvesters'",
                "needs the optional 'harvesters' package: pip install 'juggler[genicam]' (and a "
                "GenTL producer .cti from the camera vendor), or use genicam_backend = 'aravis'",
            ) from None
        raise
    return harvesters.core


class HarvestersBackend:
    """GenICam cameras through a vendor's GenTL producer (``.cti``) and ``harvesters``.

    harvesters' refresh of the device list invalidates every open camera, so the list is
    refreshed only while no camera is open; a camera reopened while the other one runs is
    looked up in the list as it was (producers keep a known camera's entry across a reconnect).
    """

    name = "GenTL"

    def __init__(self, cti_file: Path | None) -> None:
        if cti_file is None:
            raise CameraError(
                "camera_rig.genicam_backend = 'harvesters'",
                "needs camera_rig.genicam_cti_file, the camera vendor's GenTL producer (.cti), "
                "or use genicam_backend = 'aravis'",
            )
        if not Path(cti_file).is_file():
            raise CameraError(f"camera_rig.genicam_cti_file = '{cti_file}'", "no such file")
        module = _harvesters_module()
        self._harvester_cls = module.Harvester
        self._cti = str(cti_file)
        self._harvester = None
        self._n_open = 0
        self._lock = threading.Lock()

    def discover(self) -> list[str]:
        with self._lock:
            # the producer's own exception types (genicam.gentl, genicam.genapi) share no root
            try:
                if self._harvester is None:
                    self._harvester = self._harvester_cls()
                    self._harvester.add_file(self._cti)
                if self._n_open == 0:
                    self._harvester.update()
                return [str(i.serial_number) for i in self._harvester.device_info_list]
            except Exception as exc:
                raise CameraError(f"GenTL producer {self._cti}", str(exc)) from None

    def open(self, serial: str, rig: CameraRigSettings) -> GenICamCamera:
        with self._lock:
            if self._harvester is None:
                raise CameraError("GenTL producer", "no discovery yet")
            try:
                acquirer = self._harvester.create({"serial_number": serial})
            except Exception as exc:
                raise CameraError("GenTL producer", f"cannot open it ({exc})") from None
            self._n_open += 1
        camera = _HarvestersCamera(acquirer, self._closed)
        try:
            camera.configure(rig)
        except CameraError:
            camera.close()
            raise
        return camera

    def _closed(self) -> None:
        with self._lock:
            self._n_open -= 1

    def close(self) -> None:
        with self._lock:
            if self._harvester is not None and self._n_open == 0:
                try:
                    self._harvester.reset()
                except Exception as exc:
                    log.warning("GenTL producer %s: reset failed: %s", self._cti, exc)
                self._harvester = None


class _HarvestersCamera:
    def __init__(self, acquirer, on_close: Callable[[], None]) -> None:
        self._ia = acquirer
        self._nodes = acquirer.remote_device.node_map
        self._on_close = on_close
        # harvesters waits in the producer in slices of this many ms (its default, 1 ms, spins)
        acquirer.timeout_period_on_client_fetch_call = _GRAB_TIMEOUT_S
        acquirer.timeout_period_on_update_event_data_call = 50

    def _has(self, name: str) -> bool:
        try:
            return getattr(self._nodes, name) is not None
        except Exception:
            return False

    def _set(self, name: str, value, setting: str) -> None:
        try:
            getattr(self._nodes, name).value = value
        except Exception as exc:
            raise CameraError(setting, f"the camera refused {name} = {value!r} ({exc})") from None

    def configure(self, rig: CameraRigSettings) -> None:
        self._set("PixelFormat", "Mono8", "Mono8 (the pipeline's format)")
        for name in ("OffsetX", "OffsetY"):
            if self._has(name):
                self._set(name, 0, "camera_rig.width/height")
        self._set("Width", rig.width, "camera_rig.width")
        self._set("Height", rig.height, "camera_rig.height")
        if self._has("ExposureAuto"):
            self._set("ExposureAuto", "Off", "camera_rig.exposure_s")
        exposure = "ExposureTime" if self._has("ExposureTime") else "ExposureTimeAbs"
        self._set(exposure, rig.exposure_s * 1e6, "camera_rig.exposure_s")
        if rig.genicam_packet_size is not None and self._has("GevSCPSPacketSize"):
            self._set(
                "GevSCPSPacketSize", rig.genicam_packet_size, "camera_rig.genicam_packet_size"
            )
        if self._has("TriggerSelector"):
            self._set("TriggerSelector", "FrameStart", "camera_rig.trigger")
        if rig.trigger == "free":
            self._set("TriggerMode", "Off", "camera_rig.trigger")
            if self._has("AcquisitionFrameRateEnable"):
                self._set("AcquisitionFrameRateEnable", True, "camera_rig.rate_hz")
            rate = (
                "AcquisitionFrameRate"
                if self._has("AcquisitionFrameRate")
                else "AcquisitionFrameRateAbs"
            )
            self._set(rate, float(rig.rate_hz), "camera_rig.rate_hz")
        else:
            if self._has("AcquisitionFrameRateEnable"):
                self._set("AcquisitionFrameRateEnable", False, "camera_rig.trigger")
            self._set("TriggerMode", "On", "camera_rig.trigger")
            source = rig.trigger_line if rig.trigger == "hardware" else "Software"
            setting = (
                "camera_rig.trigger_line" if rig.trigger == "hardware" else "camera_rig.trigger"
            )
            self._set("TriggerSource", source, setting)
            if self._has("TriggerActivation"):
                self._set("TriggerActivation", "RisingEdge", "camera_rig.trigger")

    def start(self) -> None:
        try:
            self._ia.start()
        except Exception as exc:
            raise CameraError("acquisition", f"cannot start ({exc})") from None

    def grab(self, timeout_s: float) -> Grab | None:
        try:
            buffer = self._ia.try_fetch(timeout=timeout_s)
            if buffer is None:
                return None
            with buffer:
                frame_id, t_device = int(buffer.frame_id), buffer.timestamp_ns * 1e-9
                components = buffer.payload.components
                if not components:
                    return Grab(frame_id, t_device, 0.0, None, "a buffer without an image")
                comp = components[0]
                if comp.data_format != "Mono8":
                    return Grab(frame_id, t_device, 0.0, None, f"pixel format {comp.data_format}")
                image = np.array(comp.data, dtype=np.uint8).reshape(comp.height, comp.width)
        except Exception as exc:
            raise CameraError("acquisition", f"fetching a buffer failed ({exc})") from None
        return Grab(frame_id, t_device, 0.0, image)

    def trigger(self) -> None:
        try:
            self._nodes.TriggerSoftware.execute()
        except Exception as exc:
            raise CameraError("TriggerSoftware", str(exc)) from None

    def alive(self) -> bool:
        try:
            self._ia.remote_device.port.read(0, 4)  # the bootstrap registers' first word
        except Exception:
            return False
        return True

    def close(self) -> None:
        try:
            self._ia.stop()
            self._ia.destroy()
        except Exception as exc:
            log.warning("GenTL: releasing a camera: %s", exc)
        finally:
            self._on_close()
