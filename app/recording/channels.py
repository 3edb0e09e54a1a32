"""The recorded channels: one typed message per channel, and the MCAP schemas derived from it.

Each ``juggler.*`` message is a ``TypedDict``: the loop builds it with a typed constructor
(``Measurement(throw_id=..., p=...)``, a plain dict at run time, so the camera-rate hot path
costs what a dict literal costs), pydantic derives the JSON schema written into every file
from it, and reading a recording validates each message through it (:func:`validate`). The
writer adds ``t_mono`` (the run's clock) to every message; the schema says so.

The ``foxglove.*`` channels (``/scene``, ``/tf``, ``/camera/*/image``) use Foxglove's own
published schemas verbatim (package data in ``app/schemas``), so Foxglove and any JSON-schema
validator read them by Foxglove's definition, not a copy of it.

Vectors go in as numpy arrays or sequences (the writer encodes them); they come back out of
:func:`validate` as lists of floats.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import ConfigDict, Field, TypeAdapter, ValidationError, with_config
from pydantic.json_schema import GenerateJsonSchema
from typing_extensions import TypedDict  # pydantic needs it on Python < 3.12

from app.state import Mode
from core.events import EventKind

from .errors import InvalidMessage

if TYPE_CHECKING:
    from hardware.rsi import RsiCycle


def _vector(n: int, description: str) -> Any:
    return Annotated[list[float], Field(min_length=n, max_length=n, description=description)]


def _config(name: str) -> ConfigDict:
    return ConfigDict(title=name, extra="ignore")  # extra: the writer's t_mono, newer fields


@with_config(_config("juggler.Detection"))
class Detection(TypedDict):
    """Ball blob found in one camera image (pixel centre, blob statistics, search window)."""

    found: bool
    u: float | None
    v: float | None
    area: float | None
    aspect: float | None
    roi: Annotated[
        Annotated[list[int], Field(min_length=4, max_length=4)] | bool | None,
        Field(description="search window x, y, w, h in pixels (or whether one was used)"),
    ]


@with_config(_config("juggler.Measurement"))
class Measurement(TypedDict):
    """Triangulated ball position, world frame."""

    throw_id: int
    p: _vector(3, "position, m")
    cov: _vector(9, "3x3 position covariance, row-major, m^2")
    residual_px: float


@with_config(_config("juggler.ImpactPrediction"))
class ImpactPrediction(TypedDict):
    """Predictor output after n measurements: impact with z = z_i, or why there is none."""

    throw_id: int
    predictor: str
    n: int
    ok: bool
    reason: str | None
    position: _vector(3, "impact position, m") | None
    velocity: _vector(3, "impact velocity, m/s") | None
    time: Annotated[float | None, Field(description="impact time, s (run clock)")]
    cov: _vector(49, "7x7 covariance of (x_i, v_i, t_i), row-major") | None


@with_config(ConfigDict(title="juggler.Stroke"))
class Stroke(TypedDict):
    """The planned stroke: impact, stroke up and down times (run clock, s), speed."""

    t_impact: float
    t_up: float
    t_down: float
    racket_speed: Annotated[float, Field(description="racket speed at impact, m/s")]


_ModeField = Annotated[Mode, Field(description="the state machine's mode")]


@with_config(_config("juggler.ControllerOutput"))
class ControllerOutput(TypedDict):
    """Racket controller output."""

    mode: _ModeField
    setpoint: _vector(5, "racket x, y, z (m), B, C (rad)")
    stroke: Stroke | None
    pid: _vector(2, "PID integral of the horizontal impact error x, y (m, once per stroke)")


@with_config(_config("juggler.RsiCycle"))
class RsiCycleMessage(TypedDict):
    """One RSI exchange: actual pose, correction sent, IPOC and reply latency."""

    ipoc: int
    rist: _vector(6, "actual TCP pose x, y, z (m), A, B, C (rad)")
    rkorr: _vector(6, "correction sent x, y, z (m), A, B, C (rad)")
    reply_us: float
    late: bool
    delay: Annotated[int, Field(description="the controller's <Delay>, -1 when it sends none")]


@with_config(_config("juggler.ModeChange"))
class ModeChange(TypedDict):
    """State machine transition."""

    mode: _ModeField
    reason: str


@with_config(_config("juggler.Fault"))
class Fault(TypedDict):
    """A fault raised."""

    fault: str
    detail: str


@with_config(_config("juggler.Params"))
class Params(TypedDict):
    """Parameters in force from this time on."""

    # open-ended on purpose: recordings made with another parameter set still read
    params: dict[str, Any]


@with_config(_config("juggler.ThrowEvent"))
class ThrowEvent(TypedDict):
    """Index of throws: a throw starts, is caught, bounces or is lost."""

    throw_id: int
    event: Literal[EventKind.START, EventKind.CAUGHT, EventKind.BOUNCE, EventKind.LOST]
    bounces: Annotated[int, Field(ge=0)]


@with_config(_config("juggler.Truth"))
class Truth(TypedDict):
    """Simulator ground truth of the ball."""

    p: _vector(3, "m")
    v: _vector(3, "m/s")
    spin: _vector(3, "rad/s")


# topic → message type, for the channels callers record
RECORDED_CHANNELS: dict[str, type] = {
    "/camera/left/detection": Detection,
    "/camera/right/detection": Detection,
    "/measurement": Measurement,
    "/prediction": ImpactPrediction,
    "/controller": ControllerOutput,
    "/rsi": RsiCycleMessage,
    "/mode": ModeChange,
    "/fault": Fault,
    "/params": Params,
    "/throw": ThrowEvent,
    "/truth": Truth,
}
# camera name → topic, for ``record_image`` (registered only with ``recordings.images``)
IMAGE_CHANNELS: dict[str, str] = {"left": "/camera/left/image", "right": "/camera/right/image"}
IMAGE_SCHEMA = "foxglove.CompressedImage"
# topic → schema name, for the channels the writer thread derives
DERIVED_CHANNELS: dict[str, str] = {
    "/scene": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransform",
}

_ADAPTERS: dict[type, TypeAdapter] = {t: TypeAdapter(t) for t in set(RECORDED_CHANNELS.values())}
# what a caller's message must hold (checked on the writer thread; the writer adds t_mono)
REQUIRED_FIELDS: dict[str, frozenset[str]] = {
    topic: frozenset(t.__required_keys__) for topic, t in RECORDED_CHANNELS.items()
}

_T_MONO = {
    "type": "number",
    "description": "the run's monotonic clock, s (the log time is the wall clock, Unix epoch)",
}


class _Schema(GenerateJsonSchema):
    """pydantic's JSON schema without the per-property titles it makes up from field names."""

    def field_title_should_be_set(self, schema: Any) -> bool:
        return False


def _mcap_schema(message: type) -> dict[str, Any]:
    """The schema written for ``message``: pydantic's, plus the writer's ``t_mono``."""
    derived = _ADAPTERS[message].json_schema(schema_generator=_Schema)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        **derived,
        "properties": {"t_mono": _T_MONO, **derived["properties"]},
        "required": ["t_mono", *derived["required"]],
    }


def _foxglove_schema(name: str) -> dict[str, Any]:
    """Foxglove's official JSON schema of ``name`` (package data, see app/schemas/README.md)."""
    text = resources.files("app.schemas").joinpath(f"{name}.json").read_text(encoding="utf-8")
    return json.loads(text)


def schema_name(message: type) -> str:
    """``juggler.Measurement`` for :class:`Measurement`: the name the file records."""
    return message.__pydantic_config__["title"]


# schema name → JSON schema, for every channel a recording may hold
SCHEMAS: dict[str, dict[str, Any]] = {
    **{schema_name(t): _mcap_schema(t) for t in RECORDED_CHANNELS.values()},
    **{name: _foxglove_schema(name) for name in (IMAGE_SCHEMA, *DERIVED_CHANNELS.values())},
}


def validate(topic: str, payload: Any) -> dict[str, Any]:
    """A recorded message of ``topic`` checked against its channel's type, as a dict of
    plain values; ``InvalidMessage`` naming each field that does not fit."""
    try:
        return _ADAPTERS[RECORDED_CHANNELS[topic]].validate_python(payload)
    except ValidationError as exc:
        raise InvalidMessage(_describe(exc)) from None


def _describe(exc: ValidationError) -> str:
    """pydantic's errors on one line: ``event: Input should be ... (got 'juggled')``."""
    parts = []
    for error in exc.errors(include_url=False):
        where = ".".join(str(p) for p in error["loc"]) or "message"
        got = repr(error.get("input"))
        got = got if len(got) <= 60 else got[:57] + "..."
        parts.append(f"{where}: {error['msg']} (got {got})")
    return "; ".join(parts)


def rsi_message(cycle: RsiCycle) -> RsiCycleMessage | None:
    """The ``/rsi`` message of one answered RSI cycle; None when the controller sends no
    ``RIst`` (the schema and the racket's ``/tf`` need it). ``delay`` is −1 when it sends no
    ``<Delay>``. Cheap on the caller's thread: the arrays go as they are (the writer thread
    encodes them; a cycle's arrays are never written to again)."""
    frame = cycle.frame
    if frame.actual is None:
        return None
    return RsiCycleMessage(
        ipoc=frame.ipoc,
        rist=frame.actual,
        rkorr=cycle.correction,
        reply_us=cycle.reply_us,
        late=cycle.late,
        delay=-1 if frame.delay is None else frame.delay,
    )
