"""One recording being written (the writer thread only): the ``.part`` file, locked while it
is written, its schemas and channels, flushes, and the run summary that finishes it."""

from __future__ import annotations

import fcntl
import json
import os
from datetime import datetime
from pathlib import Path
from typing import IO

from mcap.writer import CompressionType, Writer

from core.settings import Settings

from .channels import (
    DERIVED_CHANNELS,
    IMAGE_CHANNELS,
    IMAGE_SCHEMA,
    RECORDED_CHANNELS,
    SCHEMAS,
    schema_name,
)
from .encoding import RunClock, meta_text
from .foxglove_scene import SceneBuilder
from .layout import PART_SUFFIX, RECORDING_SUFFIX, new_recording_id
from .run_metadata import METADATA_START, ThrowIndex, finished_run

PROFILE = "juggler"
LIBRARY = "juggler-recorder"


def open_output(path: Path) -> IO[bytes]:
    """Open a new recording file (tests replace this to simulate a full disk)."""
    return open(path, "xb")


class RunFile:
    """One recording being written (writer thread only)."""

    def __init__(
        self,
        directory: Path,
        started_utc: datetime,
        meta: dict,
        clock: RunClock,
        rig: Settings,
        images: bool,
    ) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        self.id = new_recording_id(directory, started_utc)
        self.part_path = directory / f"{self.id}{PART_SUFFIX}"
        self.final_path = directory / f"{self.id}{RECORDING_SUFFIX}"
        self.started_utc = started_utc
        self.clock = clock
        self.index = ThrowIndex()
        self.scene = SceneBuilder(rig)
        self.messages = 0
        self.first_ns: int | None = None
        self.last_ns = 0
        self._stream = open_output(self.part_path)
        try:
            # held while writing: recovery skips a locked .part (a live recording)
            fcntl.flock(self._stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            self._writer = Writer(self._stream, compression=CompressionType.ZSTD)
            self._writer.start(profile=PROFILE, library=LIBRARY)
            meta_strings = {str(k): meta_text(v) for k, v in meta.items()}
            meta_strings["start_utc"] = started_utc.isoformat()
            self._writer.add_metadata(METADATA_START, meta_strings)
            self._register(images)
            self.flush()
        except BaseException:
            self._stream.close()
            raise

    def _register(self, images: bool) -> None:
        self._channels: dict[str, int] = {}
        schema_ids: dict[str, int] = {}
        topics = {topic: schema_name(t) for topic, t in RECORDED_CHANNELS.items()}
        if images:
            topics.update(dict.fromkeys(IMAGE_CHANNELS.values(), IMAGE_SCHEMA))
        topics.update(DERIVED_CHANNELS)
        for topic, name in topics.items():
            if name not in schema_ids:
                schema = json.dumps(SCHEMAS[name], separators=(",", ":"))
                schema_ids[name] = self._writer.register_schema(name, "jsonschema", schema.encode())
            self._channels[topic] = self._writer.register_channel(topic, "json", schema_ids[name])

    @property
    def empty(self) -> bool:
        """No throw: the loop never tracked a ball (a ball seen rolling on the floor while
        waiting is none), so the listing would show 0 throws and nothing to open it for."""
        return self.index.throws == 0

    def add(self, topic: str, log_ns: int, data: bytes) -> None:
        self._writer.add_message(self._channels[topic], log_ns, data, log_ns)
        self.messages += 1
        if self.first_ns is None:
            self.first_ns = log_ns
        self.last_ns = max(self.last_ns, log_ns)

    def flush(self) -> int:
        """Close the chunk, write it out and fsync; returns the file size in bytes."""
        self._writer.flush()
        os.fsync(self._stream.fileno())
        return self._stream.tell()

    def finish(self, ended_utc: datetime, dropped: int) -> int:
        duration = 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / 1e9
        for name, data in finished_run(
            self.index,
            self.started_utc,
            ended_utc,
            duration,
            self.messages,
            dropped,
            self.clock.offset_ns,
        ):
            self._writer.add_metadata(name, data)
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        size = self._stream.tell()
        self._stream.close()
        os.replace(self.part_path, self.final_path)
        return size

    def discard(self) -> None:
        """Close and delete the file (an empty run)."""
        self._stream.close()
        self.part_path.unlink(missing_ok=True)

    def abandon(self) -> None:
        """Close without finishing (after a write error); the .part stays for recovery."""
        try:
            self._stream.close()
        except OSError:
            pass
