"""What the running system shows and accepts: the contract between the real-time loop
(``app.runtime``) and its readers (REST API, WebSocket, 3D view, recorder).

The loop publishes a new frozen ``SystemState`` after every frame; readers take the
reference and never mutate it. Commands go through the runtime's methods:

    runtime.state() -> SystemState
    runtime.arm() / disarm() / estop() / reset()      raise TransitionRefused(reason)
    runtime.params -> TunableParams ; runtime.set_params(TunableParams)  (applied between frames)
    runtime.home() / move_test(dz)                     operator moves of a disarmed robot
    runtime.throw(Throw | None)                        simulated rig only, else SimulatorOnly
    runtime.inject_fault(spec: str)                    simulated rig only, e.g. "desync", "drop:0.01"
    runtime.recorder                                   the Recorder (app.recording.writer) or None
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Annotated, Any, get_args

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from core.errors import JugglerError
from core.prediction import ImpactPrediction
from core.settings import AirSettings, ControllerSettings, PredictorSettings, TargetX, TargetY

FloatArray = npt.NDArray[np.float64]


class Mode(StrEnum):
    DISARMED = "disarmed"
    ARMED = "armed"  # armed, link up, not yet waiting (transient)
    WAITING = "waiting"  # armed, waiting for a throw
    TRACKING = "tracking"  # ball seen, predicting the first catch
    JUGGLING = "juggling"
    LOST = "lost"
    COMMISSIONING = "commissioning"  # disarmed, the robot on an operator's move (home, tests)
    ESTOPPED = "e-stopped"
    FAULT = "fault"


class TransitionRefused(JugglerError):
    """A command the state machine does not allow now; ``str()`` is the reason (→ HTTP 409)."""


class SimulatorOnly(TransitionRefused):
    """A simulator's command (throw, fault injection) asked of the real rig."""


def _bounded_as(section: type[BaseModel], name: str) -> Any:
    """``section.name``'s type with its bounds: ``core.settings`` defines each bound once."""
    info = section.model_fields[name]
    return Annotated[(info.annotation, *info.metadata)]


_C, _A = ControllerSettings, AirSettings
_PidGain = _bounded_as(_C, "pid_kp")
_PidKi = _bounded_as(_C, "pid_ki")
_PidKd = _bounded_as(_C, "pid_kd")
_T0 = _bounded_as(_C, "t0_s")
_DeltaT = _bounded_as(_C, "delta_t_s")
_DeltaZ = _bounded_as(_C, "delta_z_m")
_ImpactHeight = _bounded_as(_C, "impact_height_m")
_ConvergePos = _bounded_as(_C, "converge_pos_std_m")
_ConvergeTime = _bounded_as(_C, "converge_time_std_s")
_Apex = _bounded_as(_C, "apex_height_m")
_Drag = _bounded_as(_A, "drag_coefficient")
_Magnus = _bounded_as(_A, "magnus_coefficient")
_PREDICTORS = "^(" + "|".join(get_args(PredictorSettings.model_fields["kind"].annotation)) + ")$"


class TunableParams(BaseModel):
    """Parameters an operator may change while running (GET/PUT /api/params)."""

    # each bounded as its settings field is (app.loop.params_from_settings maps the two)
    model_config = ConfigDict(extra="forbid", frozen=True)

    pid_kp: _PidGain
    pid_ki: _PidKi
    pid_kd: _PidKd
    t0_s: _T0
    delta_t_s: _DeltaT
    delta_z_m: _DeltaZ
    impact_height_m: _ImpactHeight
    target_x_m: TargetX
    target_y_m: TargetY
    drag_coefficient: _Drag
    magnus_coefficient: _Magnus
    converge_pos_std_m: _ConvergePos
    converge_time_std_s: _ConvergeTime
    apex_height_m: _Apex = None
    predictor: str = Field(pattern=_PREDICTORS)


@dataclass(frozen=True)
class RsiHealth:
    """The robot link as the commissioning view shows it (recomputed about twice a second)."""

    connected: bool = False
    cycle_ms: float = 0.0
    cycles: int = 0
    late_replies: int = 0
    delay: int = 0
    malformed: int = 0
    reply_us_p99: float = 0.0
    listening: str = ""  # "host:port" the responder is bound to
    peer: str | None = None  # "host:port" of the controller in session
    cycle_ms_measured: float | None = None
    ipoc: int | None = None
    foreign: int = 0
    missing: tuple[str, ...] = ()  # <Rob> elements the controller does not send
    status: str = ""  # one line: what the link is doing, or what to check


@dataclass(frozen=True)
class CameraHealth:
    fps: float = 0.0
    frames: int = 0
    desyncs: int = 0
    dropped: int = 0
    source: str = ""  # "sim", "opencv", "genicam" or "none"
    problem: str | None = None  # what is wrong with a camera now


@dataclass(frozen=True)
class SystemState:
    t: float = 0.0
    mode: Mode = Mode.DISARMED
    bounces: int = 0
    ball: FloatArray | None = None  # (3,) measured/estimated ball position, world
    ball_truth: FloatArray | None = None  # (3,) simulator truth (simulated rig only)
    estimate: FloatArray | None = None  # (9,) predictor state (p, v, ω), for drawing the forecast
    prediction: ImpactPrediction | None = None
    setpoint: FloatArray | None = None  # (5,) commanded racket x, y, z (m), B, C (rad)
    racket_pose: FloatArray | None = None  # (4, 4) T_world_racket, from the robot's RIst
    joints: FloatArray | None = None  # (6,) rad, from the robot's AIPos
    latency_ms: dict[str, float] = field(default_factory=dict)  # stage → last / p50 ms
    rsi: RsiHealth = RsiHealth()
    cameras: CameraHealth = CameraHealth()
    faults: tuple[str, ...] = ()
    throw_id: int = 0
    rig: str = "simulated"  # "simulated" | "real"
    mode_reason: str = ""  # why the mode is what it is (the FAULT's cause)
    arm_blockers: tuple[str, ...] = ()  # why arming would be refused now; () = ready
    robot_pose: FloatArray | None = None  # (6,) RIst x, y, z m, A, B, C rad, as reported
    move: str = ""  # the operator's move in progress (COMMISSIONING), or ""
