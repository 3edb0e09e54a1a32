"""The recordings folder's layout: file names, suffixes and recording ids.

A finished recording is ``<id>.mcap``; one being written is ``<id>.mcap.part`` (locked with
``flock`` by the recorder). Ids are the UTC start time in ISO 8601 basic form,
``20261215T023414Z`` (``-2``, ``-3`` … on a collision).
"""

from __future__ import annotations

import re
from datetime import UTC, datetime
from pathlib import Path

from .errors import InvalidRecordingId

RECORDING_SUFFIX = ".mcap"
PART_SUFFIX = ".mcap.part"
MCAP_MAGIC = b"\x89MCAP0\r\n"

_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


def new_recording_id(directory: Path, started_utc: datetime) -> str:
    """A fresh id for a recording started at ``started_utc``, unique in ``directory``."""
    base = started_utc.astimezone(UTC).strftime("%Y%m%dT%H%M%SZ")
    candidate, n = base, 1
    while (directory / f"{candidate}{RECORDING_SUFFIX}").exists() or (
        directory / f"{candidate}{PART_SUFFIX}"
    ).exists():
        n += 1
        candidate = f"{base}-{n}"
    return candidate


def validate_id(recording_id: str) -> str:
    """Return the id if it can only name a file directly inside the folder, else raise."""
    if (
        not isinstance(recording_id, str)
        or not _ID_RE.fullmatch(recording_id)
        or ".." in recording_id
    ):
        raise InvalidRecordingId(
            f"invalid recording id {recording_id!r}: expected 1-128 characters from "
            "A-Z a-z 0-9 _ . - (no '..'), e.g. 20261215T023414Z"
        )
    return recording_id
