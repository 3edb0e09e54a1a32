"""Messages, images and times into what an MCAP file holds: JSON bytes and log times (ns).

Runs on the recorder's writer thread; nothing here touches a file.
"""

from __future__ import annotations

import base64
import json
import math
from typing import Any

import numpy as np
import orjson

MAX_TIME_S = 9.0e9  # MCAP log times are uint64 ns (2^64 ns ≈ 1.8e10 s)


def _plain(obj: Any) -> Any:
    """numpy → plain Python, non-finite floats → None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return _plain(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if obj is None or isinstance(obj, str | int | float | bool):
        return obj
    raise TypeError(f"cannot encode a {type(obj).__name__} as JSON")


def encode_json(payload: dict) -> bytes:
    """A payload dict → compact UTF-8 JSON; numpy arrays become lists, NaN/inf become null.

    orjson first: the standard library's float formatting costs ~2 µs a number here, so a
    Foxglove scene with its trail (10 KB) took 1.2 ms of the GIL, orjson 0.07 ms."""
    try:
        return orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
    except TypeError:  # a type orjson does not take (a non-contiguous array, a tuple key)
        text = json.dumps(_plain(payload), separators=(",", ":"), allow_nan=False)
    return text.encode("utf-8")


def meta_text(value: Any) -> str:
    """A metadata value as text: strings as they are, anything else as JSON (or str())."""
    if isinstance(value, str):
        return value
    try:
        return json.dumps(_plain(value), separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError, RecursionError):
        return str(value)


def to_log_time(t: float) -> int:
    """Run time in s → MCAP log time in ns; ValueError if not a finite, non-negative number."""
    if isinstance(t, bool) or not isinstance(t, int | float | np.floating | np.integer):
        raise ValueError(f"time must be a number, got {type(t).__name__}")
    t = float(t)
    if not math.isfinite(t) or not 0.0 <= t < MAX_TIME_S:
        raise ValueError(f"time must be finite, >= 0 s and < {MAX_TIME_S:.0e} s, got {t}")
    return round(t * 1e9)


def usable_time(t: Any) -> bool:
    """A run time ``to_log_time`` accepts (so it can anchor the run's clock)."""
    try:
        to_log_time(t)
    except ValueError:
        return False
    return True


def stamp(log_ns: int) -> dict[str, int]:
    """A log time as Foxglove's ``time`` (sec, nsec)."""
    sec, nsec = divmod(log_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


class RunClock:
    """One run's log times: ns since the Unix epoch = run time + ``offset_ns``. The offset is
    fixed once, by ``begin_run(t_run=...)`` or else by the run's first message (taken as
    recorded at the moment it is queued), so Foxglove shows the wall-clock date and time."""

    __slots__ = ("offset_ns",)

    def __init__(self, offset_ns: int | None) -> None:
        self.offset_ns = offset_ns

    def log_time(self, t: Any) -> int:
        """Run time ``t`` (s) → MCAP log time (ns, Unix epoch); ValueError if unusable."""
        if self.offset_ns is None:
            raise ValueError("no wall-clock anchor: no usable run time was recorded yet")
        log_ns = to_log_time(t) + self.offset_ns
        if not 0 <= log_ns < 2**64:
            raise ValueError(f"time {t} s is outside the run's wall-clock range")
        return log_ns


def encode_image(image: np.ndarray, fmt: str = "png") -> bytes:
    """mono8 (H, W) uint8 image → PNG or JPEG bytes (OpenCV releases the GIL meanwhile)."""
    import cv2  # only needed when images are recorded

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"image must be mono8 (H, W) uint8, got {img.dtype} {img.shape}")
    ok, buf = cv2.imencode("." + fmt, img)
    if not ok:
        raise ValueError(f"image could not be encoded as {fmt}")
    return buf.tobytes()


def image_message(log_ns: int, frame_id: str, image: np.ndarray, fmt: str) -> bytes:
    """A ``foxglove.CompressedImage`` as JSON bytes. The base64 text needs no JSON escaping,
    so it is spliced in rather than scanned again by the JSON encoder."""
    head = encode_json({"timestamp": stamp(log_ns), "frame_id": frame_id, "format": fmt})
    data = base64.b64encode(encode_image(image, fmt))
    return head[:-1] + b',"data":"' + data + b'"}'
