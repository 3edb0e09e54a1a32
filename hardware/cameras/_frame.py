"""The camera-pair interface: what every pair (simulated, OpenCV, GenICam) delivers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from core.errors import LocatedError

ImageU8 = npt.NDArray[np.uint8]


class CameraError(LocatedError, RuntimeError):
    """A camera pair that cannot be opened or used: ``where: problem``, ``where`` the camera,
    source or setting (a pair wraps its backend's errors, located in the camera, in its own:
    ``camera left (camera_rig.devices[0] = 'S'): PixelFormat: ...``)."""


@dataclass(frozen=True)
class CameraImage:
    """One camera's frame before pairing: camera index (0 left, 1 right), the camera's own
    frame counter, trigger time (s, the run's monotonic clock, middle of the exposure)."""

    camera: int
    counter: int
    t_trigger: float
    image: ImageU8


@dataclass(frozen=True)
class StereoFrame:
    """Two mono8 images of one trigger.

    ``t_trigger`` s (middle of the exposure, the run's clock); ``counter`` the pair's
    sequence number from its source; ``counters`` each camera's own frame counter.
    The images are read-only (H, W) uint8 arrays.
    """

    t_trigger: float
    counter: int
    images: tuple[ImageU8, ImageU8]
    counters: tuple[int, int]

    def __post_init__(self) -> None:
        for img in self.images:
            img.setflags(write=False)

    @property
    def left(self) -> ImageU8:
        return self.images[0]

    @property
    def right(self) -> ImageU8:
        return self.images[1]


@dataclass(frozen=True)
class CameraPairStats:
    """Counters of a pair since start: pairs delivered, desyncs (a camera's counter fell
    out of step), frames dropped (no partner, or the reader was too slow), measured fps;
    ``problem`` says what is wrong with a camera right now (None when both deliver)."""

    frames: int = 0
    desyncs: int = 0
    dropped: int = 0
    fps: float = 0.0
    problem: str | None = None


@runtime_checkable
class CameraPair(Protocol):
    """A source of synchronised stereo frames."""

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def read(self, timeout_s: float) -> StereoFrame | None:
        """Next paired frame, or None when none arrived within ``timeout_s``."""
        ...

    @property
    def stats(self) -> CameraPairStats: ...


def to_mono8(image: npt.NDArray) -> ImageU8:
    """(H, W) or (H, W, 3|4) image → (H, W) uint8; raises CameraError on anything else."""
    import cv2

    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise CameraError("camera image", f"expected 8-bit pixels, got {arr.dtype}")
    if arr.ndim == 2:
        return arr
    if arr.ndim == 3 and arr.shape[2] == 1:
        return arr[:, :, 0]
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if arr.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(arr, code)
    raise CameraError("camera image", f"expected (H, W) or (H, W, 3), got shape {arr.shape}")
