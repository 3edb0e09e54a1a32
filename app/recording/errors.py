"""The errors of recording and reading recordings, each under ``core.errors.JugglerError``
and under the built-in base callers caught before it existed (``except ValueError`` still
catches a bad file or id)."""

from __future__ import annotations

from core.errors import JugglerError, LocatedError


class InvalidRecordingId(JugglerError, ValueError):
    """A recording id that cannot name a file in the folder (→ HTTP 400)."""


class RecordingNotFound(JugglerError, LookupError):
    """No finished recording with that id (→ HTTP 404): ``no recording 'id'``."""

    def __init__(self, recording_id: str) -> None:
        super().__init__(recording_id)
        self.recording_id = recording_id

    def __str__(self) -> str:
        return f"no recording {self.recording_id!r}"


class RecordingFileError(LocatedError, ValueError):
    """A file that is not a readable recording: ``file: problem`` (the file's path or name, or
    the flag that named it)."""


class InvalidMessage(JugglerError, ValueError):
    """A message that does not fit its channel's type; the message names the fields."""
