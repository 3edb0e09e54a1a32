"""The recordings folder: listing, deletion, safe paths, and starting crash recovery.

The folder's layout (names, ids) is ``layout``'s; rescuing a cut-off file is ``recovery``'s.
When the folder is too full to recover a file, the store says so — what waits, how much is
free — in ``waiting`` and the log; the server retries until there is room.
"""

from __future__ import annotations

import logging
import shutil
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from mcap.reader import SeekingReader

from . import recovery
from .errors import InvalidRecordingId, RecordingFileError, RecordingNotFound
from .layout import PART_SUFFIX, RECORDING_SUFFIX, validate_id
from .reader import has_footer
from .run_metadata import METADATA_RECOVERY, METADATA_RUN, METADATA_START, ThrowIndex
from .salvage import CORRUPT

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecordingInfo:
    """One finished recording as the listing shows it."""

    id: str
    start_time: datetime  # UTC
    duration_s: float
    throws: int
    bounces: int
    size_bytes: int
    recovered: bool


class RecordingStore:
    """The recordings folder. Thread-safe; listing caches per file (size, mtime)."""

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[tuple[int, int], RecordingInfo]] = {}
        self.waiting: tuple[recovery.WaitingForSpace, ...] = ()  # after recover_incomplete()

    # -- ids and paths ---------------------------------------------------------------

    def path(self, recording_id: str) -> Path:
        """Path of a finished recording; InvalidRecordingId / RecordingNotFound."""
        validate_id(recording_id)
        path = self.dir / f"{recording_id}{RECORDING_SUFFIX}"
        try:
            resolved = path.resolve(strict=True)
        except (FileNotFoundError, NotADirectoryError):
            raise RecordingNotFound(recording_id) from None
        # a symlink leading out of the folder is not one of ours
        if resolved.parent != self.dir.resolve() or not resolved.is_file():
            raise RecordingNotFound(recording_id)
        return resolved

    def delete(self, recording_id: str) -> None:
        path = self.path(recording_id)
        try:
            path.unlink()
        except FileNotFoundError:
            raise RecordingNotFound(recording_id) from None
        with self._lock:
            self._cache.pop(recording_id, None)

    # -- listing -----------------------------------------------------------------------

    def list(self) -> list[RecordingInfo]:
        """Finished, readable recordings, newest first (cut-off files wait for recovery)."""
        if not self.dir.is_dir():
            return []
        out = []
        for path in self.dir.iterdir():
            if not path.name.endswith(RECORDING_SUFFIX) or not path.is_file():
                continue
            recording_id = path.name[: -len(RECORDING_SUFFIX)]
            try:
                validate_id(recording_id)
                info = self.info(recording_id)
            except (InvalidRecordingId, RecordingNotFound, RecordingFileError) as exc:
                logger.debug("recordings: skipping %s: %s", path.name, exc)
                continue
            out.append(info)
        out.sort(key=lambda i: (i.start_time, i.id), reverse=True)
        return out

    def info(self, recording_id: str) -> RecordingInfo:
        path = self.path(recording_id)
        st = path.stat()
        key = (st.st_size, st.st_mtime_ns)
        with self._lock:
            cached = self._cache.get(recording_id)
        if cached is not None and cached[0] == key:
            return cached[1]
        info = self._read_info(recording_id, path, st.st_size, st.st_mtime)
        with self._lock:
            self._cache[recording_id] = (key, info)
        return info

    @staticmethod
    def _read_info(recording_id: str, path: Path, size: int, mtime: float) -> RecordingInfo:
        try:
            with open(path, "rb") as f:
                reader = SeekingReader(f)
                summary = reader.get_summary()
                if summary is None:
                    raise RecordingFileError(path.name, "no summary (cut off?)")
                meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                run = meta.get(METADATA_RUN)
                stats = summary.statistics
                if run is not None:
                    duration = float(run.get("duration_s", "0") or 0.0)
                    throws, bounces = int(run.get("throws", 0)), int(run.get("bounces", 0))
                    recovered = run.get("recovered") == "true"
                else:  # a recording from another tool: count /throw events ourselves
                    duration = (
                        0.0
                        if stats is None
                        else (stats.message_end_time - stats.message_start_time) / 1e9
                    )
                    index = ThrowIndex()
                    for _, _, message in reader.iter_messages(topics=["/throw"]):
                        index.add_json(message.log_time / 1e9, message.data)
                    throws, bounces = index.throws, index.bounces
                    recovered = METADATA_RECOVERY in meta
        except RecordingFileError:
            raise
        except (*CORRUPT, KeyError, IndexError) as exc:  # corrupt bytes, anywhere in mcap
            raise RecordingFileError(path.name, f"not a readable MCAP file: {exc}") from None
        start = _parse_start(run, meta.get(METADATA_START), recording_id, mtime)
        return RecordingInfo(recording_id, start, duration, throws, bounces, size, recovered)

    # -- crash recovery ----------------------------------------------------------------

    def recover_incomplete(self) -> list[recovery.RecoveryReport]:
        """Rescue recordings cut off by a crash: every unlocked ``.part`` and every ``.mcap``
        without a valid footer is stream-read into a new, finished file marked recovered.
        Those the folder has no room for yet are left untouched and listed in ``waiting``."""
        self.waiting = ()
        if not self.dir.is_dir():
            return []
        reports = []
        waiting = []
        for path in sorted(self.dir.iterdir()):
            if path.name.endswith(PART_SUFFIX):
                recording_id = path.name[: -len(PART_SUFFIX)]
            elif path.name.endswith(RECORDING_SUFFIX) and not has_footer(path):
                recording_id = path.name[: -len(RECORDING_SUFFIX)]
            else:
                continue
            try:
                validate_id(recording_id)
                report = recovery.recover_file(self.dir, path, recording_id)
            except recovery.NoSpace:
                shortage = recovery.WaitingForSpace(
                    path.name, recovery.needed_bytes(path), shutil.disk_usage(self.dir).free
                )
                logger.warning("recordings: %s", shortage)
                waiting.append(shortage)
                continue
            except (InvalidRecordingId, RecordingFileError, OSError) as exc:
                logger.error("recordings: cannot recover %s: %s", path.name, exc)
                continue
            if report is not None:
                reports.append(report)
        self.waiting = tuple(waiting)
        return reports


def _parse_start(
    run: dict | None, start_meta: dict | None, recording_id: str, mtime: float
) -> datetime:
    for text in ((run or {}).get("start_utc"), (start_meta or {}).get("start_utc")):
        if text:
            try:
                return datetime.fromisoformat(text).astimezone(UTC)
            except ValueError:
                pass
    try:
        return datetime.strptime(recording_id[:16], "%Y%m%dT%H%M%SZ").replace(tzinfo=UTC)
    except ValueError:
        return datetime.fromtimestamp(mtime, UTC)
