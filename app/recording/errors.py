"""The errors of recording and reading recordings, each under ``core.errors.JugglerError``
and under the built-in base callers caught before it existed (``except ValueError`` still
catches a bad file or id)."""

from __future__ import annotations

from core.errors import JugglerError


class InvalidRecordingId(JugglerError, ValueError):
    """A recording id that cannot name a file in the folder (→ HTTP 400)."""


class RecordingNotFound(JugglerError, LookupError):
    """No finished recording with that id (→ HTTP 404)."""


class RecordingFileError(JugglerError, ValueError):
    """A file that is not a readable recording; the message names the file and the problem."""


class InvalidMessage(JugglerError, ValueError):
    """A message that does not fit its channel's type; the message names the fields."""
