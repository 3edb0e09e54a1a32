"""The memory the responder process shares with its parent: one anonymous mapping of named
records (numpy structured dtypes).

No locks and no pipes on the hot path. The parent writes the control block (the set-point
under a sequence counter, the e-stop latch, the arming state, the stop request); the child
writes the counters, the latency ring and a ring of answered cycles, each row complete
before the count that publishes it moves on. Light on purpose: the child imports it.
"""

from __future__ import annotations

import mmap
import os
import tempfile

import numpy as np

LATENCY_RING = 1 << 17  # ~9 min at 4 ms (the thread responder's ring has the same size)
FRAME_RING = 1 << 14  # ~65 s at 4 ms

# Each block is one record of named fields (a numpy structured dtype); a flag field says
# whether the values next to it are set. Floats are float64 and every field is aligned, so
# one field is written in one store, as the plain arrays were.

CONTROL = np.dtype(
    [
        ("seq", "f8"),  # odd while the parent writes the set-point
        ("target", "f8", 5),  # x, y, z (m), b, c (rad)
        ("has_target", "f8"),
        ("joints", "f8", 6),  # rad, DH
        ("has_joints", "f8"),
        ("estop_seq", "f8"),
        ("estop", "f8"),
        ("stop", "f8"),
        ("armed", "f8"),
        ("end_seq", "f8"),
    ],
    align=True,
)
"""The control block, parent → child."""
CONTROL_WORD = {name: CONTROL.fields[name][1] // 8 for name in CONTROL.names}
"""Each control field's first float64 word (all are float64): the parent's set-point writes
go through ``SharedBlock.control_words``, a memoryview, at a tenth of a record field's cost."""

COUNTERS = np.dtype(
    [
        (name, "f8")
        for name in (
            "cycles",
            "malformed",
            "late",
            "gaps",
            "sessions",
            "clamped",
            "internal",
            "latency_n",
            "foreign",
            "skipped",
            "delay",
            "last_ipoc",
            "last_rx_t",
            "command_t",
            "command_ipoc",
            "frame_n",
            "period_s",
            "ipoc_step",
            "missing",
            "peer_ip",
            "peer_port",
            "error_n",
            "has_actual",
            "has_joints",
        )
    ]  # fmt: skip
    + [("actual", "f8", 6), ("joints", "f8", 6)],  # the last RIst, AIPos
    align=True,
)
"""The counters and the last frame's values, child → parent (NaN: not known yet)."""

FRAME = np.dtype(
    [
        ("t", "f8"),  # arrival, s
        ("ipoc", "i8"),
        ("delay", "i8"),  # −1: no <Delay>
        ("has_actual", "?"),
        ("actual", "f8", 6),  # RIst, m / rad
        ("has_joints", "?"),
        ("joints", "f8", 6),  # AIPos, rad DH
        ("correction", "f8", 6),  # sent
        ("reply_us", "f8"),
        ("late", "?"),
    ],
    align=True,
)
"""One answered cycle of the ring, child → parent."""

ESTR_BYTES = 200
ERROR_BYTES = 256
SIZE = (
    CONTROL.itemsize
    + COUNTERS.itemsize
    + LATENCY_RING * 8
    + FRAME_RING * FRAME.itemsize
    + ESTR_BYTES
    + ERROR_BYTES
)


def create_fd() -> int:
    """A file descriptor of ``SIZE`` zeroed bytes to map (memfd on Linux, else a deleted
    temporary file), inheritable by the child."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("rsi-responder", 0)
    else:  # pragma: no cover - non-Linux
        fd, path = tempfile.mkstemp(prefix="rsi-responder-")
        os.unlink(path)
    os.ftruncate(fd, SIZE)
    return fd


class SharedBlock:
    """Views of the mapping: ``control`` and ``counters`` (0-d records of ``CONTROL`` and
    ``COUNTERS``: ``block.control["seq"]``), ``latency`` (float64 µs ring), ``frames``
    (``FRAME`` records) and the text areas ``estr`` (parent → child) and ``error``
    (child → parent)."""

    def __init__(self, fd: int) -> None:
        self._map = mmap.mmap(fd, SIZE)
        offset = 0

        def view(dtype: np.dtype, count: int) -> np.ndarray:
            nonlocal offset
            out = np.frombuffer(self._map, dtype=dtype, count=count, offset=offset)
            offset += count * dtype.itemsize
            return out

        self.control = view(CONTROL, 1).reshape(())
        self.control_words = memoryview(self._map)[: CONTROL.itemsize].cast("d")
        self.counters = view(COUNTERS, 1).reshape(())
        self.latency = view(np.dtype(np.float64), LATENCY_RING)
        self.frames = view(FRAME, FRAME_RING)
        self._estr_at = offset
        self._error_at = offset + ESTR_BYTES

    def write_text(self, which: str, text: str) -> None:
        at, size = (self._estr_at, ESTR_BYTES) if which == "estr" else (self._error_at, ERROR_BYTES)
        raw = text.encode("ascii", "replace")[: size - 1]
        self._map[at : at + size] = raw + b"\0" * (size - len(raw))

    def read_text(self, which: str) -> str:
        at, size = (self._estr_at, ESTR_BYTES) if which == "estr" else (self._error_at, ERROR_BYTES)
        return bytes(self._map[at : at + size]).split(b"\0", 1)[0].decode("ascii", "replace")
