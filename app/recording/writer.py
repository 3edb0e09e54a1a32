"""The recorder: everything the loop sees and does, into crash-safe MCAP files.

One file per juggling run (arm → disarm), named by its UTC start time, with a ``/throw``
channel as the index of throws inside it. One file per run rather than per throw because the
RSI, controller and mode streams run continuously across throws (a catch, the bounces after it
and the recovery between throws are one story), and because opening a file at a throw's start
would happen at the loop's most time-critical moment.

Threads: ``record()`` and ``record_image()`` run on the caller's thread (the real-time loop)
and only append a tuple to a bounded deque; JSON encoding, image compression, the derived
Foxglove scene and all file I/O happen on the recorder's own writer thread. The file is
flushed (chunk closed, written, fsynced) at least every ``flush_interval_s``, so a ``kill -9``
loses at most that much; the file is written as ``<id>.mcap.part`` and renamed to
``<id>.mcap`` when finished — ``end_run()`` returns once it is, so a listing right after a
disarm shows the run — or deleted when the run held no throw; and
``RecordingStore.recover_incomplete()`` rescues any ``.part`` left by a crash.

Times: callers give the run's monotonic clock (s). Log times are the wall clock (ns since the
Unix epoch, as Foxglove expects), that clock plus one offset fixed at the run's start, and
each ``juggler.*`` message keeps the run's clock as ``t_mono``.
"""

from __future__ import annotations

import collections
import errno
import logging
import math
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from core.settings import RecordingSettings, Settings

from . import run_file
from .channels import IMAGE_CHANNELS, RECORDED_CHANNELS, REQUIRED_FIELDS
from .encoding import RunClock, encode_json, image_message, usable_time

logger = logging.getLogger(__name__)

_IMAGE_TOPICS = frozenset(IMAGE_CHANNELS.values())

# Control items share the deque with messages so they stay in order with them.
_BEGIN = "\x00begin"
_END = "\x00end"

# The writer holds the GIL for at most _BATCH messages (~50-150 µs), then really sleeps:
# sleep(0) need not hand it over (the writer may retake it at once); a short sleep does.
_BATCH = 4
_YIELD_S = 2e-4
# Paced by the loop (``idle()`` after each frame): the writer runs in the gap before the next
# frame, for at most _IDLE_BUDGET_S of work (past it once its queue is half full, so nothing
# is dropped), and never yields meanwhile. Without a call to idle() for _PACED_S it falls
# back to polling every ``_poll_s``.
_IDLE_BUDGET_S = 4e-3
_PACED_S = 0.1


@dataclass(frozen=True)
class RecorderStats:
    """A snapshot of the recorder for the dashboard (``file`` is the current recording id;
    ``fault`` why recording stopped, e.g. ``disk full: No space left on device``)."""

    recording: bool = False
    queued: int = 0
    written: int = 0
    dropped: int = 0
    rejected: int = 0
    invalid: int = 0
    discarded: int = 0  # runs not kept: no throw
    bytes: int = 0
    file: str | None = None
    fault: str | None = None
    last_invalid: str | None = None


@dataclass
class _Finished:
    """The writer's answer to ``end_run``: set once the file is listed (or not kept)."""

    event: threading.Event
    recording_id: str | None = None


FINISH_TIMEOUT_S = 5.0  # longest end_run() waits for the file to be listed


class Recorder:
    """Records a run's channels into MCAP from its own writer thread.

    ``record()`` and ``record_image()`` are safe to call from any thread and never block;
    payloads must not be mutated after they are handed over (pass fresh dicts; arrays are
    read later). ``end_run()`` waits (bounded) for the writer to finish the file.
    """

    def __init__(self, settings: RecordingSettings, rig: Settings | None = None) -> None:
        self.settings = settings
        self._rig = rig if rig is not None else Settings()
        self._capacity = settings.queue_size
        self._queue: collections.deque[tuple[str, Any, Any]] = collections.deque()
        self._images = settings.images
        self._image_every = settings.image_every
        self._image_capacity = settings.image_queue
        self._image_frames: dict[str, int] = {}
        self._images_queued = 0
        self._armed = False
        self._clock = RunClock(None)
        self._count_lock = threading.Lock()
        self._dropped = 0
        self._rejected = 0
        self._invalid = 0
        self._discarded = 0
        self._last_invalid: str | None = None
        self._written = 0
        self._bytes = 0
        self._fault: str | None = None
        self._run: run_file.RunFile | None = None
        self._run_dropped_at_start = 0
        self._poll_s = min(0.01, settings.flush_interval_s / 5.0)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._idle_at = -math.inf  # the loop's last idle() (monotonic s)
        self._thread: threading.Thread | None = None

    # -- lifecycle (any thread) --------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("recorder already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._writer_main, name="recorder", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Finish the current run, flush and close the file, join the writer thread."""
        if self._thread is None:
            return
        self.end_run(timeout)
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            logger.error("recorder: writer thread did not stop within %.1f s", timeout)
        self._thread = None

    def begin_run(self, meta: dict | None = None, *, t_run: float | None = None) -> None:
        """Arm: the writer opens a new file named by the UTC time now; ``meta`` (str → JSON
        values) goes into its start metadata. ``t_run``: the caller's run time now, which
        ties its clock to the wall clock (else the run's first message does). A run in
        progress is finished first."""
        if not self.settings.enabled:
            return
        if self._armed:
            self.end_run()
        self._fault = None
        offset = None
        if t_run is not None and usable_time(t_run):
            offset = time.time_ns() - round(float(t_run) * 1e9)
        self._clock = RunClock(offset)
        self._image_frames = {}
        self._queue.append((_BEGIN, datetime.now(UTC), (dict(meta or {}), self._clock)))
        self._armed = True

    def end_run(self, timeout: float = FINISH_TIMEOUT_S) -> str | None:
        """Disarm: the writer finishes the file (index, summary) and renames it to .mcap, or
        deletes it when the run held no throw (``recordings.keep_empty`` keeps it). Returns once that is done — a listing right after shows the file — with
        the recording's id; None when not kept, not recording, or not done within
        ``timeout`` s (logged; the writer still finishes it)."""
        if not self._armed:
            return None
        self._armed = False
        done = _Finished(threading.Event())
        self._queue.append((_END, datetime.now(UTC), done))
        self._wake.set()
        thread = self._thread
        if thread is None or not thread.is_alive() or timeout <= 0:
            return None
        if not done.event.wait(timeout):
            logger.warning("recorder: the run's file was not finished within %.1f s", timeout)
            return None
        return done.recording_id

    # -- the hot path (real-time loop) -------------------------------------------------

    def record(self, channel: str, t: float, payload: dict) -> bool:
        """Queue one message (``t``: run time in s); False when not recording, unknown
        channel (counted as rejected) or queue full (counted as dropped). Never blocks."""
        if not self._armed:
            return False
        if channel.__class__ is not str or channel not in RECORDED_CHANNELS:
            with self._count_lock:
                self._rejected += 1
            return False
        if len(self._queue) >= self._capacity:
            with self._count_lock:
                self._dropped += 1
            return False
        clock = self._clock
        if clock.offset_ns is None:
            self._anchor(clock, t)
        # deque.append is atomic under the GIL: no lock and no wake-up on the loop's side
        self._queue.append((channel, t, payload))
        return True

    def idle(self) -> None:
        """The caller (the real-time loop) is done until its next frame: the writer works
        now, in that gap, instead of competing with the loop for the GIL mid-frame."""
        self._idle_at = time.monotonic()
        self._wake.set()

    def record_image(self, camera: str, t: float, image: np.ndarray) -> bool:
        """Queue one camera image (mono8, (H, W) uint8) for ``/camera/<camera>/image`` as a
        ``foxglove.CompressedImage``; only with ``recordings.images``, only every
        ``image_every``-th frame per camera, and at most ``image_queue`` images waiting for
        the writer thread, which encodes them (``image_format``: PNG or JPEG). Copies the
        image it takes (a driver may reuse its buffer). False when not taken; never blocks."""
        if not (self._armed and self._images):
            return False
        topic = IMAGE_CHANNELS.get(camera) if camera.__class__ is str else None
        if topic is None:
            with self._count_lock:
                self._rejected += 1
            return False
        n = self._image_frames.get(camera, 0)
        self._image_frames[camera] = n + 1
        if n % self._image_every:
            return False
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 2):
            what = f"{getattr(image, 'dtype', type(image).__name__)} {getattr(image, 'shape', '')}"
            self._invalid_message(topic, f"image must be mono8 (H, W) uint8, got {what}")
            return False
        with self._count_lock:
            if self._images_queued >= self._image_capacity or len(self._queue) >= self._capacity:
                self._dropped += 1
                return False
            self._images_queued += 1
        clock = self._clock
        if clock.offset_ns is None:
            self._anchor(clock, t)
        self._queue.append((topic, t, image.copy()))
        return True

    def _anchor(self, clock: RunClock, t: Any) -> None:
        """Tie the run's clock to the wall clock at its first message (rare path)."""
        if not usable_time(t):
            return
        with self._count_lock:
            if clock.offset_ns is None:
                clock.offset_ns = time.time_ns() - round(float(t) * 1e9)

    @property
    def armed(self) -> bool:
        """True while ``record()`` queues (between ``begin_run`` and ``end_run``, no fault):
        lets a caller skip building payloads that would be refused."""
        return self._armed

    @property
    def stats(self) -> RecorderStats:
        run = self._run
        return RecorderStats(
            recording=self._armed and self._fault is None,
            queued=len(self._queue),
            written=self._written,
            dropped=self._dropped,
            rejected=self._rejected,
            invalid=self._invalid,
            discarded=self._discarded,
            bytes=self._bytes,
            file=None if run is None else run.id,
            fault=self._fault,
            last_invalid=self._last_invalid,
        )

    # -- writer thread -----------------------------------------------------------------

    def _writer_main(self) -> None:
        last_flush = time.monotonic()
        while True:
            paced = time.monotonic() - self._idle_at < _PACED_S
            self._wake.wait(_PACED_S if paced else self._poll_s)
            self._wake.clear()
            stopping = self._stop.is_set()
            paced = not stopping and time.monotonic() - self._idle_at < _PACED_S
            self._drain(time.monotonic() + _IDLE_BUDGET_S if paced else None)
            now = time.monotonic()
            if self._run is not None and now - last_flush >= self.settings.flush_interval_s:
                self._guarded(self._flush)
                last_flush = now
            if stopping and not self._queue:
                break
        if self._run is not None:
            self._guarded(lambda: self._finish(datetime.now(UTC), None))

    def _drain(self, until: float | None) -> None:
        """Write what is queued; paced (``until``: monotonic s), stop at that time."""
        n = 0
        while self._queue:
            if (
                until is not None
                and time.monotonic() > until
                and len(self._queue) < self._capacity // 2
            ):
                return  # the rest waits for the loop's next idle(); half full, never drop
            channel, t, payload = self._queue.popleft()
            if channel == _BEGIN:
                self._guarded(lambda t=t, payload=payload: self._open(t, *payload))
            elif channel == _END:
                try:
                    if self._run is not None:
                        self._guarded(lambda t=t, done=payload: self._finish(t, done))
                finally:
                    payload.event.set()
            else:
                image = channel in _IMAGE_TOPICS
                if self._run is not None:
                    self._guarded(lambda c=channel, t=t, p=payload: self._write(c, t, p))
                else:
                    with self._count_lock:
                        self._dropped += 1  # queued before a write fault closed the file
                if image:
                    with self._count_lock:
                        self._images_queued -= 1
            n += 1
            if until is None and n % _BATCH == 0:
                time.sleep(_YIELD_S)  # let the real-time loop take the GIL

    def _guarded(self, action) -> None:
        """Run a file action; an error stops recording and raises the fault (the writer
        thread itself never dies: the loop keeps running and the dashboard shows why)."""
        try:
            action()
        except OSError as exc:
            what = "disk full" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else "write error"
            self._fail(f"{what}: {exc.strerror or exc}")
        except Exception as exc:
            logger.exception("recorder: unexpected error")
            self._fail(f"internal error: {type(exc).__name__}: {exc}")

    def _fail(self, reason: str) -> None:
        self._armed = False  # first: whoever sees the fault sees record() refuse
        # the reason alone: whoever shows it says what stopped (the runtime's fault list
        # reads "recording stopped: disk full: ...")
        self._fault = reason
        logger.error("recorder: recording stopped: %s", reason)
        if self._run is not None:
            self._run.abandon()
            self._run = None

    def _open(self, started_utc: datetime, meta: dict, clock: RunClock) -> None:
        if self._run is not None:
            self._finish(started_utc, None)
        self._run = run_file.RunFile(
            Path(self.settings.dir), started_utc, meta, clock, self._rig, self._images
        )
        self._run_dropped_at_start = self._dropped
        self._bytes = self._run.flush()
        logger.info("recorder: recording to %s", self._run.part_path)

    def _flush(self) -> None:
        assert self._run is not None
        self._bytes = self._run.flush()

    def _finish(self, ended_utc: datetime, done: _Finished | None) -> None:
        assert self._run is not None
        run, self._run = self._run, None
        if run.empty and not self.settings.keep_empty:
            run.discard()
            self._discarded += 1
            logger.info("recorder: %s held no throw: not kept (recordings.keep_empty)", run.id)
            return
        try:
            self._bytes = run.finish(ended_utc, self._dropped - self._run_dropped_at_start)
        except OSError:
            run.abandon()
            raise
        if done is not None:
            done.recording_id = run.id
        logger.info("recorder: finished %s (%d messages)", run.final_path, run.messages)

    def _invalid_message(self, channel: str, reason: str) -> None:
        with self._count_lock:
            self._invalid += 1
        self._last_invalid = f"{channel}: {reason}"

    def _write(self, channel: str, t: Any, payload: Any) -> None:
        run = self._run
        assert run is not None
        try:
            log_ns = run.clock.log_time(t)
            if channel in _IMAGE_TOPICS:
                fmt = self.settings.image_format
                data = image_message(log_ns, channel.split("/")[2], payload, fmt)
                derived: list[tuple[str, dict]] = []
            else:
                if not isinstance(payload, dict):
                    raise ValueError(f"payload must be a dict, got {type(payload).__name__}")
                missing = REQUIRED_FIELDS[channel] - payload.keys()
                if missing:
                    raise ValueError(f"missing {', '.join(sorted(missing))}")
                data = encode_json({"t_mono": float(t), **payload})
                derived = self._derive(channel, float(t), log_ns, payload)
        except Exception as exc:  # a payload is foreign input: skip it, never the writer
            self._invalid_message(channel, str(exc) or type(exc).__name__)
            return
        run.add(channel, log_ns, data)
        self._written += 1
        for topic, message in derived:
            run.add(topic, log_ns, encode_json(message))

    def _derive(self, channel: str, t: float, log_ns: int, payload: dict) -> list[tuple[str, dict]]:
        run = self._run
        assert run is not None
        scene = run.scene
        if channel == "/measurement":
            return [("/scene", scene.on_measurement(log_ns, payload))]
        if channel == "/prediction":
            update = scene.on_prediction(log_ns, payload)
            return [] if update is None else [("/scene", update)]
        if channel == "/rsi":
            return [("/tf", scene.on_rsi(log_ns, payload))]
        if channel == "/throw":
            run.index.add(t, payload)
            update = scene.on_throw(log_ns, payload)
            return [] if update is None else [("/scene", update)]
        return []
