"""GenICam cameras through Aravis: the ``camera_rig.genicam_backend = "aravis"`` backend.

Aravis speaks GigE Vision and USB3 Vision itself, so no vendor software is needed: Debian's
``gir1.2-aravis-0.8`` and PyGObject (``pip install 'juggler[aravis]'``) are enough. Its
``ArvCamera`` calls already know the vendors' feature names (``ExposureTime`` or
``ExposureTimeAbs``, ``AcquisitionFrameRate`` or ``…Abs``, ``FrameStart`` or
``FrameBurstStart``), so the configuration goes through them.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from core.settings import CameraRigSettings

from ._frame import CameraError
from ._genicam_api import Grab

log = logging.getLogger(__name__)

_N_BUFFERS = 8
# Aravis keeps one device list for the whole process: discovery and opening take turns
_SYSTEM_LOCK = threading.Lock()


def _import_aravis():
    try:
        import gi
    except ModuleNotFoundError:
        raise CameraError(
            "camera_rig.genicam_backend = 'aravis'",
            "needs PyGObject: pip install 'juggler[aravis]' (it builds against the Debian "
            "packages libgirepository1.0-dev libcairo2-dev pkg-config), and Aravis itself: "
            "apt install gir1.2-aravis-0.8",
        ) from None
    try:
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis, GLib
    except (ValueError, ImportError):
        raise CameraError(
            "camera_rig.genicam_backend = 'aravis'",
            "Aravis 0.8 is not installed (apt install gir1.2-aravis-0.8; aravis-tools brings "
            "arv-viewer-0.8 to check the cameras)",
        ) from None
    return Aravis, GLib


class AravisBackend:
    name = "Aravis"

    def __init__(self) -> None:
        self._arv, self._glib = _import_aravis()
        self._ids: dict[str, str] = {}  # serial → Aravis device id, from the last discovery

    def discover(self) -> list[str]:
        arv = self._arv
        with _SYSTEM_LOCK:
            arv.update_device_list()
            ids = {
                str(arv.get_device_serial_nbr(i)): arv.get_device_id(i)
                for i in range(arv.get_n_devices())
            }
            self._ids = ids
        return list(ids)

    def open(self, serial: str, rig: CameraRigSettings) -> _AravisCamera:
        with _SYSTEM_LOCK:
            device_id = self._ids.get(serial)
            if device_id is None:
                raise CameraError("Aravis", "not found by the last discovery")
            try:
                camera = self._arv.Camera.new(device_id)
            except self._glib.Error as exc:
                raise CameraError("Aravis", f"cannot open {device_id} ({exc.message})") from None
        opened = _AravisCamera(self._arv, self._glib, camera)
        try:
            opened.configure(rig)
        except CameraError:
            opened.close()
            raise
        return opened

    def close(self) -> None:
        """Nothing to release: each camera is released with its ``close``."""


class _AravisCamera:
    def __init__(self, arv, glib, camera) -> None:
        self._arv = arv
        self._glib = glib
        self._camera = camera
        self._stream = None

    def _call(self, what: str, fn, *args):
        try:
            return fn(*args)
        except self._glib.Error as exc:
            raise CameraError(what, exc.message) from None

    def configure(self, rig: CameraRigSettings) -> None:
        c, arv = self._camera, self._arv
        formats = self._call("pixel formats", c.dup_available_pixel_formats_as_strings)
        if "Mono8" not in formats:
            raise CameraError(
                "PixelFormat", f"the camera has no Mono8 (it offers {', '.join(formats)})"
            )
        self._call("PixelFormat = Mono8", c.set_pixel_format_from_string, "Mono8")
        self._check_size(rig)
        if self._call("ExposureAuto", c.is_exposure_auto_available):
            self._call("ExposureAuto = Off", c.set_exposure_time_auto, arv.Auto.OFF)
        lo, hi = self._call("exposure bounds", c.get_exposure_time_bounds)
        exposure_us = rig.exposure_s * 1e6
        if not lo <= exposure_us <= hi:
            raise CameraError(
                f"camera_rig.exposure_s = {rig.exposure_s:g}",
                f"the camera takes {lo * 1e-3:g}–{hi * 1e-3:g} ms",
            )
        self._call("camera_rig.exposure_s", c.set_exposure_time, exposure_us)
        self._call("AcquisitionMode", c.set_acquisition_mode, arv.AcquisitionMode.CONTINUOUS)
        if rig.trigger == "free":
            self._call("camera_rig.rate_hz", c.set_frame_rate, rig.rate_hz)  # triggers off too
            rate = self._call("AcquisitionFrameRate", c.get_frame_rate)
            if abs(rate - rig.rate_hz) > 0.01 * rig.rate_hz:
                raise CameraError(
                    f"camera_rig.rate_hz = {rig.rate_hz:g}",
                    f"the camera runs at {rate:g} fps at this size and exposure",
                )
        else:
            hardware = rig.trigger == "hardware"
            source = rig.trigger_line if hardware else "Software"
            sources = self._call("trigger sources", c.dup_available_trigger_sources)
            if source not in sources:
                setting = (
                    f"camera_rig.trigger_line = {source!r}"
                    if hardware
                    else "camera_rig.trigger = 'software'"
                )
                raise CameraError(
                    setting, f"the camera's trigger sources are {', '.join(sources) or 'none'}"
                )
            self._call(f"trigger on {source}", c.set_trigger, source)
        if c.is_gv_device() and rig.genicam_packet_size is not None:
            self._call(
                "camera_rig.genicam_packet_size", c.gv_set_packet_size, rig.genicam_packet_size
            )
        elif c.is_gv_device():
            try:  # the largest packet the path takes: fewer packets per frame
                c.gv_auto_packet_size()
            except self._glib.Error as exc:
                log.warning(
                    "Aravis: packet size negotiation failed (%s); keeping the default", exc.message
                )

    def _check_size(self, rig: CameraRigSettings) -> None:
        c = self._camera
        for axis, value, bounds, increment in (
            ("width", rig.width, c.get_width_bounds, c.get_width_increment),
            ("height", rig.height, c.get_height_bounds, c.get_height_increment),
        ):
            lo, hi = self._call(f"{axis} bounds", bounds)
            step = max(1, self._call(f"{axis} increment", increment))
            if not lo <= value <= hi or (value - lo) % step:
                raise CameraError(
                    f"camera_rig.{axis} = {value}",
                    f"the camera takes {lo}–{hi} px in steps of {step}",
                )
        x = y = 0
        if self._call("region offsets", c.is_region_offset_available):
            width, height = self._call("sensor size", c.get_sensor_size)
            x_step = max(1, self._call("OffsetX increment", c.get_x_offset_increment))
            y_step = max(1, self._call("OffsetY increment", c.get_y_offset_increment))
            x = (width - rig.width) // 2 // x_step * x_step  # centred on the lens axis
            y = (height - rig.height) // 2 // y_step * y_step
        self._call("camera_rig.width/height", c.set_region, x, y, rig.width, rig.height)

    def start(self) -> None:
        c, arv = self._camera, self._arv
        stream = self._call("creating the stream", c.create_stream, None, None)
        if isinstance(stream, arv.GvStream):  # a receive buffer for a whole frame of packets
            stream.set_property("socket-buffer", arv.GvStreamSocketBuffer.AUTO)
        payload = self._call("PayloadSize", c.get_payload)
        for _ in range(_N_BUFFERS):
            stream.push_buffer(arv.Buffer.new_allocate(payload))
        self._stream = stream
        self._call("AcquisitionStart", c.start_acquisition)

    def grab(self, timeout_s: float) -> Grab | None:
        arv, stream = self._arv, self._stream
        if stream is None:
            raise CameraError("acquisition", "not started")
        buffer = stream.timeout_pop_buffer(int(timeout_s * 1e6))
        if buffer is None:
            return None
        try:
            frame_id, t_device = buffer.get_frame_id(), buffer.get_timestamp() * 1e-9
            status = buffer.get_status()
            if status != arv.BufferStatus.SUCCESS:
                return Grab(frame_id, t_device, 0.0, None, str(status.value_nick))
            # stamped by Aravis' receiving thread when the frame's first packet came
            age = max(0.0, (time.time_ns() - buffer.get_system_timestamp()) * 1e-9)
            kind = buffer.get_payload_type()
            if kind not in (arv.BufferPayloadType.IMAGE, arv.BufferPayloadType.EXTENDED_CHUNK_DATA):
                return Grab(
                    frame_id, t_device, age, None, f"payload {kind.value_nick}, not an image"
                )
            if buffer.get_image_pixel_format() != arv.PIXEL_FORMAT_MONO_8:
                return Grab(frame_id, t_device, age, None, "not Mono8")
            width, height = buffer.get_image_width(), buffer.get_image_height()
            data = buffer.get_data()  # a copy: the buffer goes back to the stream below
            if len(data) < width * height:
                return Grab(frame_id, t_device, age, None, "shorter than its image size")
            image = np.frombuffer(data, np.uint8, count=width * height).reshape(height, width)
        finally:
            stream.push_buffer(buffer)
        return Grab(frame_id, t_device, age, image)

    def trigger(self) -> None:
        self._call("TriggerSoftware", self._camera.software_trigger)

    def alive(self) -> bool:
        try:
            self._camera.get_device().read_register(0)  # the bootstrap registers' first word
        except self._glib.Error:
            return False
        return True

    def close(self) -> None:
        """Stop acquiring and let go; Aravis' own threads end when the last reference goes."""
        if self._stream is not None:
            try:
                self._camera.stop_acquisition()
            except self._glib.Error as exc:
                log.info("Aravis: AcquisitionStop on a lost camera: %s", exc.message)
        self._stream = None
        self._camera = None
