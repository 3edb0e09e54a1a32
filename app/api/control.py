"""Operating the rig: state, arm / disarm / e-stop / reset, parameters, simulated throws and faults.

Handlers are plain ``def`` so FastAPI runs them on its thread pool, never on the event loop;
each one calls one runtime method (the same ones the 3D view's buttons call) and maps its
refusal to HTTP: ``TransitionRefused`` → 409 with the reason, a bad value → 422 naming it.

Every state-changing endpoint needs the bearer token except ``POST /api/estop``: stopping is
always safe, and an operator who lost the session must still be able to stop the robot. The
e-stop must come as JSON, though, so no other web site can send it (``app.auth.require_json``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Annotated, Any, Protocol

from fastapi import APIRouter, Depends, HTTPException, status
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from app.auth import require_json
from app.state import SystemState, TransitionRefused, TunableParams
from core.throws import Throw

from .models import (
    AutoThrowIn,
    CommandResult,
    ErrorOut,
    EstopIn,
    FaultIn,
    MoveTestIn,
    MoveTestOut,
    ParamsIn,
    StateOut,
    ThrowIn,
    ThrowOut,
    ThrowRecordOut,
    TokenCheck,
)


class ControlledRuntime(Protocol):
    """The part of ``app.runtime.Runtime`` (contract in ``app.state``) this router uses."""

    @property
    def params(self) -> TunableParams: ...

    def state(self) -> SystemState: ...
    def arm(self) -> None: ...
    def disarm(self) -> None: ...
    def estop(self, reason: str = ...) -> None: ...
    def reset(self) -> None: ...
    def set_params(self, params: TunableParams) -> None: ...
    def throw(self, throw: Throw | None = None) -> Any: ...
    def inject_fault(self, spec: str) -> None: ...
    def home(self) -> None: ...
    def set_auto_throw(self, on: bool) -> None: ...
    def reset_metrics(self) -> None: ...
    def metrics_snapshot(self) -> dict[str, Any]: ...

    @property
    def auto_throw(self) -> bool | None: ...

    def throw_records(self, limit: int = ...) -> list[Any]: ...
    def throw_record(self, throw_id: int) -> Any: ...
    def move_test(self, delta_z_m: float = ...) -> dict[str, Any]: ...


REFUSED: dict[int | str, dict[str, Any]] = {
    409: {"model": ErrorOut, "description": "the state machine refuses this now; detail says why"}
}
NOT_JSON: dict[int | str, dict[str, Any]] = {
    415: {"model": ErrorOut, "description": "not sent as JSON (Content-Type: application/json)"}
}
UNAUTHORIZED: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorOut, "description": "missing or wrong bearer token"}
}


def _refused(exc: TransitionRefused) -> HTTPException:
    return HTTPException(status_code=status.HTTP_409_CONFLICT, detail=str(exc) or "refused")


def _invalid(
    exc: ValidationError | ValueError, field_prefix: tuple[str, ...] = ("body",)
) -> HTTPException:
    """422 in FastAPI's own shape (``detail: [{loc, msg, type}]``), so clients parse one format."""
    if isinstance(exc, ValidationError):
        detail = [
            {"loc": [*field_prefix, *map(str, e["loc"])], "msg": e["msg"], "type": e["type"]}
            for e in exc.errors()
        ]
    else:
        detail = [{"loc": list(field_prefix), "msg": str(exc), "type": "value_error"}]
    return HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, detail=detail)


def _no_default(schema: dict[str, Any]) -> None:
    """A PATCH field's absence means "unchanged": the schema shows no default (null would
    read as a valid value, and it is not one)."""
    schema.pop("default", None)


def _partial(model: type[BaseModel]) -> type[BaseModel]:
    """``model`` with every field optional (absent = unchanged), the same types and bounds,
    and no unknown names: the body of a PATCH."""
    fields: dict[str, Any] = {
        name: (
            Annotated[f.annotation, *f.metadata],
            Field(None, description=f.description, json_schema_extra=_no_default),
        )
        for name, f in model.model_fields.items()
    }
    return create_model(
        f"{model.__name__}Patch",
        __config__=ConfigDict(extra="forbid", strict=True),
        __doc__=f"Some of {model.__name__}: the names given change, the others keep their values.",
        **fields,
    )


TunableParamsPatch = _partial(TunableParams)


def make_router(runtime: ControlledRuntime, require_token: Callable[..., None]) -> APIRouter:
    router = APIRouter(prefix="/api", tags=["control"])
    auth = [Depends(require_token)]
    params_lock = threading.Lock()  # a PATCH reads, merges and sets: one at a time

    def command(action: Callable[[], object]) -> CommandResult:
        try:
            action()
        except TransitionRefused as exc:
            raise _refused(exc) from None
        return CommandResult(mode=runtime.state().mode)

    @router.get("/auth/check", response_model=TokenCheck, dependencies=auth, responses=UNAUTHORIZED)
    def check_token() -> TokenCheck:
        """200 when the bearer token is right: the page's login prompt uses it."""
        return TokenCheck(ok=True)

    @router.get("/state", response_model=StateOut)
    def get_state() -> StateOut:
        """The latest published snapshot: mode, bounces, prediction, latencies, link health."""
        out = StateOut.from_state(runtime.state())
        out.auto_throw = runtime.auto_throw
        return out

    @router.get("/metrics", response_model=dict[str, Any], tags=["metrics"])
    def metrics() -> dict[str, Any]:
        """Since start or the last reset: frame age and loop latency (p50/p99/p99.9/max),
        watchdog trips and faults, throws (caught, lost, bounces), the RSI link's replies.
        RSI counters are cumulative over the run."""
        return runtime.metrics_snapshot()

    @router.post(
        "/metrics/reset",
        response_model=CommandResult,
        dependencies=auth,
        responses=UNAUTHORIZED,
        tags=["metrics"],
    )
    def reset_metrics() -> CommandResult:
        """Start a new measurement of ``GET /api/metrics``."""
        runtime.reset_metrics()
        return CommandResult(mode=runtime.state().mode, detail="metrics reset")

    @router.get("/throws", response_model=list[ThrowRecordOut], tags=["throws"])
    def list_throws() -> list[ThrowRecordOut]:
        """The recent throws the armed loop followed, newest first."""
        return [ThrowRecordOut.model_validate(vars(r)) for r in runtime.throw_records()]

    @router.get(
        "/throws/{throw_id}",
        response_model=ThrowRecordOut,
        responses={404: {"model": ErrorOut, "description": "no such throw (or long forgotten)"}},
        tags=["throws"],
    )
    def get_throw(throw_id: int) -> ThrowRecordOut:
        """One throw: its state (``over`` once finished, with ``end`` saying why), bounces,
        whether it was caught. Poll it after ``POST /api/sim/throw`` returned its id."""
        rec = runtime.throw_record(throw_id)
        if rec is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no throw {throw_id}")
        return ThrowRecordOut.model_validate(vars(rec))

    @router.post(
        "/arm", response_model=CommandResult, dependencies=auth, responses=REFUSED | UNAUTHORIZED
    )
    def arm() -> CommandResult:
        """Disarmed → armed (waiting for a throw). Refused while e-stopped or in fault."""
        return command(runtime.arm)

    @router.post(
        "/disarm", response_model=CommandResult, dependencies=auth, responses=REFUSED | UNAUTHORIZED
    )
    def disarm() -> CommandResult:
        """Armed → disarmed: the racket holds, corrections go to zero."""
        return command(runtime.disarm)

    @router.post(
        "/estop",
        response_model=CommandResult,
        dependencies=[Depends(require_json)],
        responses=REFUSED | NOT_JSON,
    )
    def estop(body: EstopIn) -> CommandResult:
        """Emergency stop from any mode. Needs no token: stopping is always allowed. Send it as
        JSON (``{}``, or ``{"reason": "…"}``): other web sites cannot send that."""
        reason = "e-stop from the API" + (f": {body.reason}" if body.reason else "")
        return command(lambda: runtime.estop(reason))

    @router.post(
        "/reset", response_model=CommandResult, dependencies=auth, responses=REFUSED | UNAUTHORIZED
    )
    def reset() -> CommandResult:
        """E-stopped / fault → disarmed."""
        return command(runtime.reset)

    @router.post(
        "/home", response_model=CommandResult, dependencies=auth, responses=REFUSED | UNAUTHORIZED
    )
    def home() -> CommandResult:
        """Disarmed → commissioning: the racket moves from where it stands back to home, face
        up, at ``safety.home_speed_m_s``; then disarmed again. Arming needs the racket home."""
        return command(runtime.home)

    @router.post(
        "/commissioning/move-test",
        response_model=MoveTestOut,
        dependencies=auth,
        responses=REFUSED | UNAUTHORIZED,
        tags=["commissioning"],
    )
    def move_test(body: MoveTestIn) -> MoveTestOut:
        """The first motion of a new set-up: δz up from where the racket stands and back, the
        response measured in RIst on the controller's clock. Needs ``confirm: true``, a
        disarmed robot and the link up; returns when the robot is back (about 2 s)."""
        if not body.confirm:
            raise HTTPException(
                status.HTTP_409_CONFLICT, "move test: the robot moves; confirm with confirm: true"
            )
        try:
            result = runtime.move_test(body.delta_z_m)
        except TransitionRefused as exc:
            raise _refused(exc) from None
        return MoveTestOut(
            **{k: (None if isinstance(v, float) and v != v else v) for k, v in result.items()}
        )

    @router.get("/params", response_model=TunableParams)
    def get_params() -> TunableParams:
        """The controller and predictor parameters in force."""
        return runtime.params

    @router.put(
        "/params", response_model=TunableParams, dependencies=auth, responses=REFUSED | UNAUTHORIZED
    )
    def put_params(params: ParamsIn) -> TunableParams:
        """Replace all parameters; applied atomically between two frames. 422 names the field."""
        with params_lock:
            return set_params(params)

    @router.patch(
        "/params", response_model=TunableParams, dependencies=auth, responses=REFUSED | UNAUTHORIZED
    )
    def patch_params(changes: TunableParamsPatch) -> TunableParams:
        """Change some parameters, e.g. ``{"pid_kp": 0.8}``: the others keep their values.
        The result is validated whole and applied atomically between two frames; 422 names
        the field (an unknown name too). Returns all parameters now in force."""
        given = changes.model_dump(exclude_unset=True)
        with params_lock:
            try:
                merged = TunableParams.model_validate({**runtime.params.model_dump(), **given})
            except ValidationError as exc:
                raise _invalid(exc) from None
            return set_params(merged)

    def set_params(params: TunableParams) -> TunableParams:
        try:
            runtime.set_params(TunableParams.model_validate(params.model_dump()))
        except TransitionRefused as exc:
            raise _refused(exc) from None
        except (ValidationError, ValueError) as exc:
            raise _invalid(exc) from None
        return runtime.params

    @router.post(
        "/sim/throw",
        response_model=ThrowOut,
        dependencies=auth,
        responses=REFUSED | UNAUTHORIZED,
        tags=["simulated rig"],
    )
    def throw(body: ThrowIn | None = None) -> ThrowOut:
        """Throw a ball: a random human throw without a body, or the given release state.
        Refused (409) while a ball is in play. Armed and waiting, the answer's ``throw_id``
        names the record to poll (``GET /api/throws/{id}``) until it is ``over``."""
        try:
            used, throw_id = runtime.throw(None if body is None else body.to_throw())
        except TransitionRefused as exc:
            raise _refused(exc) from None
        shown = ThrowIn.from_throw(used) if isinstance(used, Throw) else body
        return ThrowOut(mode=runtime.state().mode, throw=shown, throw_id=throw_id)

    @router.put(
        "/sim/auto-throw",
        response_model=CommandResult,
        dependencies=auth,
        responses=REFUSED | UNAUTHORIZED,
        tags=["simulated rig"],
    )
    def auto_throw(body: AutoThrowIn) -> CommandResult:
        """Let the simulated rig throw by itself (``{"on": true}``), or stop it."""
        try:
            runtime.set_auto_throw(body.on)
        except TransitionRefused as exc:
            raise _refused(exc) from None
        return CommandResult(
            mode=runtime.state().mode, detail=f"auto-throw {'on' if body.on else 'off'}"
        )

    @router.post(
        "/sim/fault",
        response_model=CommandResult,
        dependencies=auth,
        responses=REFUSED | UNAUTHORIZED,
        tags=["simulated rig"],
    )
    def fault(body: FaultIn) -> CommandResult:
        """Inject faults, e.g. ``desync`` or ``drop:0.01,udp-loss:0.01``."""
        try:
            runtime.inject_fault(body.spec)
        except TransitionRefused as exc:
            raise _refused(exc) from None
        except ValueError as exc:  # FaultSpecError names the bad part
            raise _invalid(exc, ("body", "spec")) from None
        return CommandResult(mode=runtime.state().mode, detail=f"injected {body.spec}")

    return router
