"""What a GenICam library backend gives the camera pair (``_genicam``): cameras that grab
``Grab`` buffers. Apart from the pair, so a backend (``_aravis``) imports it without the pair."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from core.settings import CameraRigSettings

from ._frame import ImageU8


@dataclass(frozen=True)
class Grab:
    """One buffer of a camera: its frame id, device timestamp (s), how long ago it reached the
    host (s, 0 when the library does not say), and the (H, W) Mono8 image — or no image and
    ``status`` saying why it is unusable (incomplete, another pixel format)."""

    frame_id: int
    t_device_s: float
    age_s: float
    image: ImageU8 | None
    status: str | None = None


class GenICamCamera(Protocol):
    """One opened and configured camera. Its camera thread calls everything but ``trigger``,
    which the trigger thread calls; every method raises ``CameraError`` only."""

    def start(self) -> None: ...

    def grab(self, timeout_s: float) -> Grab | None:
        """The next buffer, or None when none came within ``timeout_s`` (blocking, no polling)."""
        ...

    def trigger(self) -> None: ...

    def alive(self) -> bool:
        """Whether the camera still answers (one register read)."""
        ...

    def close(self) -> None: ...


class GenICamBackend(Protocol):
    name: str

    def discover(self) -> list[str]:
        """Serial numbers of the cameras reachable now."""
        ...

    def open(self, serial: str, rig: CameraRigSettings) -> GenICamCamera:
        """The camera ``serial`` of the last ``discover``, configured, not acquiring."""
        ...

    def close(self) -> None: ...
