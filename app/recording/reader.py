"""Reading recorded messages back: each ``juggler.*`` message validated through its channel's
type (``channels``), each with its run time; a cut-off file up to its last complete record."""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader

from .channels import RECORDED_CHANNELS, validate
from .errors import InvalidMessage, RecordingFileError
from .layout import MCAP_MAGIC
from .salvage import CORRUPT, RECORD_LIMIT, StrictReader, open_chunk

logger = logging.getLogger(__name__)


@dataclass
class LoadedRecording:
    """Messages ``(topic, t_s, payload)`` in file order; ``t_s`` is run time. ``juggler.*``
    payloads are validated (plain values, no ``t_mono``); others are the JSON objects read."""

    messages: list[tuple[str, float, dict]] = field(default_factory=list)
    complete: bool = True  # False: cut off, only complete records were read
    undecodable: int = 0  # not a JSON object
    invalid: dict[str, int] = field(default_factory=dict)  # topic → messages not fitting it


def has_footer(path: Path) -> bool:
    """True if the file ends in an MCAP footer and its summary section reads."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 2 * len(MCAP_MAGIC) + 20:
                return False
            f.seek(-len(MCAP_MAGIC), os.SEEK_END)
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return False
            f.seek(0)
            SeekingReader(f).get_summary()
            return True
    except (OSError, *CORRUPT):  # a footer or summary that does not parse: not complete
        return False


def iter_complete_records(stream: IO[bytes]) -> Iterator[Any]:
    """Every complete record of a possibly cut-off MCAP stream, chunks opened (CRC-checked).

    Stops quietly at the first incomplete or corrupt record (the cut).
    """
    reader = StreamReader(
        StrictReader(stream),  # type: ignore[arg-type]  # mcap needs only read()
        emit_chunks=True,
        record_size_limit=RECORD_LIMIT,
    )
    records = reader.records
    while True:
        try:
            record = next(records)
            opened = open_chunk(record) if isinstance(record, Chunk) else [record]
        except StopIteration:
            return
        except CORRUPT as exc:  # truncation shows as EndOfFile, struct.error, zstd errors …
            logger.debug("recordings: stream ends at %s: %s", type(exc).__name__, exc)
            return
        yield from opened


def _open(path: Path) -> IO[bytes]:
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise RecordingFileError(path, "not found") from None
    except IsADirectoryError:
        raise RecordingFileError(path, "is a directory, expected an .mcap file") from None
    except OSError as exc:
        raise RecordingFileError(path, f"cannot be read: {exc.strerror}") from None
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        f.close()
        raise RecordingFileError(path, "not an MCAP file (bad magic bytes)")
    f.seek(0)
    return f


def _messages(f: IO[bytes], path: Path, wanted: set[str], complete: bool):
    """``(topic, message)`` of the wanted topics, in file order."""
    if complete:
        try:
            return [
                (c.topic, m)
                for _, c, m in SeekingReader(f).iter_messages(
                    topics=list(wanted), log_time_order=False
                )
            ]
        except CORRUPT as exc:  # a corrupt chunk inside an otherwise complete file
            raise RecordingFileError(path, f"corrupt MCAP data: {exc}") from None
    items = []
    channels: dict[int, str] = {}
    for record in iter_complete_records(f):
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message) and channels.get(record.channel_id) in wanted:
            items.append((channels[record.channel_id], record))
    return items


def load_recording(path: str | Path, topics: Iterable[str]) -> LoadedRecording:
    """Decode the JSON messages of ``topics`` from a recording, in file order, each with its
    run time (``t_mono``; the log time in recordings made before it existed). Messages of a
    ``juggler.*`` channel that do not fit its type are counted in ``invalid``, left out.

    A cut-off file is read up to its last complete record (``complete=False``).
    Raises RecordingFileError naming the file when it is missing or not MCAP.
    """
    path = Path(path)
    out = LoadedRecording()
    with _open(path) as f:
        out.complete = has_footer(path)
        items = _messages(f, path, set(topics), out.complete)
    for topic, message in items:
        try:
            payload = json.loads(message.data)
        except ValueError:  # not JSON, or not UTF-8
            out.undecodable += 1
            continue
        if not isinstance(payload, dict):
            out.undecodable += 1
            continue
        t = run_time(payload, message.log_time)
        if topic in RECORDED_CHANNELS:
            try:
                payload = validate(topic, payload)
            except InvalidMessage:
                out.invalid[topic] = out.invalid.get(topic, 0) + 1
                continue
        out.messages.append((topic, t, payload))
    return out


def run_time(payload: dict, log_time_ns: int) -> float:
    """A message's run time (s): its ``t_mono``; a recording made before log times were the
    wall clock has none, and its log time is the run's monotonic clock."""
    t = payload.get("t_mono")
    if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t):
        return float(t)
    return log_time_ns / 1e9


@dataclass(frozen=True)
class RecordedMeasurement:
    """One ``/measurement``: run time (s), position (3,) m, covariance (3, 3) m² or None."""

    t: float
    p: npt.NDArray[np.float64]
    cov: npt.NDArray[np.float64] | None


def measurements_by_throw(
    loaded: LoadedRecording,
) -> tuple[dict[int, list[RecordedMeasurement]], int]:
    """``/measurement`` messages grouped by ``throw_id``, sorted by time; also the number of
    malformed ones left out (not a ``channels.Measurement``, or ``p`` not finite)."""
    out: dict[int, list[RecordedMeasurement]] = {}
    malformed = loaded.invalid.get("/measurement", 0)
    for topic, t, m in loaded.messages:
        if topic != "/measurement":
            continue
        p = np.asarray(m["p"], dtype=np.float64)
        if not np.all(np.isfinite(p)):
            malformed += 1
            continue
        c = np.asarray(m["cov"], dtype=np.float64).reshape(3, 3)
        out.setdefault(m["throw_id"], []).append(
            RecordedMeasurement(t, p, c if np.all(np.isfinite(c)) else None)
        )
    for rows in out.values():
        rows.sort(key=lambda m: m.t)
    return out, malformed
