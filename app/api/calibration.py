"""Calibration from the dashboard: the dead-time experiment, calibration images, camera calibration.

The dead-time experiment runs on the running rig's own robot through the runtime (simulated or
real: the same step commands over the same link); the camera and robot-to-camera calibrations
are ``app.calibration``'s. Long work runs on a job thread; the client polls.

Files: uploaded images are stored in ``settings.server.calibration_dir`` under names the server
makes (camera + content hash), and looked up only by names matching ``IMAGE_NAME``, so no
request path ever reaches the file system outside that folder. Nothing follows a link planted
in the folder: an upload is written to a new file opened ``O_CREAT | O_EXCL | O_NOFOLLOW``
relative to the folder, then linked to its name (which never replaces an entry); the listing
and the lookups take only regular files, by ``lstat``.
"""

import hashlib
import logging
import os
import re
import secrets
import stat
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Protocol

from fastapi import (
    APIRouter,
    Depends,
    File,
    Form,
    HTTPException,
    Response,
    UploadFile,
    status,
)
from fastapi import Path as PathParam

from app.calibration import (
    RobotSamples,
    apply_calibration,
    calibrate_from_images,
    calibrate_robot_samples,
    current_calibration,
)
from app.guard import BODY_LIMIT_KEY
from app.state import TransitionRefused
from core.errors import JugglerError
from core.settings import Settings

from .control import REFUSED, UNAUTHORIZED
from .models import (
    IMAGE_NAME_PATTERN,
    CalibrationImage,
    CalibrationOverview,
    CameraCalibrationIn,
    DeadtimeIn,
    ErrorOut,
    JobOut,
    RobotCalibrationIn,
)

log = logging.getLogger(__name__)

MULTIPART_SLACK_BYTES = 64 * 1024  # the form's boundaries, headers and camera field
IMAGE_NAME = re.compile(IMAGE_NAME_PATTERN)  # group 1: the camera
_MAGIC = {b"\x89PNG\r\n\x1a\n": "png", b"\xff\xd8\xff": "jpg", b"BM": "bmp"}


class CalibrationJobs:
    """At most one running job per kind, each on its own thread; results kept for the page."""

    def __init__(self) -> None:
        self._jobs: dict[str, JobOut] = {}
        self._threads: dict[str, threading.Thread] = {}
        self._lock = threading.Lock()

    def get(self, kind: str) -> JobOut:
        return self._jobs.get(kind) or JobOut(
            kind=kind, status="idle", started_at=None, finished_at=None
        )

    def start(self, kind: str, work: Callable[[], dict[str, Any]]) -> JobOut:
        with self._lock:
            if self.get(kind).status == "running":
                raise HTTPException(status.HTTP_409_CONFLICT, f"a {kind} job is already running")
            job = JobOut(kind=kind, status="running", started_at=time.time(), finished_at=None)
            self._jobs[kind] = job
            th = threading.Thread(
                target=self._run, args=(kind, work), name=f"calib-{kind}", daemon=True
            )
            self._threads[kind] = th
        th.start()
        return job

    def _run(self, kind: str, work: Callable[[], dict[str, Any]]) -> None:
        started = self._jobs[kind].started_at
        try:
            result = work()
            done = JobOut(
                kind=kind, status="done", started_at=started, finished_at=time.time(), result=result
            )
        except Exception as exc:  # the job's failure is the job's result, shown to the operator
            log.exception("calibration job %s failed", kind)
            done = JobOut(
                kind=kind,
                status="failed",
                started_at=started,
                finished_at=time.time(),
                error=f"{type(exc).__name__}: {exc}",
            )
        self._jobs[kind] = done

    def join(self, timeout_s: float = 5.0) -> None:
        for th in list(self._threads.values()):
            th.join(timeout=timeout_s)
        self._threads.clear()


class ExperimentRuntime(Protocol):
    """The part of ``app.runtime.Runtime`` the experiments use."""

    @property
    def settings(self) -> Settings: ...

    def check_move(self, what: str) -> None: ...
    def deadtime_experiment(self, steps: int, delta_z_m: float) -> Any: ...
    def robot_camera_tour(self, ball_placed: bool) -> Any: ...


def image_path(folder: Path, name: str) -> Path:
    """The file of an uploaded image; 400 for a malformed name, 404 for an unknown one."""
    if not IMAGE_NAME.fullmatch(name):
        raise HTTPException(
            status.HTTP_400_BAD_REQUEST,
            f"bad image name {name[:80]!r}: expected <camera>-<16 hex>.png|jpg|bmp",
        )
    path = folder / name
    try:
        regular = stat.S_ISREG(os.lstat(path).st_mode)  # a link is not one of ours
    except OSError:
        regular = False
    if not regular:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no calibration image {name!r}")
    return path


def list_images(folder: Path) -> list[CalibrationImage]:
    """The stored images: regular files named like ours (links are not followed, nor listed)."""
    try:
        entries = sorted(os.scandir(folder), key=lambda e: e.name)
    except (FileNotFoundError, NotADirectoryError):
        return []
    out = []
    for entry in entries:
        m = IMAGE_NAME.fullmatch(entry.name)
        if m and entry.is_file(follow_symlinks=False):
            size = entry.stat(follow_symlinks=False).st_size
            out.append(CalibrationImage(name=entry.name, size_bytes=size, camera=m[1]))
    return out


class NameTaken(JugglerError):
    """Something that is not a regular file (a link, a folder) has the image's name."""


def store_image(folder: Path, name: str, data: bytes) -> bool:
    """Write ``data`` as ``folder/name``, following and replacing nothing; False when that
    image is already stored (names are content hashes).

    The bytes go to a new hidden file opened ``O_CREAT | O_EXCL | O_NOFOLLOW`` relative to the
    folder, which ``link`` then gives its name: the name appears complete or not at all, and an
    entry already there (a planted link too) is never written through or replaced.
    """
    folder.mkdir(parents=True, exist_ok=True)
    dir_fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        tmp = f".{name}.{secrets.token_hex(4)}.part"
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
        fd = os.open(tmp, flags, 0o644, dir_fd=dir_fd)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd, follow_symlinks=False)
            except FileExistsError:
                existing = os.stat(name, dir_fd=dir_fd, follow_symlinks=False)
                if stat.S_ISREG(existing.st_mode):
                    return False
                raise NameTaken(name) from None
        finally:
            os.unlink(tmp, dir_fd=dir_fd)
    finally:
        os.close(dir_fd)
    return True


def _image_kind(data: bytes) -> str:
    for magic, ext in _MAGIC.items():
        if data.startswith(magic):
            return ext
    raise _unprocessable("file", "not a PNG, JPEG or BMP image")


def _unprocessable(field: str, msg: str) -> HTTPException:
    """422 in FastAPI's own shape (``detail: [{loc, msg, type}]``), as the schema documents."""
    return HTTPException(
        status.HTTP_422_UNPROCESSABLE_CONTENT,
        [{"loc": ["body", field], "msg": msg, "type": "value_error"}],
    )


def make_router(
    runtime: ExperimentRuntime, require_token: Callable[..., None], jobs: CalibrationJobs
) -> APIRouter:
    """Calibration on ``runtime`` (its settings change with parameters: read them per call)."""
    router = APIRouter(prefix="/api/calibration", tags=["calibration"])
    auth = [Depends(require_token)]

    def settings_of() -> Settings:
        return runtime.settings

    max_image = settings_of().server.max_upload_bytes
    cameras = [c.name for c in settings_of().camera_rig.cameras]  # fixed: documented as enum

    def folder() -> Path:
        return settings_of().server.calibration_dir.expanduser().resolve()

    def camera_names() -> tuple[str, ...]:
        return tuple(c.name for c in settings_of().camera_rig.cameras)

    @router.get("", response_model=CalibrationOverview)
    def overview() -> CalibrationOverview:
        """Everything the page's calibration steps show: cameras, images, both jobs."""
        file = settings_of().camera_rig.calibration_file
        return CalibrationOverview(
            cameras=list(camera_names()),
            images=list_images(folder()),
            deadtime=jobs.get("deadtime"),
            camera=jobs.get("camera"),
            robot=jobs.get("robot"),
            calibration_file=None if file is None else str(file),
        )

    @router.get("/deadtime", response_model=JobOut)
    def deadtime_status() -> JobOut:
        """The last dead-time experiment: running, or its result (dead time, T_0, spread)."""
        return jobs.get("deadtime")

    @router.post(
        "/deadtime",
        response_model=JobOut,
        status_code=202,
        dependencies=auth,
        responses=REFUSED | UNAUTHORIZED,
    )
    def deadtime_start(body: DeadtimeIn | None = None) -> JobOut:
        """Start the dead-time experiment: step commands of δz from where the racket stands,
        timed on the controller's IPOC in RIst (SPEC Sec. 4.3). The robot moves: it must be
        disarmed with the link up. Poll GET for the result."""
        body = body if body is not None else DeadtimeIn()
        try:
            runtime.check_move("dead-time experiment")
        except TransitionRefused as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
        dz = settings_of().controller.delta_z_m
        return jobs.start("deadtime", lambda: runtime.deadtime_experiment(body.steps, dz).to_dict())

    @router.get("/images", response_model=list[CalibrationImage])
    def images() -> list[CalibrationImage]:
        """Uploaded calibration images (chessboard views)."""
        return list_images(folder())

    @router.post(
        "/images",
        response_model=CalibrationImage,
        status_code=201,
        dependencies=auth,
        responses=UNAUTHORIZED
        | {
            200: {"model": CalibrationImage, "description": "this image was already stored"},
            409: {"model": ErrorOut, "description": "its name is taken by a non-file (a link)"},
            413: {"model": ErrorOut, "description": "the image is too large"},
        },
        openapi_extra={BODY_LIMIT_KEY: max_image + MULTIPART_SLACK_BYTES},
    )
    def upload_image(
        camera: Annotated[
            str, Form(description="which camera took it", json_schema_extra={"enum": cameras})
        ],
        file: Annotated[UploadFile, File(description="PNG, JPEG or BMP (server.max_upload_bytes)")],
        response: Response,
    ) -> CalibrationImage:
        """Store one chessboard image; the server names it ``<camera>-<hash>.<ext>``."""
        if camera not in camera_names():
            raise _unprocessable(
                "camera", f"expected one of {', '.join(camera_names())}, got {camera[:40]!r}"
            )
        data = file.file.read(max_image + 1)
        if len(data) > max_image:
            raise HTTPException(
                status.HTTP_413_CONTENT_TOO_LARGE, f"file: larger than {max_image} bytes"
            )
        ext = _image_kind(data)
        name = f"{camera}-{hashlib.sha256(data).hexdigest()[:16]}.{ext}"
        try:
            if not store_image(folder(), name, data):
                response.status_code = status.HTTP_200_OK
        except NameTaken:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"the calibration folder has an entry {name!r} that is not an image file "
                "(a link?); remove it",
            ) from None
        return CalibrationImage(name=name, size_bytes=len(data), camera=camera)

    @router.delete(
        "/images/{name}",
        status_code=204,
        dependencies=auth,
        responses=UNAUTHORIZED
        | {
            400: {"model": ErrorOut, "description": "not a name the server makes"},
            404: {"model": ErrorOut, "description": "no such image"},
        },
    )
    def delete_image(
        name: Annotated[str, PathParam(json_schema_extra={"pattern": IMAGE_NAME_PATTERN})],
    ) -> None:
        image_path(folder(), name).unlink()

    @router.get("/camera", response_model=JobOut)
    def camera_status() -> JobOut:
        """The last camera calibration: running, or its result (intrinsics, baseline, errors)."""
        return jobs.get("camera")

    @router.post(
        "/camera",
        response_model=JobOut,
        status_code=202,
        dependencies=auth,
        responses=REFUSED
        | UNAUTHORIZED
        | {404: {"model": ErrorOut, "description": "a named image is not stored"}},
    )
    def camera_start(body: CameraCalibrationIn) -> JobOut:
        """Calibrate the cameras from uploaded images (all of them unless named)."""
        base = folder()
        names = body.images or [i.name for i in list_images(base)]
        paths = [image_path(base, n) for n in names]
        if not paths:
            raise HTTPException(status.HTTP_409_CONFLICT, "no calibration images uploaded yet")
        settings = settings_of()
        by_camera: dict[str, list[Path]] = {c: [] for c in camera_names()}
        for p in paths:
            by_camera.setdefault(p.name.split("-", 1)[0], []).append(p)
        board = (body.board_cols, body.board_rows, body.square_m)
        return jobs.start(
            "camera", lambda: dict(calibrate_from_images(settings, by_camera, board, base))
        )

    def apply(kind: str, what: str) -> JobOut:
        job = jobs.get(kind)
        if job.status != "done" or job.result is None:
            raise HTTPException(
                status.HTTP_409_CONFLICT, f"no finished {what} to apply (job is {job.status})"
            )
        written = apply_calibration(settings_of(), job.result, folder())
        return job.model_copy(update={"result": {**job.result, "applied_to": str(written)}})

    @router.post(
        "/camera/apply",
        response_model=JobOut,
        dependencies=auth,
        responses=REFUSED | UNAUTHORIZED,
    )
    def camera_apply() -> JobOut:
        """Write the last successful camera calibration to the calibration file."""
        return apply("camera", "camera calibration")

    @router.get("/robot", response_model=JobOut)
    def robot_status() -> JobOut:
        """The last robot-to-camera calibration: running, or its result (cameras' world
        pose, the fit's RMS over the poses)."""
        return jobs.get("robot")

    @router.post(
        "/robot",
        response_model=JobOut,
        status_code=202,
        dependencies=auth,
        responses=REFUSED | UNAUTHORIZED,
    )
    def robot_start(body: RobotCalibrationIn) -> JobOut:
        """The robot-to-camera calibration: the robot, disarmed, tours 18 level poses of the
        work zone by itself with a ball lying on the racket (``ball_placed: true``); the
        ball's pixels and the robot's RIst at each pose give both cameras' world pose. Apply
        the result with ``POST …/robot/apply``; it is used from the next start."""
        if not body.ball_placed:
            raise HTTPException(
                status.HTTP_409_CONFLICT, "put a ball on the racket first, then ball_placed: true"
            )
        try:
            runtime.check_move("robot-to-camera calibration")
        except TransitionRefused as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
        settings = settings_of()

        def work() -> dict[str, Any]:
            T, left, right = runtime.robot_camera_tour(ball_placed=True)
            calib, summary = calibrate_robot_samples(
                current_calibration(settings),
                RobotSamples(T, left, right),
                settings.ball.radius_m,
            )
            return {**summary, "poses": len(T), "calibration": calib.to_json()}

        return jobs.start("robot", work)

    @router.post(
        "/robot/apply",
        response_model=JobOut,
        dependencies=auth,
        responses=REFUSED | UNAUTHORIZED,
    )
    def robot_apply() -> JobOut:
        """Write the last successful robot-to-camera calibration to the calibration file."""
        return apply("robot", "robot-to-camera calibration")

    return router
