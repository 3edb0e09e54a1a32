"""Rescuing recordings cut off by a crash: one file at a time, into a new finished file.

A chunked file (the recorder's) is salvaged verbatim (``salvage``); any other is rewritten
record by record. Recovering writes the copy beside the cut-off file, so it needs free space
in the folder (up to the cut-off file's size); without it ``NoSpace`` is raised and the
file is left untouched (``WaitingForSpace`` says what waits and how much is free).
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import shutil
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO

from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from . import salvage
from .errors import RecordingFileError
from .layout import MCAP_MAGIC, PART_SUFFIX, RECORDING_SUFFIX, new_recording_id
from .reader import iter_complete_records
from .run_metadata import METADATA_START, REBUILT_METADATA, ThrowIndex, recovered_run

logger = logging.getLogger(__name__)

RECOVERY_SPACE_MARGIN = 2**20  # room for the recovered file's summary, metadata and index
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


class NoSpace(Exception):
    """The folder has no room for the recovered copy yet (nothing was changed)."""


@dataclass(frozen=True)
class RecoveryReport:
    """One cut-off recording rescued: ``messages`` complete messages copied."""

    id: str
    source_bytes: int
    output_bytes: int
    messages: int
    last_log_time_ns: int
    seconds: float


@dataclass(frozen=True)
class WaitingForSpace:
    """A cut-off recording left as it is until the folder has room for its recovered copy."""

    name: str
    needed_bytes: int
    free_bytes: int

    def __str__(self) -> str:
        return (
            f"{self.name} waits for free space: recovering it needs up to "
            f"{self.needed_bytes / 2**20:.1f} MB in the recordings folder, "
            f"{self.free_bytes / 2**20:.1f} MB are free; it is kept untouched until then"
        )


def needed_bytes(path: Path) -> int:
    """Free space recovering ``path`` may need: the salvaged copy is at most about as large."""
    try:
        return path.stat().st_size + RECOVERY_SPACE_MARGIN
    except OSError:
        return RECOVERY_SPACE_MARGIN


def set_aside(path: Path) -> Path:
    """Move an unusable file out of the way (kept for inspection, never listed)."""
    corrupt = path.with_name(path.name + ".corrupt")
    os.replace(path, corrupt)
    return corrupt


def recover_file(folder: Path, path: Path, recording_id: str) -> RecoveryReport | None:
    """Rescue one cut-off recording ``path`` of ``folder`` into ``<id>.mcap`` (chunks copied
    verbatim, else record by record); None when there is nothing to rescue or a live
    recorder holds it. Raises ``NoSpace`` (nothing changed) when the folder cannot hold the
    copy, ``RecordingFileError`` (the file set aside) when it is not a recording."""
    t0 = time.perf_counter()
    with open(path, "rb") as source:
        try:
            fcntl.flock(source.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return None  # a live recorder holds it
        source_bytes = os.fstat(source.fileno()).st_size
        if source_bytes > 0 and shutil.disk_usage(folder).free < needed_bytes(path):
            raise NoSpace
        if source.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            if source_bytes == 0:
                path.unlink()  # killed before the first byte reached the disk
                return None
            raise RecordingFileError(
                path.name, f"not an MCAP file; moved to {set_aside(path).name}"
            )
        source.seek(0)
        target = folder / f"{recording_id}{RECORDING_SUFFIX}"
        if path.name.endswith(PART_SUFFIX) and target.exists():
            recording_id = new_recording_id(folder, datetime.now(UTC))
            target = folder / f"{recording_id}{RECORDING_SUFFIX}"
        tmp = folder / f".{recording_id}.recovering"
        messages, last_ns = _copy(source, tmp, path)
    if messages == 0:
        tmp.unlink()
        _nothing_to_keep(path)
        return None
    os.replace(tmp, target)
    if path != target:
        path.unlink()
    report = RecoveryReport(
        recording_id,
        source_bytes,
        target.stat().st_size,
        messages,
        last_ns,
        time.perf_counter() - t0,
    )
    logger.warning(
        "recordings: recovered %s: %d messages from %d bytes in %.2f s",
        target.name,
        messages,
        source_bytes,
        report.seconds,
    )
    return report


def _copy(source: IO[bytes], tmp: Path, path: Path) -> tuple[int, int]:
    """The complete records of ``source`` into ``tmp``: chunks verbatim, else record by
    record; ``tmp`` is gone again after any failure."""
    try:
        try:
            return salvage.salvage_chunks(source, tmp, path.name)
        except salvage.NotChunked as exc:
            logger.info("recordings: %s: %s; re-writing it record by record", path.name, exc)
            source.seek(0)
            return _copy_records(source, tmp, path.name)
    except RecordingFileError as exc:
        tmp.unlink(missing_ok=True)
        raise RecordingFileError(
            exc.where, f"{exc.problem}; moved to {set_aside(path).name}"
        ) from None
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.errno in _NO_SPACE:  # filled up while copying: the source is intact
            raise NoSpace from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _nothing_to_keep(path: Path) -> None:
    """A cut-off file with no complete message: a .part is removed (cut before its first
    flush), a damaged .mcap set aside."""
    if path.name.endswith(PART_SUFFIX):
        path.unlink()
        logger.warning("recordings: %s held no complete message; removed", path.name)
    else:
        logger.warning(
            "recordings: %s held no complete message; moved to %s",
            path.name,
            set_aside(path).name,
        )


class _RecordCopy:
    """Rewrites the complete records of a cut-off file, one by one, into a new writer."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.header_seen = False
        self.schema_ids: dict[int, int] = {}
        self.channels: dict[int, tuple[int, str]] = {}
        self.index = ThrowIndex()
        self.start_meta: dict[str, str] = {}
        self.messages, self.first_ns, self.last_ns = 0, None, 0

    def take(self, record: object) -> bool:
        """Copy one record; False at the end of the data (no header first, or the footer)."""
        w = self.writer
        if isinstance(record, Header):
            w.start(profile=record.profile, library=record.library)
            self.header_seen = True
        elif not self.header_seen or isinstance(record, Footer):
            return False
        elif isinstance(record, Schema):
            self.schema_ids[record.id] = w.register_schema(
                record.name, record.encoding, record.data
            )
        elif isinstance(record, Channel):
            new_id = w.register_channel(
                record.topic,
                record.message_encoding,
                self.schema_ids.get(record.schema_id, 0),
                dict(record.metadata),
            )
            self.channels[record.id] = (new_id, record.topic)
        elif isinstance(record, Message):
            self._message(record)
        elif isinstance(record, Metadata):
            self._metadata(record)
        elif isinstance(record, Attachment):
            w.add_attachment(
                record.create_time, record.log_time, record.name, record.media_type, record.data
            )
        return True

    def _message(self, record: Message) -> None:
        if record.channel_id not in self.channels:
            return
        new_id, topic = self.channels[record.channel_id]
        self.writer.add_message(
            new_id, record.log_time, record.data, record.publish_time, record.sequence
        )
        self.messages += 1
        t = record.log_time
        self.first_ns = t if self.first_ns is None else min(self.first_ns, t)
        self.last_ns = max(self.last_ns, t)
        if topic == "/throw":  # a malformed event is kept, left out of the index
            self.index.add_json(t / 1e9, record.data)

    def _metadata(self, record: Metadata) -> None:
        if record.name in REBUILT_METADATA:
            return  # rewritten at the end from what was actually recovered
        if record.name == METADATA_START:
            self.start_meta = dict(record.metadata)
        self.writer.add_metadata(record.name, dict(record.metadata))


def _copy_records(source: IO[bytes], out_path: Path, recovered_from: str) -> tuple[int, int]:
    """Stream-read ``source`` into a new, finished MCAP file; returns (messages, last ns)."""
    with open(out_path, "wb") as out:
        copy = _RecordCopy(Writer(out, compression=CompressionType.ZSTD))
        for record in iter_complete_records(source):
            if not copy.take(record):
                break
        if not copy.header_seen:
            raise RecordingFileError(recovered_from, "not an MCAP file (no header)")
        first = copy.first_ns
        duration = 0.0 if first is None else (copy.last_ns - first) / 1e9
        for name, data in recovered_run(
            copy.index, copy.start_meta, copy.messages, duration, recovered_from
        ):
            copy.writer.add_metadata(name, data)
        copy.writer.finish()
        out.flush()
        os.fsync(out.fileno())
    return copy.messages, copy.last_ns
