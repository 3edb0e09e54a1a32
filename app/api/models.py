"""Typed request and response bodies of the REST API and the telemetry WebSocket.

Arrays travel as JSON lists in SI units, world frame (``p_world`` in m, velocities in m/s,
spin in rad/s, times in s on the runtime's clock). Non-finite numbers are sent as ``null``.
"""

from __future__ import annotations

import json
import math
import re
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    FiniteFloat,
    Strict,
    ValidationError,
    field_validator,
)

from app.state import Mode, SystemState, TunableParams
from core.errors import LocatedError
from core.faults import (
    FAULT_SPEC_PATTERN,
    MAX_SPEC_CHARS,
    FaultSpecError,
    grammar_text,
    parse_faults,
)
from core.prediction import ImpactPrediction
from core.throws import Throw

# A thrown ball's release state, bounded on every axis (so every bound is in the schema):
# a human stands within a few metres of the work zone (the default throws come from 2-3.5 m
# out, 0.9-1.8 m high), throws at most ~10 m/s and spins the ball at most ~30 rev/s; the
# bounds leave room for odd throws and refuse typos and attacks (x = 1e300).
MAX_RELEASE_DISTANCE_M = 6.0  # |x|, |y| of the release point
MAX_RELEASE_HEIGHT_M = 3.0
MAX_THROW_SPEED_M_S = 15.0  # per axis
MAX_SPIN_RAD_S = 600.0  # per axis, ≈ 95 rev/s


def _bounded(limit: float) -> type[float]:
    # Strict: a number, not a string or a boolean that happens to convert to one
    return Annotated[FiniteFloat, Strict(), Field(ge=-limit, le=limit)]  # type: ignore[return-value]


_Horizontal = _bounded(MAX_RELEASE_DISTANCE_M)
_Height = Annotated[FiniteFloat, Strict(), Field(gt=0.0, le=MAX_RELEASE_HEIGHT_M)]
_Speed = _bounded(MAX_THROW_SPEED_M_S)
_Spin = _bounded(MAX_SPIN_RAD_S)


def _floats(a: object | None) -> list[float | None] | None:
    """Array → flat list with NaN/inf as None (JSON has no NaN)."""
    if a is None:
        return None
    return [float(x) if math.isfinite(x) else None for x in np.asarray(a, dtype=np.float64).ravel()]


class ErrorOut(BaseModel):
    detail: str = Field(description="what was wrong, in words")


class Health(BaseModel):
    status: str
    uptime_s: float
    rig: Literal["simulated", "real"] = Field(description="which rig runs")
    simulated: bool
    viser_port: int | None = Field(description="port of the live 3D view, None while it is off")


class TokenCheck(BaseModel):
    ok: bool


class PredictionOut(BaseModel):
    n: int = Field(description="measurements used")
    t_measurement: float = Field(description="time of the last measurement, s")
    position: list[float | None] = Field(description="(3,) impact point, m")
    velocity: list[float | None] = Field(description="(3,) impact velocity, m/s")
    time: float | None = Field(description="impact time, s (absolute)")
    position_std: list[float | None] = Field(description="(3,) 1σ of the impact point, m")
    velocity_std: list[float | None] = Field(description="(3,) 1σ of the impact velocity, m/s")
    time_std: float | None = Field(description="1σ of the impact time, s")
    cov: list[float | None] = Field(description="(7, 7) row-major covariance of (x_i, v_i, t_i)")

    @classmethod
    def from_prediction(cls, p: ImpactPrediction) -> PredictionOut:
        return cls(
            n=p.n,
            t_measurement=p.t_measurement,
            position=_floats(p.position) or [],
            velocity=_floats(p.velocity) or [],
            time=p.time if math.isfinite(p.time) else None,
            position_std=_floats(p.position_std) or [],
            velocity_std=_floats(p.velocity_std) or [],
            time_std=p.time_std if math.isfinite(p.time_std) else None,
            cov=_floats(p.cov) or [],
        )


class RsiOut(BaseModel):
    connected: bool
    cycle_ms: float
    cycles: int
    late_replies: int
    delay: int = Field(description="the controller's Delay counter")
    malformed: int
    reply_us_p99: float
    listening: str = Field(description="host:port the PC listens on for RSI")
    peer: str | None = Field(description="host:port of the controller in session")
    cycle_ms_measured: float | None = Field(description="the cycle learned from arrivals, ms")
    ipoc: int | None = Field(description="the last IPOC received")
    foreign: int = Field(description="datagrams from other sources, never answered")
    missing: list[str] = Field(description="<Rob> elements the controller does not send")
    status: str = Field(description="what the link is doing, or what to check")


class CameraOut(BaseModel):
    fps: float
    frames: int
    desyncs: int
    dropped: int
    source: str = Field(description="camera_rig.source")
    problem: str | None = Field(description="what is wrong with a camera now")


class StateOut(BaseModel):
    """One published snapshot of the running system (``app.state.SystemState``)."""

    t: float = Field(description="runtime clock, s")
    mode: Mode
    bounces: int = Field(description="hits in the current juggle")
    ball: list[float | None] | None = Field(description="(3,) measured/estimated ball, m")
    ball_truth: list[float | None] | None = Field(description="(3,) simulator truth, m")
    estimate: list[float | None] | None = Field(description="(9,) predictor state p, v, ω")
    prediction: PredictionOut | None
    setpoint: list[float | None] | None = Field(description="(5,) racket x, y, z (m), B, C (rad)")
    racket_pose: list[float | None] | None = Field(description="(16,) T_world_racket, row-major")
    joints: list[float | None] | None = Field(description="(6,) rad")
    latency_ms: dict[str, float | None] = Field(description="per-stage latency, ms")
    rsi: RsiOut
    cameras: CameraOut
    faults: list[str]
    throw_id: int
    rig: Literal["simulated", "real"] = Field(description="which rig runs")
    mode_reason: str = Field(description="why the mode is what it is (a FAULT's cause)")
    arm_blockers: list[str] = Field(description="why arming would be refused now; [] = ready")
    robot_pose: list[float | None] | None = Field(
        description="(6,) the robot's RIst: x, y, z (m), A, B, C (rad)"
    )
    move: str = Field(description="the operator's move in progress (mode commissioning)")
    auto_throw: bool | None = Field(
        None, description="the simulated rig throws by itself (None on the real rig)"
    )

    @classmethod
    def from_state(cls, s: SystemState) -> StateOut:
        return cls(
            t=s.t,
            mode=s.mode,
            bounces=s.bounces,
            ball=_floats(s.ball),
            ball_truth=_floats(s.ball_truth),
            estimate=_floats(s.estimate),
            prediction=(
                PredictionOut.from_prediction(s.prediction)
                if isinstance(s.prediction, ImpactPrediction)
                else None
            ),
            setpoint=_floats(s.setpoint),
            racket_pose=_floats(s.racket_pose),
            joints=_floats(s.joints),
            latency_ms={
                k: (float(v) if math.isfinite(v) else None) for k, v in s.latency_ms.items()
            },
            rsi=RsiOut(**(vars(s.rsi) | {"missing": list(s.rsi.missing)})),
            cameras=CameraOut(**vars(s.cameras)),
            faults=list(s.faults),
            throw_id=s.throw_id,
            rig=s.rig,  # type: ignore[arg-type]
            mode_reason=s.mode_reason,
            arm_blockers=list(s.arm_blockers),
            robot_pose=_floats(s.robot_pose),
            move=s.move,
        )


class CommandResult(BaseModel):
    """Answer to arm / disarm / e-stop / reset / throw / fault: the mode afterwards."""

    mode: Mode
    detail: str = ""


class ThrowIn(BaseModel):
    """An explicit release state, the ``--throws-file`` format: world frame, SI."""

    model_config = ConfigDict(extra="forbid")

    position: tuple[_Horizontal, _Horizontal, _Height] = Field(
        description=f"release point, m: |x|, |y| ≤ {MAX_RELEASE_DISTANCE_M:g}, "
        f"0 < z ≤ {MAX_RELEASE_HEIGHT_M:g}"
    )
    velocity: tuple[_Speed, _Speed, _Speed] = Field(
        description=f"release velocity, m/s, each axis within ±{MAX_THROW_SPEED_M_S:g}"
    )
    spin: tuple[_Spin, _Spin, _Spin] = Field(
        (0.0, 0.0, 0.0),
        description=f"angular velocity, rad/s, each axis within ±{MAX_SPIN_RAD_S:g}",
    )

    def to_throw(self) -> Throw:
        return Throw(
            np.array(self.position, dtype=np.float64),
            np.array(self.velocity, dtype=np.float64),
            np.array(self.spin, dtype=np.float64),
        )

    @classmethod
    def from_throw(cls, throw: Throw) -> ThrowIn:
        return cls.model_validate(throw.to_json())


class EstopIn(BaseModel):
    """The e-stop's body: JSON (``{}`` will do), so no other web site can send it."""

    model_config = ConfigDict(extra="forbid", strict=True)

    reason: str = Field("", max_length=200, description="shown with the e-stopped mode")


class ParamsIn(TunableParams):
    """``PUT /api/params``'s body: the same fields, but numbers must be numbers and the
    predictor a string (no ``"0.5"`` or ``false`` read as a number)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class ThrowsFileError(LocatedError, ValueError):
    """A throws file (``--throws-file``, scripted throws) that cannot be used:
    ``origin: [throw i: ]problem``, the problem naming the field."""

    AT = "{where}: throw {at}"

    def __init__(self, origin: str, problem: str, throw: int | None = None) -> None:
        super().__init__(origin, problem, throw)
        self.origin, self.throw = origin, throw


_AXES = {"position": "xyz", "velocity": "xyz", "spin": "xyz"}


def _field(loc: tuple[int | str, ...]) -> str:
    """Pydantic's location → what a person calls it: ``("position", 2)`` → ``position z``."""
    if len(loc) == 2 and loc[0] in _AXES and isinstance(loc[1], int) and 0 <= loc[1] < 3:
        return f"{loc[0]} {_AXES[str(loc[0])][loc[1]]}"
    return ".".join(str(p) for p in loc)


def parse_throws(text: str, origin: str = "throws file") -> list[Throw]:
    """A JSON list of throws (or one throw object) in the ``ThrowIn`` format → throws, with
    every bound of ``ThrowIn``; :class:`ThrowsFileError` names the throw and the field."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ThrowsFileError(origin, f"not valid JSON: {exc}") from None
    items = data if isinstance(data, list) else [data]
    if not items:
        raise ThrowsFileError(origin, "no throws in it")
    throws = []
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            raise ThrowsFileError(origin, "expected an object with position, velocity and spin", i)
        try:
            throws.append(ThrowIn.model_validate(item).to_throw())
        except ValidationError as exc:
            first = exc.errors()[0]
            raise ThrowsFileError(
                origin, f"{_field(tuple(first['loc']))}: {first['msg']}", i
            ) from None
    return throws


class ThrowOut(BaseModel):
    mode: Mode
    throw: ThrowIn | None = Field(description="the release state used, when the rig reports it")
    throw_id: int | None = Field(
        None,
        description="the id of the throw's record (GET /api/throws/{id}) when the armed loop "
        "waits for it; None while disarmed (the ball just flies)",
    )


class ThrowRecordOut(BaseModel):
    """One ball the armed loop followed. ``state`` ``over`` (with ``end``) is the signal that
    the throw is finished: thrown → tracking → juggling → over."""

    id: int
    state: Literal["thrown", "tracking", "juggling", "over"]
    bounces: int
    caught: bool = Field(description="the first catch was made")
    started_t: float | None = Field(description="first seen, runtime clock s")
    started_wall: float | None = Field(description="first seen, Unix epoch s")
    ended_t: float | None
    ended_wall: float | None
    end: str = Field(description="why it is over (empty while in play)")


class AutoThrowIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    on: bool = Field(description="throw a random ball a few seconds after the last left play")


# The fault grammar's strict spelling with every bound (core.faults), so the schema says
# exactly what is accepted.
_FAULT_SPEC = re.compile(FAULT_SPEC_PATTERN)


class FaultIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    spec: str = Field(
        min_length=1,
        max_length=MAX_SPEC_CHARS,
        json_schema_extra={"pattern": FAULT_SPEC_PATTERN},  # checked below, with a clear word
        description=f"comma-separated SPEC faults: {grammar_text()}; desync:S repeats it every S "
        "in batch runs, stall:S silences the cameras for S; lower case, plain decimals, no spaces",
        examples=["desync", "drop:0.01,udp-loss:0.01"],
    )

    @field_validator("spec")
    @classmethod
    def _grammar(cls, spec: str) -> str:
        """Exactly the documented grammar; the fault parser's message says what is wrong."""
        if _FAULT_SPEC.fullmatch(spec):
            return spec
        try:
            parse_faults(spec)
        except FaultSpecError as exc:
            raise ValueError(str(exc)) from None
        raise ValueError(
            f"{spec[:60]!r}: write it as documented, e.g. desync,drop:0.01 "
            "(lower case, plain decimals, no spaces or empty parts)"
        )


class MoveTestIn(BaseModel):
    """The commissioning move test: a small step up and back that the operator confirms."""

    model_config = ConfigDict(extra="forbid")

    delta_z_m: float = Field(0.01, ge=0.002, le=0.05, description="step up, m (2–50 mm)")
    confirm: bool = Field(
        description="true: the operator sees the robot and the way up is clear (the robot moves)"
    )


class MoveTestOut(BaseModel):
    """The measured response of the move test, timed on the controller's IPOC."""

    delta_z_m: float
    dead_time_s: float | None = Field(description="command → motion onset, s")
    t_peak_speed_s: float | None = Field(description="command → the step's peak speed, s")
    peak_speed_m_s: float | None
    reached_m: float | None = Field(description="how far the racket went up, m")
    returned: bool = Field(description="back at the start within 1 mm")
    samples: int = Field(description="RIst samples the analysis used")


JobStatus = Literal["idle", "running", "done", "failed"]


class JobOut(BaseModel):
    """A long calibration job run off the request thread; poll until ``done`` or ``failed``."""

    kind: str
    status: JobStatus
    started_at: float | None = Field(description="wall clock, s since the epoch")
    finished_at: float | None
    result: dict[str, object] | None = None
    error: str | None = None


class CalibrationImage(BaseModel):
    name: str
    size_bytes: int
    camera: str


def _whole_number(value: object) -> object:
    """JSON's 8.0 is the integer 8 (as JSON Schema says); "8" and true stay what they are."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


# An integer, strictly: 8 or 8.0, never "8", true or 8.5
WholeNumber = Annotated[int, BeforeValidator(_whole_number), Strict()]

# An uploaded image's name, as the server makes it: camera + content hash + type.
IMAGE_NAME_PATTERN = r"^([A-Za-z0-9_]{1,32})-[0-9a-f]{16}\.(png|jpg|bmp)$"
_ImageName = Annotated[str, Field(pattern=IMAGE_NAME_PATTERN)]


class CameraCalibrationIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    images: list[_ImageName] = Field(
        default_factory=list,
        max_length=1000,
        description="names of uploaded images to use; empty = all of them",
    )
    board_cols: WholeNumber = Field(9, ge=3, le=30, description="inner chessboard corners per row")
    board_rows: WholeNumber = Field(
        6, ge=3, le=30, description="inner chessboard corners per column"
    )
    square_m: float = Field(0.025, gt=0.001, le=0.5, description="chessboard square side, m")


class DeadtimeIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    steps: WholeNumber = Field(10, ge=1, le=100, description="up/down step pairs")


class RobotCalibrationIn(BaseModel):
    """The robot-to-camera calibration: the robot tours the work zone with a ball lying on
    the racket; the cameras' view of it and the robot's RIst give the cameras' world pose."""

    model_config = ConfigDict(extra="forbid")

    ball_placed: bool = Field(
        description="true: a ball lies at the centre of the racket and the work zone is clear "
        "(the robot moves through 18 poses)"
    )


class CalibrationOverview(BaseModel):
    cameras: list[str] = Field(description="camera names images can be uploaded for")
    images: list[CalibrationImage]
    deadtime: JobOut
    camera: JobOut
    robot: JobOut
    calibration_file: str | None = Field(description="the file the settings point at")


class TelemetryOut(StateOut):
    """What ``/ws/telemetry`` sends, at up to 60 Hz: the state plus a sequence number."""

    seq: int = Field(description="increases by one per published message; gaps = dropped")
