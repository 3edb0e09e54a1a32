"""Rescue a cut-off chunked MCAP file without re-encoding it.

mcap's own ``StreamReader`` walks the records (chunks emitted whole); mcap decompresses each
chunk and checks its CRC (``get_chunk_data_stream``). The complete records before the first
incomplete or corrupt one are copied verbatim — their offsets stay valid — and a new summary
(schemas, channels, statistics, chunk, metadata and attachment indexes) and footer are
written after them, so any MCAP reader can seek in the result. A chunk's message counts come
from its message indexes once a complete record follows them; mcap's ``breakup_chunk`` opens
a chunk record by record only when it must (the first, one with a new channel or ``/throw``
events, the last). Files with messages outside chunks raise ``NotChunked``; ``recovery``
then rewrites them record by record.
"""

from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream

from .errors import RecordingFileError
from .layout import MCAP_MAGIC
from .run_metadata import METADATA_START, REBUILT_METADATA, ThrowIndex, recovered_run

logger = logging.getLogger(__name__)

RECORD_LIMIT = 512 * 2**20  # a record larger than this in a recording is corruption
# how a damaged record shows in mcap's readers: a short read, bad lengths or strings, a
# failed CRC (a ValueError), a broken zstd or lz4 frame
CORRUPT = (McapError, ValueError, struct.error, zstandard.ZstdError, RuntimeError)
_OPCODES: dict[type, int] = {
    Header: Opcode.HEADER,
    Chunk: Opcode.CHUNK,
    MessageIndex: Opcode.MESSAGE_INDEX,
    Metadata: Opcode.METADATA,
    Attachment: Opcode.ATTACHMENT,
    Message: Opcode.MESSAGE,
    Schema: Opcode.SCHEMA,
    Channel: Opcode.CHANNEL,
}


class NotChunked(Exception):
    """The file has records the verbatim salvage cannot index (e.g. unchunked messages)."""


class _Stop(Exception):
    """The data section ends before this record (cut off, corrupt, or the summary)."""


class StrictReader:
    """A recording file as mcap's readers read it: counts the offset; a read past the end
    (a cut-off record, or a corrupt length) is the end of the file, not a huge allocation."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.offset = f.tell()
        self._size = os.fstat(f.fileno()).st_size

    def read(self, n: int = -1) -> bytes:
        if n > self._size - self.offset:
            raise EndOfFile()  # the record is cut off: the data section ends before it
        data = self._f.read(n)
        if 0 < n != len(data):
            raise EndOfFile()
        self.offset += len(data)
        return data


def _bounded(chunk: Chunk) -> Chunk:
    if chunk.uncompressed_size > RECORD_LIMIT:
        raise ValueError(f"chunk claims {chunk.uncompressed_size} bytes uncompressed")
    return chunk


def check_chunk(chunk: Chunk) -> None:
    """Raise one of ``CORRUPT`` unless the chunk decompresses (by mcap) to the size its
    header gives and matches its CRC."""
    _, size = get_chunk_data_stream(_bounded(chunk), validate_crc=True)
    if size != chunk.uncompressed_size:
        raise ValueError(f"chunk is {size} bytes, its header says {chunk.uncompressed_size}")


def open_chunk(chunk: Chunk) -> list[Any]:
    """The schemas, channels and messages of one chunk, decompressed and CRC-checked by
    mcap; one of ``CORRUPT`` when it is damaged."""
    return breakup_chunk(_bounded(chunk), validate_crc=True)


class _Salvage:
    """What the salvage learns from the records, and where the copied data section ends."""

    def __init__(self, source: IO[bytes], recovered_from: str) -> None:
        self._fd = source.fileno()
        self._name = recovered_from
        self.header_seen = False
        self.data_end = len(MCAP_MAGIC)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.counts: dict[int, int] = {}
        self.throw_channels: set[int] = set()
        self.index = ThrowIndex()
        self.start_meta: dict[str, str] = {}
        self.chunks: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.attachment_indexes: list[AttachmentIndex] = []
        self._pending: _PendingChunk | None = None

    def take(self, record: Any, start: int, end: int) -> None:
        """One complete record at ``start``..``end`` of the source; raises ``_Stop``."""
        if os.pread(self._fd, 1, start) != bytes([_OPCODES.get(type(record), 0)]):
            raise _Stop("a record mcap's reader skips (unknown) or a summary record")
        if not self.header_seen and not isinstance(record, Header):
            raise RecordingFileError(self._name, "not an MCAP file (no header)")
        if isinstance(record, MessageIndex):
            self._message_index(record, start, end)
            return
        self.close_chunk(at_end=False)
        if isinstance(record, Header):
            self.header_seen = True
        elif isinstance(record, Chunk):
            self._chunk(record, start, end)
        elif isinstance(record, Metadata):
            if record.name == METADATA_START:
                self.start_meta = dict(record.metadata)
            if record.name not in REBUILT_METADATA:
                self.metadata_indexes.append(MetadataIndex(start, end - start, record.name))
        elif isinstance(record, Attachment):
            self.attachment_indexes.append(
                AttachmentIndex(
                    offset=start,
                    length=end - start,
                    log_time=record.log_time,
                    create_time=record.create_time,
                    data_size=len(record.data),
                    name=record.name,
                    media_type=record.media_type,
                )
            )
        else:  # a message, schema or channel outside chunks
            raise NotChunked("records outside chunks")
        self.data_end = end

    def _message_index(self, record: MessageIndex, start: int, end: int) -> None:
        pending = self._pending
        if pending is None:
            raise _Stop("a message index after no chunk")
        pending.index.message_index_offsets[record.channel_id] = start
        pending.index.message_index_length += end - start
        pending.indexed[record.channel_id] = len(record.records)
        self.data_end = end

    def _chunk(self, chunk: Chunk, start: int, end: int) -> None:
        """Check the chunk (mcap decompresses it and checks its CRC); what it holds is
        taken in once its message indexes have been read (``close_chunk``)."""
        try:
            check_chunk(chunk)
        except CORRUPT as exc:
            raise _Stop(f"chunk at {start}: {exc}") from None
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=start,
            chunk_length=end - start,
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=len(chunk.data),
            uncompressed_size=chunk.uncompressed_size,
        )
        self.chunks.append(index)
        self._pending = _PendingChunk(chunk, index)

    def close_chunk(self, at_end: bool) -> None:
        """Take in the last chunk. Followed by a complete record, its message indexes are
        all there (the writer writes them together): they give the message counts, unless
        the chunk must be opened anyway (no indexes, a channel not seen yet, ``/throw``
        events for the index). At the end of the copy the chunk is opened, and indexes cut
        off are left out (readers then scan the chunk)."""
        pending, self._pending = self._pending, None
        if pending is None:
            return
        indexed = pending.indexed
        if (
            not at_end
            and indexed
            and not (indexed.keys() - self.channels.keys() or indexed.keys() & self.throw_channels)
        ):
            self._add_counts(indexed)
            return
        try:
            in_chunk = self._open(pending)
        except CORRUPT as exc:  # records that do not parse inside a chunk that decompressed
            self.chunks.remove(pending.index)
            self.data_end = pending.index.chunk_start_offset
            if at_end:
                return
            raise _Stop(f"chunk at {self.data_end}: {exc}") from None
        if set(indexed) != in_chunk:
            pending.index.message_index_offsets.clear()
            pending.index.message_index_length = 0
            if at_end:
                self.data_end = pending.index.chunk_start_offset + pending.index.chunk_length

    def _open(self, pending: _PendingChunk) -> set[int]:
        """Take in what the chunk holds, all or nothing; returns its channels with messages."""
        records = open_chunk(pending.chunk)  # checked already: it opens
        schemas = {r.id: r for r in records if isinstance(r, Schema)}
        channels = {r.id: r for r in records if isinstance(r, Channel)}
        throw_channels = self.throw_channels | {
            c.id for c in channels.values() if c.topic == "/throw"
        }
        counts: dict[int, int] = {}
        for r in records:
            if isinstance(r, Message):
                counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
                if r.channel_id in throw_channels:
                    self.index.add_json(r.log_time / 1e9, r.data)  # kept in the file even if not
        self.schemas.update(schemas)
        self.channels.update(channels)
        self.throw_channels = throw_channels
        self._add_counts(counts)
        return set(counts)

    def _add_counts(self, counts: dict[int, int]) -> None:
        for channel_id, count in counts.items():
            self.counts[channel_id] = self.counts.get(channel_id, 0) + count

    def check_summary(self) -> None:
        """Every channel with messages, and every schema a channel names, has its record
        (else ``NotChunked``: the record-by-record copy re-registers them)."""
        missing = self.counts.keys() - self.channels.keys()
        schemas = {c.schema_id for c in self.channels.values()} - {0} - self.schemas.keys()
        if missing or schemas:
            raise NotChunked("a channel or schema record is in no chunk read")


@dataclass
class _PendingChunk:
    """The last chunk read, and the message counts of the indexes read after it."""

    chunk: Chunk
    index: ChunkIndex
    indexed: dict[int, int] = field(default_factory=dict)


def salvage_chunks(source: IO[bytes], out_path: Path, recovered_from: str) -> tuple[int, int]:
    """Copy the complete records of ``source`` into ``out_path`` and give it a new summary;
    returns (messages, last log time in ns). Raises ``NotChunked`` for files it cannot
    index this way, ``RecordingFileError`` for files that are not MCAP."""
    source.seek(0)
    if source.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise RecordingFileError(recovered_from, "not an MCAP file")
    stream = StrictReader(source)
    reader = StreamReader(
        stream,  # type: ignore[arg-type]  # mcap needs only read()
        skip_magic=True,
        emit_chunks=True,
        record_size_limit=RECORD_LIMIT,
    )
    records = reader.records
    scan = _Salvage(source, recovered_from)
    while True:
        start = stream.offset
        try:
            record = next(records)
            scan.take(record, start, stream.offset)
        except StopIteration:
            break
        except (_Stop, *CORRUPT) as exc:  # the data section ends before this record
            logger.debug("recordings: salvage of %s stops at %d: %s", recovered_from, start, exc)
            break
    scan.close_chunk(at_end=True)
    if not scan.header_seen:
        raise RecordingFileError(recovered_from, "not an MCAP file (no header)")
    scan.check_summary()
    return _write(source, out_path, scan, recovered_from)


def _write(
    source: IO[bytes], out_path: Path, scan: _Salvage, recovered_from: str
) -> tuple[int, int]:
    """The copied data section, the rebuilt run metadata, a new summary and footer."""
    messages = sum(scan.counts.values())
    chunks = scan.chunks
    first_ns = min((c.message_start_time for c in chunks), default=0)
    last_ns = max((c.message_end_time for c in chunks), default=0)
    duration = (last_ns - first_ns) / 1e9 if chunks else 0.0
    metadata_indexes = list(scan.metadata_indexes)
    with open(out_path, "wb") as out:
        source.seek(0)
        remaining = scan.data_end
        while remaining:
            block = source.read(min(remaining, 8 * 2**20))
            out.write(block)
            remaining -= len(block)
        builder = RecordBuilder()
        for name, data in recovered_run(
            scan.index, scan.start_meta, messages, duration, recovered_from
        ):
            start = builder.count
            Metadata(name=name, metadata=data).write(builder)
            metadata_indexes.append(
                MetadataIndex(scan.data_end + start, builder.count - start, name)
            )
        DataEnd(data_section_crc=0).write(builder)
        out.write(builder.end())
        summary_start = out.tell()
        for schema in scan.schemas.values():
            schema.write(builder)
        for channel in scan.channels.values():
            channel.write(builder)
        Statistics(
            message_count=messages,
            schema_count=len(scan.schemas),
            channel_count=len(scan.channels),
            attachment_count=len(scan.attachment_indexes),
            metadata_count=len(metadata_indexes),
            chunk_count=len(chunks),
            message_start_time=first_ns,
            message_end_time=last_ns,
            channel_message_counts=dict(scan.counts),
        ).write(builder)
        for record in (*chunks, *scan.attachment_indexes, *metadata_indexes):
            record.write(builder)
        out.write(builder.end())
        # summary CRC 0 = not given; no summary offsets (both optional in the format)
        Footer(summary_start=summary_start, summary_offset_start=0, summary_crc=0).write(builder)
        out.write(builder.end())
        out.write(MCAP_MAGIC)
        out.flush()
        os.fsync(out.fileno())
    return messages, last_ns
