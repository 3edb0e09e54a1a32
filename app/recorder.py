"""The recorder: everything the loop sees and does, into crash-safe MCAP files.

One file per juggling run (arm → disarm), named by its UTC start time, with a ``/throw``
channel as the index of throws inside it. One file per run rather than per throw because the
RSI, controller and mode streams run continuously across throws (a catch, the bounces after it
and the recovery between throws are one story), and because opening a file at a throw's start
would happen at the loop's most time-critical moment.

Threads: ``record()`` and ``record_image()`` run on the caller's thread (the real-time loop)
and only append a tuple to a bounded deque; JSON encoding, image compression, the derived
Foxglove scene and all file I/O happen on the recorder's own writer thread. The file is
flushed (chunk closed, written, fsynced) at least every ``flush_interval_s``, so a ``kill -9``
loses at most that much; the file is written as ``<id>.mcap.part`` and renamed to
``<id>.mcap`` when finished — ``end_run()`` returns once it is, so a listing right after a
disarm shows the run — or deleted when the run held no throw; and
``RecordingStore.recover_incomplete()`` rescues any ``.part`` left by a crash.

Times: callers give the run's monotonic clock (s). Log times are the wall clock (ns since the
Unix epoch, as Foxglove expects), that clock plus one offset fixed at the run's start, and
each ``juggler.*`` message keeps the run's clock as ``t_mono``.
"""

from __future__ import annotations

import base64
import collections
import errno
import fcntl
import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from core import abc_to_matrix, matrix_to_quat_wxyz, wxyz_to_xyzw
from core.events import THROW_EVENTS, EventKind
from core.settings import RecordingSettings, Settings

from .recordings import (
    METADATA_INDEX,
    METADATA_RUN,
    METADATA_START,
    PART_SUFFIX,
    RECORDING_SUFFIX,
    ThrowIndex,
    new_recording_id,
)
from .state import Mode

if TYPE_CHECKING:
    from hardware.rsi import RsiCycle

logger = logging.getLogger(__name__)

PROFILE = "juggler"
LIBRARY = "juggler-recorder"

# ---------------------------------------------------------------------------------------
# Channels and their JSON schemas

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}


def _nullable(schema: dict) -> dict:
    return {"anyOf": [schema, {"type": "null"}]}


def _vec(n: int, description: str = "") -> dict:
    out: dict[str, Any] = {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}
    if description:
        out["description"] = description
    return out


_T_MONO = {
    "type": "number",
    "description": "the run's monotonic clock, s (the log time is the wall clock, Unix epoch)",
}


def _object(title: str, description: str, properties: dict[str, dict]) -> dict:
    """A juggler message schema: every property required, plus the writer's ``t_mono``."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": {"t_mono": _T_MONO, **properties},
        "required": ["t_mono", *properties],
    }


_DETECTION = _object(
    "juggler.Detection",
    "Ball blob found in one camera image (pixel centre, blob statistics, search window).",
    {
        "found": _BOOL,
        "u": _nullable(_NUM),
        "v": _nullable(_NUM),
        "area": _nullable(_NUM),
        "aspect": _nullable(_NUM),
        "roi": {
            "anyOf": [
                {"type": "array", "items": _INT, "minItems": 4, "maxItems": 4},
                {"type": "boolean"},
                {"type": "null"},
            ],
            "description": "search window x, y, w, h in pixels (or whether one was used)",
        },
    },
)

_MODE = {"enum": [m.value for m in Mode], "description": "the state machine's mode"}
_STROKE = {
    "type": "object",
    "description": "the planned stroke: impact, stroke up and down times (run clock, s), speed",
    "properties": {
        "t_impact": _NUM,
        "t_up": _NUM,
        "t_down": _NUM,
        "racket_speed": {"type": "number", "description": "racket speed at impact, m/s"},
    },
    "required": ["t_impact", "t_up", "t_down", "racket_speed"],
}

_SCHEMAS: dict[str, dict] = {
    "juggler.Detection": _DETECTION,
    "juggler.Measurement": _object(
        "juggler.Measurement",
        "Triangulated ball position, world frame.",
        {
            "throw_id": _INT,
            "p": _vec(3, "position, m"),
            "cov": _vec(9, "3x3 position covariance, row-major, m^2"),
            "residual_px": _NUM,
        },
    ),
    "juggler.ImpactPrediction": _object(
        "juggler.ImpactPrediction",
        "Predictor output after n measurements: impact with z = z_i, or why there is none.",
        {
            "throw_id": _INT,
            "predictor": _STR,
            "n": _INT,
            "ok": _BOOL,
            "reason": _nullable(_STR),
            "position": _nullable(_vec(3, "impact position, m")),
            "velocity": _nullable(_vec(3, "impact velocity, m/s")),
            "time": _nullable({"type": "number", "description": "impact time, s (run clock)"}),
            "cov": _nullable(_vec(49, "7x7 covariance of (x_i, v_i, t_i), row-major")),
        },
    ),
    "juggler.ControllerOutput": _object(
        "juggler.ControllerOutput",
        "Racket controller output.",
        {
            "mode": _MODE,
            "setpoint": _vec(5, "racket x, y, z (m), B, C (rad)"),
            "stroke": _nullable(_STROKE),
            "pid": _vec(2, "PID integral of the horizontal impact error x, y (m, once per stroke)"),
        },
    ),
    "juggler.RsiCycle": _object(
        "juggler.RsiCycle",
        "One RSI exchange: actual pose, correction sent, IPOC and reply latency.",
        {
            "ipoc": _INT,
            "rist": _vec(6, "actual TCP pose x, y, z (m), A, B, C (rad)"),
            "rkorr": _vec(6, "correction sent x, y, z (m), A, B, C (rad)"),
            "reply_us": _NUM,
            "late": _BOOL,
            "delay": _INT,
        },
    ),
    "juggler.ModeChange": _object(
        "juggler.ModeChange", "State machine transition.", {"mode": _MODE, "reason": _STR}
    ),
    "juggler.Fault": _object("juggler.Fault", "A fault raised.", {"fault": _STR, "detail": _STR}),
    "juggler.Params": _object(
        "juggler.Params", "Parameters in force from this time on.", {"params": {"type": "object"}}
    ),
    "juggler.ThrowEvent": _object(
        "juggler.ThrowEvent",
        "Index of throws: a throw starts, is caught, bounces or is lost.",
        {
            "throw_id": _INT,
            "event": {"enum": [k.value for k in THROW_EVENTS]},
            "bounces": _INT,
        },
    ),
    "juggler.Truth": _object(
        "juggler.Truth",
        "Simulator ground truth of the ball.",
        {"p": _vec(3, "m"), "v": _vec(3, "m/s"), "spin": _vec(3, "rad/s")},
    ),
}


def _foxglove_schema(name: str) -> dict:
    """Foxglove's official JSON schema of ``name`` (package data, see app/schemas/README.md)."""
    text = resources.files("app.schemas").joinpath(f"{name}.json").read_text(encoding="utf-8")
    return json.loads(text)


_SCHEMAS.update(
    (name, _foxglove_schema(name))
    for name in ("foxglove.FrameTransform", "foxglove.SceneUpdate", "foxglove.CompressedImage")
)

# topic → schema name, for the channels callers record
RECORDED_CHANNELS: dict[str, str] = {
    "/camera/left/detection": "juggler.Detection",
    "/camera/right/detection": "juggler.Detection",
    "/measurement": "juggler.Measurement",
    "/prediction": "juggler.ImpactPrediction",
    "/controller": "juggler.ControllerOutput",
    "/rsi": "juggler.RsiCycle",
    "/mode": "juggler.ModeChange",
    "/fault": "juggler.Fault",
    "/params": "juggler.Params",
    "/throw": "juggler.ThrowEvent",
    "/truth": "juggler.Truth",
}
# camera name → topic, for ``record_image`` (registered only with ``recordings.images``)
IMAGE_CHANNELS: dict[str, str] = {"left": "/camera/left/image", "right": "/camera/right/image"}
IMAGE_SCHEMA = "foxglove.CompressedImage"
_IMAGE_TOPICS = frozenset(IMAGE_CHANNELS.values())
# topic → schema name, for the channels the writer thread derives
DERIVED_CHANNELS: dict[str, str] = {
    "/scene": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransform",
}


def rsi_payload(cycle: RsiCycle) -> dict | None:
    """The ``/rsi`` message (``juggler.RsiCycle``) of one answered RSI cycle; None when the
    controller sends no ``RIst`` (the schema and the racket's ``/tf`` need it). ``delay`` is
    −1 when it sends no ``<Delay>``. Cheap on the caller's thread: the arrays go as they are
    (the writer thread encodes them; a cycle's arrays are never written to again)."""
    frame = cycle.frame
    if frame.actual is None:
        return None
    return {
        "ipoc": frame.ipoc,
        "rist": frame.actual,
        "rkorr": cycle.correction,
        "reply_us": cycle.reply_us,
        "late": cycle.late,
        "delay": -1 if frame.delay is None else frame.delay,
    }


# what a caller's payload must hold (the writer adds ``t_mono``)
_REQUIRED: dict[str, frozenset[str]] = {
    topic: frozenset(_SCHEMAS[name]["required"]) - {"t_mono"}
    for topic, name in RECORDED_CHANNELS.items()
}

# Control items share the deque with messages so they stay in order with them.
_BEGIN = "\x00begin"
_END = "\x00end"

_TRAIL_POINTS = 120
MAX_TIME_S = 9.0e9  # MCAP log times are uint64 ns (2^64 ns ≈ 1.8e10 s)
# The writer holds the GIL for at most _BATCH messages (~50-150 µs), then really sleeps:
# sleep(0) need not hand it over (the writer may retake it at once); a short sleep does.
_BATCH = 4
_YIELD_S = 2e-4
# Paced by the loop (``idle()`` after each frame): the writer runs in the gap before the next
# frame, for at most _IDLE_BUDGET_S of work, and never yields meanwhile (nothing is waiting).
# Without a call to idle() for _PACED_S it falls back to polling every ``_poll_s``.
_IDLE_BUDGET_S = 4e-3
_PACED_S = 0.1


@dataclass(frozen=True)
class RecorderStats:
    """A snapshot of the recorder for the dashboard (``file`` is the current recording id)."""

    recording: bool = False
    queued: int = 0
    written: int = 0
    dropped: int = 0
    rejected: int = 0
    invalid: int = 0
    discarded: int = 0  # runs not kept: no throw
    bytes: int = 0
    file: str | None = None
    fault: str | None = None
    last_invalid: str | None = None


# ---------------------------------------------------------------------------------------
# Encoding helpers (writer thread)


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


def _meta_text(value: Any) -> str:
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


def _stamp(log_ns: int) -> dict[str, int]:
    sec, nsec = divmod(log_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _xyz(p: Any) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _pose(p: Any, q_xyzw: Any = (0.0, 0.0, 0.0, 1.0)) -> dict:
    x, y, z, w = (float(v) for v in q_xyzw)
    return {"position": _xyz(p), "orientation": {"x": x, "y": y, "z": z, "w": w}}


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _entity(entity_id: str, log_ns: int, frame_id: str = "world", **primitives: list) -> dict:
    out: dict[str, Any] = {
        "timestamp": _stamp(log_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": frame_id != "world",
        "metadata": [],
    }
    for kind in (
        "arrows",
        "cubes",
        "spheres",
        "cylinders",
        "lines",
        "triangles",
        "texts",
        "models",
    ):
        out[kind] = primitives.get(kind, [])
    return out


def _vector(payload: dict, key: str, n: int) -> np.ndarray:
    v = np.asarray(payload[key], dtype=np.float64)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{key} must be {n} finite numbers")
    return v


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


def _image_message(log_ns: int, frame_id: str, image: np.ndarray, fmt: str) -> bytes:
    """A ``foxglove.CompressedImage`` as JSON bytes. The base64 text needs no JSON escaping,
    so it is spliced in rather than scanned again by the JSON encoder."""
    head = encode_json({"timestamp": _stamp(log_ns), "frame_id": frame_id, "format": fmt})
    data = base64.b64encode(encode_image(image, fmt))
    return head[:-1] + b',"data":"' + data + b'"}'


class _SceneBuilder:
    """Derives the Foxglove scene (ball, trail, predicted impact, racket) and ``/tf``."""

    def __init__(self, rig: Settings) -> None:
        self._ball_d = 2.0 * rig.ball.radius_m
        self._racket_d = 2.0 * rig.robot.racket_radius_m
        self._trail: collections.deque[dict[str, float]] = collections.deque(maxlen=_TRAIL_POINTS)
        self._impact: dict | None = None
        self._throw_id: int | None = None

    def _racket(self, log_ns: int) -> dict:
        face = {
            "pose": _pose((0.0, 0.0, -0.003)),
            "size": {"x": self._racket_d, "y": self._racket_d, "z": 0.006},
            "bottom_scale": 1.0,
            "top_scale": 1.0,
            "color": _rgba(0.8, 0.1, 0.1, 0.9),
        }
        return _entity("racket", log_ns, "racket", cylinders=[face])

    def _impact_entity(self, log_ns: int) -> dict:
        assert self._impact is not None
        p, d = self._impact["p"], self._impact["d"]
        disc = {
            "pose": _pose(p),
            "size": {"x": d, "y": d, "z": 0.002},
            "bottom_scale": 1.0,
            "top_scale": 1.0,
            "color": _rgba(0.1, 0.9, 0.2, 0.6),
        }
        return _entity("impact", log_ns, cylinders=[disc])

    def on_measurement(self, log_ns: int, payload: dict) -> dict:
        p = _vector(payload, "p", 3)
        throw_id = int(payload["throw_id"])
        if throw_id != self._throw_id:
            self._trail.clear()
            self._impact = None
            self._throw_id = throw_id
        self._trail.append(_xyz(p))
        ball = _entity(
            "ball",
            log_ns,
            spheres=[
                {
                    "pose": _pose(p),
                    "size": {"x": self._ball_d, "y": self._ball_d, "z": self._ball_d},
                    "color": _rgba(1.0, 0.55, 0.0),
                }
            ],
        )
        trail = _entity(
            "trail",
            log_ns,
            lines=[
                {
                    "type": 0,
                    "pose": _pose((0.0, 0.0, 0.0)),
                    "thickness": 0.004,
                    "scale_invariant": False,
                    "points": list(self._trail),
                    "color": _rgba(1.0, 0.8, 0.3, 0.8),
                    "colors": [],
                    "indices": [],
                }
            ],
        )
        entities = [ball, trail, self._racket(log_ns)]
        if self._impact is not None:
            entities.append(self._impact_entity(log_ns))
        return {"deletions": [], "entities": entities}

    def on_prediction(self, log_ns: int, payload: dict) -> dict | None:
        if not payload.get("ok"):
            return None
        p = _vector(payload, "position", 3)
        cov = payload.get("cov")
        d = 0.02
        if cov is not None:
            c = _vector(payload, "cov", 49).reshape(7, 7)
            # disc diameter: 2 sigma either side of the larger horizontal std
            d = max(d, 4.0 * math.sqrt(max(c[0, 0], c[1, 1], 0.0)))
        self._impact = {"p": p, "d": min(d, 1.0)}
        return {"deletions": [], "entities": [self._impact_entity(log_ns)]}

    def on_throw(self, log_ns: int, payload: dict) -> dict | None:
        if payload["event"] not in (EventKind.START, EventKind.LOST):
            return None
        self._trail.clear()
        self._impact = None
        stamp = _stamp(log_ns)
        return {
            "deletions": [
                {"timestamp": stamp, "type": 0, "id": i} for i in ("impact", "trail", "ball")
            ],
            "entities": [],
        }

    @staticmethod
    def on_rsi(log_ns: int, payload: dict) -> dict:
        rist = _vector(payload, "rist", 6)
        q = wxyz_to_xyzw(matrix_to_quat_wxyz(abc_to_matrix(rist[3], rist[4], rist[5])))
        return {
            "timestamp": _stamp(log_ns),
            "parent_frame_id": "world",
            "child_frame_id": "racket",
            "translation": _xyz(rist[:3]),
            "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
        }


# ---------------------------------------------------------------------------------------
# The open file


def _open_output(path: Path) -> IO[bytes]:
    """Open a new recording file (tests replace this to simulate a full disk)."""
    return open(path, "xb")


class _RunClock:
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


@dataclass
class _Finished:
    """The writer's answer to ``end_run``: set once the file is listed (or not kept)."""

    event: threading.Event
    recording_id: str | None = None


class _RunFile:
    """One recording being written (writer thread only)."""

    def __init__(
        self,
        directory: Path,
        started_utc: datetime,
        meta: dict,
        clock: _RunClock,
        rig: Settings,
        images: bool,
    ) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        self.id = new_recording_id(directory, started_utc)
        self.part_path = directory / f"{self.id}{PART_SUFFIX}"
        self.final_path = directory / f"{self.id}{RECORDING_SUFFIX}"
        self.started_utc = started_utc
        self.clock = clock
        self.index = ThrowIndex()
        self.scene = _SceneBuilder(rig)
        self.messages = 0
        self.first_ns: int | None = None
        self.last_ns = 0
        self._stream = _open_output(self.part_path)
        try:
            # held while writing: recovery skips a locked .part (a live recording)
            fcntl.flock(self._stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            self._writer = Writer(self._stream, compression=CompressionType.ZSTD)
            self._writer.start(profile=PROFILE, library=LIBRARY)
            meta_strings = {str(k): _meta_text(v) for k, v in meta.items()}
            meta_strings["start_utc"] = started_utc.isoformat()
            self._writer.add_metadata(METADATA_START, meta_strings)
            self._channels: dict[str, int] = {}
            schema_ids: dict[str, int] = {}
            topics = dict(RECORDED_CHANNELS)
            if images:
                topics.update(dict.fromkeys(IMAGE_CHANNELS.values(), IMAGE_SCHEMA))
            topics.update(DERIVED_CHANNELS)
            for topic, schema_name in topics.items():
                if schema_name not in schema_ids:
                    schema = json.dumps(_SCHEMAS[schema_name], separators=(",", ":"))
                    schema_ids[schema_name] = self._writer.register_schema(
                        schema_name, "jsonschema", schema.encode()
                    )
                self._channels[topic] = self._writer.register_channel(
                    topic, "json", schema_ids[schema_name]
                )
            self.flush()
        except BaseException:
            self._stream.close()
            raise

    @property
    def empty(self) -> bool:
        """No throw: the loop never tracked a ball (a ball seen rolling on the floor while
        waiting is none), so the listing would show 0 throws and nothing to open it for."""
        return self.index.throws == 0

    def add(self, topic: str, log_ns: int, data: bytes) -> None:
        self._writer.add_message(self._channels[topic], log_ns, data, log_ns)
        self.messages += 1
        if self.first_ns is None:
            self.first_ns = log_ns
        self.last_ns = max(self.last_ns, log_ns)

    def flush(self) -> int:
        """Close the chunk, write it out and fsync; returns the file size in bytes."""
        self._writer.flush()
        os.fsync(self._stream.fileno())
        return self._stream.tell()

    def finish(self, ended_utc: datetime, dropped: int) -> int:
        duration = 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / 1e9
        self._writer.add_metadata(METADATA_INDEX, self.index.to_metadata())
        self._writer.add_metadata(
            METADATA_RUN,
            {
                "start_utc": self.started_utc.isoformat(),
                "end_utc": ended_utc.isoformat(),
                "duration_s": repr(duration),
                "throws": str(self.index.throws),
                "bounces": str(self.index.bounces),
                "messages": str(self.messages),
                "dropped": str(dropped),
                "recovered": "false",
                # log time (ns, Unix epoch) = t_mono (s) * 1e9 + this
                "t_mono_offset_ns": ""
                if self.clock.offset_ns is None
                else str(self.clock.offset_ns),
            },
        )
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        size = self._stream.tell()
        self._stream.close()
        os.replace(self.part_path, self.final_path)
        return size

    def discard(self) -> None:
        """Close and delete the file (an empty run)."""
        self._stream.close()
        self.part_path.unlink(missing_ok=True)

    def abandon(self) -> None:
        """Close without finishing (after a write error); the .part stays for recovery."""
        try:
            self._stream.close()
        except OSError:
            pass


# ---------------------------------------------------------------------------------------
# The recorder

FINISH_TIMEOUT_S = 5.0  # longest end_run() waits for the file to be listed


class Recorder:
    """Records a run's channels into MCAP from its own writer thread.

    ``record()`` and ``record_image()`` are safe to call from any thread and never block;
    payloads must not be mutated after they are handed over (pass fresh dicts; arrays are
    read later). ``end_run()`` waits (bounded) for the writer to finish the file.
    """

    def __init__(self, settings: RecordingSettings, rig: Settings | None = None) -> None:
        self.settings = settings
        self._rig = rig if rig is not None else Settings()
        self._capacity = settings.queue_size
        self._queue: collections.deque[tuple[str, Any, Any]] = collections.deque()
        self._images = settings.images
        self._image_every = settings.image_every
        self._image_capacity = settings.image_queue
        self._image_frames: dict[str, int] = {}
        self._images_queued = 0
        self._armed = False
        self._clock = _RunClock(None)
        self._count_lock = threading.Lock()
        self._dropped = 0
        self._rejected = 0
        self._invalid = 0
        self._discarded = 0
        self._last_invalid: str | None = None
        self._written = 0
        self._bytes = 0
        self._fault: str | None = None
        self._run: _RunFile | None = None
        self._run_dropped_at_start = 0
        self._poll_s = min(0.01, settings.flush_interval_s / 5.0)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._idle_at = -math.inf  # the loop's last idle() (monotonic s)
        self._thread: threading.Thread | None = None

    # -- lifecycle (any thread) --------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("recorder already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._writer_main, name="recorder", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Finish the current run, flush and close the file, join the writer thread."""
        if self._thread is None:
            return
        self.end_run(timeout)
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            logger.error("recorder: writer thread did not stop within %.1f s", timeout)
        self._thread = None

    def begin_run(self, meta: dict | None = None, *, t_run: float | None = None) -> None:
        """Arm: the writer opens a new file named by the UTC time now; ``meta`` (str → JSON
        values) goes into its start metadata. ``t_run``: the caller's run time now, which
        ties its clock to the wall clock (else the run's first message does). A run in
        progress is finished first."""
        if not self.settings.enabled:
            return
        if self._armed:
            self.end_run()
        self._fault = None
        offset = None
        if t_run is not None and _usable_time(t_run):
            offset = time.time_ns() - round(float(t_run) * 1e9)
        self._clock = _RunClock(offset)
        self._image_frames = {}
        self._queue.append((_BEGIN, datetime.now(UTC), (dict(meta or {}), self._clock)))
        self._armed = True

    def end_run(self, timeout: float = FINISH_TIMEOUT_S) -> str | None:
        """Disarm: the writer finishes the file (index, summary) and renames it to .mcap, or
        deletes it when the run held no throw (``recordings.keep_empty`` keeps it). Returns once that is done — a listing right after shows the file — with
        the recording's id; None when not kept, not recording, or not done within
        ``timeout`` s (logged; the writer still finishes it)."""
        if not self._armed:
            return None
        self._armed = False
        done = _Finished(threading.Event())
        self._queue.append((_END, datetime.now(UTC), done))
        self._wake.set()
        thread = self._thread
        if thread is None or not thread.is_alive() or timeout <= 0:
            return None
        if not done.event.wait(timeout):
            logger.warning("recorder: the run's file was not finished within %.1f s", timeout)
            return None
        return done.recording_id

    # -- the hot path (real-time loop) -------------------------------------------------

    def record(self, channel: str, t: float, payload: dict) -> bool:
        """Queue one message (``t``: run time in s); False when not recording, unknown
        channel (counted as rejected) or queue full (counted as dropped). Never blocks."""
        if not self._armed:
            return False
        if channel.__class__ is not str or channel not in RECORDED_CHANNELS:
            with self._count_lock:
                self._rejected += 1
            return False
        if len(self._queue) >= self._capacity:
            with self._count_lock:
                self._dropped += 1
            return False
        clock = self._clock
        if clock.offset_ns is None:
            self._anchor(clock, t)
        # deque.append is atomic under the GIL: no lock and no wake-up on the loop's side
        self._queue.append((channel, t, payload))
        return True

    def record_image(self, camera: str, t: float, image: np.ndarray) -> bool:
        """Queue one camera image (mono8, (H, W) uint8) for ``/camera/<camera>/image`` as a
        ``foxglove.CompressedImage``; only with ``recordings.images``, only every
        ``image_every``-th frame per camera, and at most ``image_queue`` images waiting for
        the writer thread, which encodes them (``image_format``: PNG or JPEG). Copies the
        image it takes (a driver may reuse its buffer). False when not taken; never blocks."""
        if not (self._armed and self._images):
            return False
        topic = IMAGE_CHANNELS.get(camera) if camera.__class__ is str else None
        if topic is None:
            with self._count_lock:
                self._rejected += 1
            return False
        n = self._image_frames.get(camera, 0)
        self._image_frames[camera] = n + 1
        if n % self._image_every:
            return False
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 2):
            what = f"{getattr(image, 'dtype', type(image).__name__)} {getattr(image, 'shape', '')}"
            self._invalid_message(topic, f"image must be mono8 (H, W) uint8, got {what}")
            return False
        with self._count_lock:
            if self._images_queued >= self._image_capacity or len(self._queue) >= self._capacity:
                self._dropped += 1
                return False
            self._images_queued += 1
        clock = self._clock
        if clock.offset_ns is None:
            self._anchor(clock, t)
        self._queue.append((topic, t, image.copy()))
        return True

    def idle(self) -> None:
        """The caller (the real-time loop) is done until its next frame: the writer works
        now, in that gap, instead of competing with the loop for the GIL mid-frame."""
        self._idle_at = time.monotonic()
        self._wake.set()

    def _anchor(self, clock: _RunClock, t: Any) -> None:
        """Tie the run's clock to the wall clock at its first message (rare path)."""
        if not _usable_time(t):
            return
        with self._count_lock:
            if clock.offset_ns is None:
                clock.offset_ns = time.time_ns() - round(float(t) * 1e9)

    @property
    def armed(self) -> bool:
        """True while ``record()`` queues (between ``begin_run`` and ``end_run``, no fault):
        lets a caller skip building payloads that would be refused."""
        return self._armed

    @property
    def stats(self) -> RecorderStats:
        run = self._run
        return RecorderStats(
            recording=self._armed and self._fault is None,
            queued=len(self._queue),
            written=self._written,
            dropped=self._dropped,
            rejected=self._rejected,
            invalid=self._invalid,
            discarded=self._discarded,
            bytes=self._bytes,
            file=None if run is None else run.id,
            fault=self._fault,
            last_invalid=self._last_invalid,
        )

    # -- writer thread -----------------------------------------------------------------

    def _writer_main(self) -> None:
        last_flush = time.monotonic()
        while True:
            paced = time.monotonic() - self._idle_at < _PACED_S
            self._wake.wait(_PACED_S if paced else self._poll_s)
            self._wake.clear()
            stopping = self._stop.is_set()
            paced = not stopping and time.monotonic() - self._idle_at < _PACED_S
            self._drain(time.monotonic() + _IDLE_BUDGET_S if paced else None)
            now = time.monotonic()
            if self._run is not None and now - last_flush >= self.settings.flush_interval_s:
                self._guarded(self._flush)
                last_flush = now
            if stopping and not self._queue:
                break
        if self._run is not None:
            self._guarded(lambda: self._finish(datetime.now(UTC), None))

    def _drain(self, until: float | None) -> None:
        """Write what is queued; paced (``until``: monotonic s), stop at that time."""
        n = 0
        while self._queue:
            if (
                until is not None
                and time.monotonic() > until
                and len(self._queue) < self._capacity // 2
            ):
                return  # the rest waits for the loop's next idle(); half full, never drop
            channel, t, payload = self._queue.popleft()
            if channel == _BEGIN:
                self._guarded(lambda t=t, payload=payload: self._open(t, *payload))
            elif channel == _END:
                try:
                    if self._run is not None:
                        self._guarded(lambda t=t, done=payload: self._finish(t, done))
                finally:
                    payload.event.set()
            else:
                image = channel in _IMAGE_TOPICS
                if self._run is not None:
                    self._guarded(lambda c=channel, t=t, p=payload: self._write(c, t, p))
                else:
                    with self._count_lock:
                        self._dropped += 1  # queued before a write fault closed the file
                if image:
                    with self._count_lock:
                        self._images_queued -= 1
            n += 1
            if until is None and n % _BATCH == 0:
                time.sleep(_YIELD_S)  # let the real-time loop take the GIL

    def _guarded(self, action) -> None:
        """Run a file action; an error stops recording and raises the fault (the writer
        thread itself never dies: the loop keeps running and the dashboard shows why)."""
        try:
            action()
        except OSError as exc:
            what = "disk full" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else "write error"
            self._fail(f"{what}: {exc.strerror or exc}")
        except Exception as exc:
            logger.exception("recorder: unexpected error")
            self._fail(f"internal error: {type(exc).__name__}: {exc}")

    def _fail(self, reason: str) -> None:
        self._armed = False  # first: whoever sees the fault sees record() refuse
        self._fault = f"recording stopped: {reason}"
        logger.error("recorder: %s", self._fault)
        if self._run is not None:
            self._run.abandon()
            self._run = None

    def _open(self, started_utc: datetime, meta: dict, clock: _RunClock) -> None:
        if self._run is not None:
            self._finish(started_utc, None)
        self._run = _RunFile(
            Path(self.settings.dir), started_utc, meta, clock, self._rig, self._images
        )
        self._run_dropped_at_start = self._dropped
        self._bytes = self._run.flush()
        logger.info("recorder: recording to %s", self._run.part_path)

    def _flush(self) -> None:
        assert self._run is not None
        self._bytes = self._run.flush()

    def _finish(self, ended_utc: datetime, done: _Finished | None) -> None:
        assert self._run is not None
        run, self._run = self._run, None
        if run.empty and not self.settings.keep_empty:
            run.discard()
            self._discarded += 1
            logger.info("recorder: %s held no throw: not kept (recordings.keep_empty)", run.id)
            return
        try:
            self._bytes = run.finish(ended_utc, self._dropped - self._run_dropped_at_start)
        except OSError:
            run.abandon()
            raise
        if done is not None:
            done.recording_id = run.id
        logger.info("recorder: finished %s (%d messages)", run.final_path, run.messages)

    def _invalid_message(self, channel: str, reason: str) -> None:
        with self._count_lock:
            self._invalid += 1
        self._last_invalid = f"{channel}: {reason}"

    def _write(self, channel: str, t: Any, payload: Any) -> None:
        run = self._run
        assert run is not None
        try:
            log_ns = run.clock.log_time(t)
            if channel in _IMAGE_TOPICS:
                fmt = self.settings.image_format
                data = _image_message(log_ns, channel.split("/")[2], payload, fmt)
                derived: list[tuple[str, dict]] = []
            else:
                if not isinstance(payload, dict):
                    raise ValueError(f"payload must be a dict, got {type(payload).__name__}")
                missing = _REQUIRED[channel] - payload.keys()
                if missing:
                    raise ValueError(f"missing {', '.join(sorted(missing))}")
                data = encode_json({"t_mono": float(t), **payload})
                derived = self._derive(channel, float(t), log_ns, payload)
        except Exception as exc:  # a payload is foreign input: skip it, never the writer
            self._invalid_message(channel, str(exc) or type(exc).__name__)
            return
        run.add(channel, log_ns, data)
        self._written += 1
        for topic, message in derived:
            run.add(topic, log_ns, encode_json(message))

    def _derive(self, channel: str, t: float, log_ns: int, payload: dict) -> list[tuple[str, dict]]:
        run = self._run
        assert run is not None
        scene = run.scene
        if channel == "/measurement":
            return [("/scene", scene.on_measurement(log_ns, payload))]
        if channel == "/prediction":
            update = scene.on_prediction(log_ns, payload)
            return [] if update is None else [("/scene", update)]
        if channel == "/rsi":
            return [("/tf", scene.on_rsi(log_ns, payload))]
        if channel == "/throw":
            run.index.add(t, payload)
            update = scene.on_throw(log_ns, payload)
            return [] if update is None else [("/scene", update)]
        return []


def _usable_time(t: Any) -> bool:
    """A run time ``to_log_time`` accepts (so it can anchor the run's clock)."""
    try:
        to_log_time(t)
    except ValueError:
        return False
    return True


__all__ = [
    "DERIVED_CHANNELS",
    "FINISH_TIMEOUT_S",
    "IMAGE_CHANNELS",
    "IMAGE_SCHEMA",
    "RECORDED_CHANNELS",
    "Recorder",
    "RecorderStats",
    "encode_image",
    "encode_json",
    "rsi_payload",
    "to_log_time",
]
