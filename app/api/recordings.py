"""Throw recordings over HTTP: list, download (streamed), delete (token).

Handlers are plain ``def`` (FastAPI's thread pool): listing reads file summaries from disk.
``InvalidRecordingId`` → 400, ``RecordingNotFound`` → 404, both with the reason in ``detail``.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Path, Response, status
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from app.recording.errors import InvalidRecordingId, RecordingNotFound
from app.recording.store import RecordingInfo, RecordingStore

MEDIA_TYPE = "application/octet-stream"  # MCAP has no registered media type


class RecordingOut(BaseModel):
    id: str = Field(description="recording id, the UTC start time, e.g. 20261215T023414Z")
    start_time: datetime = Field(description="UTC start of the run")
    duration_s: float = Field(description="first to last message, s")
    throws: int
    bounces: int
    size_bytes: int
    recovered: bool = Field(description="rescued from a file cut off by a crash")

    @classmethod
    def from_info(cls, info: RecordingInfo) -> RecordingOut:
        return cls(
            id=info.id,
            start_time=info.start_time,
            duration_s=info.duration_s,
            throws=info.throws,
            bounces=info.bounces,
            size_bytes=info.size_bytes,
            recovered=info.recovered,
        )


class _Error(BaseModel):
    detail: str


_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": _Error, "description": "malformed recording id"},
    404: {"model": _Error, "description": "no such recording"},
}


# What ``app.recordings.validate_id`` accepts, for the schema (no "..": a dot is never doubled).
RecordingId = Annotated[
    str,
    Path(json_schema_extra={"pattern": r"^[A-Za-z0-9](\.?[A-Za-z0-9_-])*\.?$", "maxLength": 128}),
]


def _http_error(exc: Exception) -> HTTPException:
    if isinstance(exc, InvalidRecordingId):
        return HTTPException(status.HTTP_400_BAD_REQUEST, detail=str(exc))
    return HTTPException(status.HTTP_404_NOT_FOUND, detail=str(exc))


def make_router(store: RecordingStore, require_token: Callable[..., Any]) -> APIRouter:
    router = APIRouter(prefix="/api/recordings", tags=["recordings"])

    @router.get("", response_model=list[RecordingOut])
    def list_recordings() -> list[RecordingOut]:
        """Finished recordings, newest first."""
        return [RecordingOut.from_info(i) for i in store.list()]

    @router.get(
        "/{recording_id}",
        response_class=FileResponse,
        responses=_ERRORS | {200: {"content": {MEDIA_TYPE: {}}, "description": "the .mcap file"}},
    )
    def download(recording_id: RecordingId) -> FileResponse:
        """The MCAP file, streamed, as an attachment named ``<id>.mcap``."""
        try:
            path = store.path(recording_id)
        except (InvalidRecordingId, RecordingNotFound) as exc:
            raise _http_error(exc) from None
        return FileResponse(path, media_type=MEDIA_TYPE, filename=f"{recording_id}.mcap")

    @router.delete(
        "/{recording_id}",
        status_code=status.HTTP_204_NO_CONTENT,
        dependencies=[Depends(require_token)],
        responses=_ERRORS | {401: {"model": _Error, "description": "missing or wrong token"}},
    )
    def delete(recording_id: RecordingId) -> Response:
        try:
            store.delete(recording_id)
        except (InvalidRecordingId, RecordingNotFound) as exc:
            raise _http_error(exc) from None
        return Response(status_code=status.HTTP_204_NO_CONTENT)

    return router


__all__ = ["MEDIA_TYPE", "RecordingOut", "make_router"]
