"""Recorder cost on the loop thread (per ``record()`` call and per camera frame, with the
writer thread running) and recovery time of a cut-off recording."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from tqdm import tqdm

from app.recording import channels as msg
from app.recording.layout import PART_SUFFIX
from app.recording.store import RecordingStore
from app.recording.writer import Recorder
from app.state import Mode
from core.settings import Settings

FRAME_HZ = 60.0
POOL = 2000  # frames in the real recording that the generated file repeats


def frame_messages(rng: np.random.Generator, t: float, i: int) -> list[tuple[str, float, dict]]:
    """What the loop records per camera frame: 2 detections, a measurement, a prediction,
    the controller output and 3 RSI cycles (12 ms cycle at 60 Hz frames → up to 2; 3 is the
    4 ms worst case's share rounded down), built with the channel types and numpy arrays as
    the loop builds them."""
    p = np.array([2.0 - 0.05 * i, 0.01 * i, 1.3 - 0.01 * i]) + rng.normal(0, 1e-3, 3)
    det = {"found": True, "area": 50.0, "aspect": 1.04, "roi": [300, 200, 48, 48]}
    msgs = [
        (
            "/camera/left/detection",
            t,
            msg.Detection(u=float(rng.uniform(0, 640)), v=float(rng.uniform(0, 480)), **det),
        ),
        (
            "/camera/right/detection",
            t,
            msg.Detection(u=float(rng.uniform(0, 640)), v=float(rng.uniform(0, 480)), **det),
        ),
        (
            "/measurement",
            t,
            msg.Measurement(throw_id=1, p=p, cov=np.eye(3).ravel() * 2e-6, residual_px=0.3),
        ),
        (
            "/prediction",
            t,
            msg.ImpactPrediction(
                throw_id=1,
                predictor="ukf",
                n=i + 1,
                ok=True,
                reason=None,
                position=p * 0.5,
                velocity=-p,
                time=t + 0.5,
                cov=np.eye(7).ravel() * 1e-4,
            ),
        ),
        (
            "/controller",
            t,
            msg.ControllerOutput(
                mode=Mode.TRACKING,
                setpoint=np.array([0.5, 0.0, 0.45, 0.0, 0.0]),
                stroke=msg.Stroke(t_impact=t + 0.5, t_up=t + 0.4, t_down=t + 0.6, racket_speed=1.2),
                pid=np.array([0.01, -0.02]),
            ),
        ),
    ]
    for k in range(3):
        rist = np.array([0.5, 0.0, 0.45, 0.0, 0.05, 0.0]) + rng.normal(0, 1e-4, 6)
        msgs.append(
            (
                "/rsi",
                t + 0.004 * k,
                msg.RsiCycleMessage(
                    ipoc=12 * (3 * i + k),
                    rist=rist,
                    rkorr=np.zeros(6),
                    reply_us=150.0,
                    late=False,
                    delay=0,
                ),
            )
        )
    return msgs


def _paced(frames: int, on_frame: Callable[[int], None], label: str) -> np.ndarray:
    """Run ``on_frame(i)`` at 60 Hz like the camera; returns the wake-up lateness (µs)."""
    lateness = []
    t_start = time.monotonic()
    for i in tqdm(range(frames), desc=f"recorder: 60 Hz frames, {label}", leave=False):
        on_frame(i)
        target = t_start + (i + 1) / FRAME_HZ
        time.sleep(max(0.0, target - time.monotonic()))
        lateness.append(time.monotonic() - target)
    return np.array(lateness) * 1e6


def _loop_cost(settings: Settings, folder: Path, frames: int) -> dict:
    rng = np.random.default_rng(settings.sim.seed)
    # the same paced loop without a recorder: how late a 60 Hz thread wakes on this machine
    base_late = _paced(frames, lambda i: frame_messages(rng, i / FRAME_HZ, i % 60), "baseline")
    rec = Recorder(settings.recordings.model_copy(update={"dir": folder}), settings)
    rec.start()
    rec.begin_run({"bench": "recorder"})
    per_frame, per_call = [], []

    def record_frame(i: int) -> None:
        msgs = frame_messages(rng, i / FRAME_HZ, i % 60)
        if i % 2:  # alternate: whole frames, then single calls (each timed alone)
            t0 = time.perf_counter_ns()
            for channel, t, payload in msgs:
                rec.record(channel, t, payload)
            per_frame.append(time.perf_counter_ns() - t0)
        else:
            for channel, t, payload in msgs:
                t0 = time.perf_counter_ns()
                rec.record(channel, t, payload)
                per_call.append(time.perf_counter_ns() - t0)

    try:
        # the writer thread competes for the GIL as it would live
        rec_late = _paced(frames, record_frame, "recording")
        stats_live = rec.stats
        # burst: how fast the writer drains a full queue (its headroom over the live rate)
        burst = [
            m
            for j in range(settings.recordings.queue_size // 8)
            for m in frame_messages(rng, (frames + j) / FRAME_HZ, j % 60)
        ]
        t0 = time.perf_counter()
        accepted = sum(rec.record(c, t, p) for c, t, p in burst)
        while rec.stats.queued:
            time.sleep(0.005)
        drain_s = time.perf_counter() - t0
    finally:
        rec.stop()
    frame_us = np.array(per_frame) / 1e3
    call_us = np.array(per_call) / 1e3
    return {
        "frames": frames,
        "messages_per_frame": 8,
        "frame_us_median": float(np.median(frame_us)),
        "frame_us_p99": float(np.percentile(frame_us, 99)),
        "frame_us_max": float(frame_us.max()),
        "call_us_median": float(np.median(call_us)),
        "call_us_p99": float(np.percentile(call_us, 99)),
        "wake_late_us_p50_without": float(np.median(base_late)),
        "wake_late_us_p99_without": float(np.percentile(base_late, 99)),
        "wake_late_us_p50_with": float(np.median(rec_late)),
        "wake_late_us_p99_with": float(np.percentile(rec_late, 99)),
        "dropped_at_60hz": stats_live.dropped,
        "bytes_per_s_at_60hz": stats_live.bytes / (frames / FRAME_HZ),
        "writer_messages_per_s": accepted / drain_s,
    }


def _pool_recording(settings: Settings, folder: Path, rng: np.random.Generator) -> Path:
    """A real recording of POOL frames (recorder-encoded, with its derived scene and tf)."""
    rec = Recorder(
        # kept although its frames carry no /throw event (a run with no throw is not kept)
        settings.recordings.model_copy(
            update={"dir": folder, "queue_size": POOL * 8 + 16, "keep_empty": True}
        ),
        settings,
    )
    rec.start()
    rec.begin_run({"bench": "pool"})
    for i in range(POOL):
        for channel, t, payload in frame_messages(rng, i / FRAME_HZ, i % 60):
            rec.record(channel, t, payload)
    rec.stop(timeout=300.0)  # unpaced: the writer drains the whole pool before finishing
    (path,) = folder.glob("*.mcap")
    return path


def _write_cut_off_file(path: Path, size_bytes: int, pool: Path) -> tuple[int, int]:
    """The pool recording's messages repeated with advancing log times, chunked and flushed
    every 0.5 s of log time as the recorder does, cut mid-chunk at ``size_bytes`` (no
    footer, as after kill -9); returns the messages written and the last log time (ns)."""
    with open(pool, "rb") as f:
        items = [
            (s, c, m.log_time, m.data)
            for s, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]
    # the pool's log times are the wall clock: repeat it from its own start
    start_ns = min(t for _, _, t, _ in items)
    items = [(s, c, t - start_ns, data) for s, c, t, data in items]
    span_ns = max(t for _, _, t, _ in items) + round(1e9 / FRAME_HZ)
    written, cycle, next_flush, last_ns = 0, 0, start_ns, 0
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="juggler", library="bench")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for s, c, _, _ in items:
            if s.id not in schemas:
                schemas[s.id] = w.register_schema(s.name, s.encoding, s.data)
            if c.id not in channels:
                channels[c.id] = w.register_channel(c.topic, c.message_encoding, schemas[s.id])
        with tqdm(
            total=size_bytes,
            desc="recorder: writing a cut-off file",
            unit="B",
            unit_scale=True,
            leave=False,
        ) as bar:
            while f.tell() < size_bytes:
                offset = start_ns + cycle * span_ns
                for _, c, t, data in items:
                    w.add_message(channels[c.id], offset + t, data, offset + t)
                    written += 1
                    last_ns = offset + t
                    if offset + t >= next_flush:
                        w.flush()
                        next_flush += 500_000_000
                        bar.update(f.tell() - bar.n)
                        if f.tell() >= size_bytes:
                            break
                cycle += 1
        # the writer is dropped unfinished, as after kill -9
    with open(path, "r+b") as f:
        f.truncate(size_bytes)
    return written, last_ns


def _recovery(settings: Settings, folder: Path, size_bytes: int) -> dict:
    pool = _pool_recording(settings, folder / "pool", np.random.default_rng(settings.sim.seed))
    store_dir = folder / "store"
    store_dir.mkdir()
    part = store_dir / f"20260101T000000Z{PART_SUFFIX}"
    generated, last_ns = _write_cut_off_file(part, size_bytes, pool)
    t0 = time.perf_counter()
    (report,) = RecordingStore(store_dir).recover_incomplete()
    seconds = time.perf_counter() - t0
    return {
        "file_bytes": size_bytes,
        "seconds": seconds,
        "mb_per_s": size_bytes / 1e6 / seconds,
        "messages_generated": generated,
        "lost_log_time_s": (last_ns - report.last_log_time_ns) / 1e9,
        "messages_recovered": report.messages,
        "messages_per_s": report.messages / seconds,
        "output_bytes": report.output_bytes,
    }


def run(settings: Settings, quick: bool = False) -> dict:
    with tempfile.TemporaryDirectory(prefix="juggler-bench-") as tmp:
        folder = Path(tmp)
        cost = _loop_cost(settings, folder / "loop", 120 if quick else 600)
        recovery = _recovery(settings, folder / "recovery", (10 if quick else 100) * 10**6)
    return {"loop": cost, "recovery": recovery}


def summary(result: dict) -> str:
    c, r = result["loop"], result["recovery"]
    return (
        f"recorder: {c['frame_us_median']:.1f} µs per frame of 8 messages (p99 "
        f"{c['frame_us_p99']:.1f}, max {c['frame_us_max']:.0f}), {c['call_us_median']:.2f} µs "
        f"per record() (p99 {c['call_us_p99']:.2f}), writer {c['writer_messages_per_s']:.0f} "
        f"msg/s, {c['dropped_at_60hz']} dropped at 60 Hz, loop wake-up p99 "
        f"{c['wake_late_us_p99_with']:.0f} µs (without recorder "
        f"{c['wake_late_us_p99_without']:.0f}); recovery of a "
        f"{r['file_bytes'] / 1e6:.0f} MB cut-off file: {r['seconds']:.1f} s "
        f"({r['messages_recovered']} messages, {r['mb_per_s']:.1f} MB/s, last "
        f"{r['lost_log_time_s']:.2f} s lost)"
    )
