"""The recorder: every channel round-trips through MCAP, the loop side never blocks or
raises, the Foxglove scene is right, a full disk becomes a fault, the thread ends on stop."""

from __future__ import annotations

import json
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from app.recording import encoding as encoding_module
from app.recording import foxglove_scene, run_file, writer
from app.recording.channels import (
    DERIVED_CHANNELS,
    RECORDED_CHANNELS,
    SCHEMAS,
    rsi_message,
    schema_name,
)
from app.recording.layout import PART_SUFFIX
from app.recording.run_metadata import METADATA_RUN, METADATA_START
from app.recording.store import RecordingStore
from app.recording.writer import Recorder
from core.frames import abc_to_matrix, quat_wxyz_to_matrix, xyzw_to_wxyz
from core.settings import RecordingSettings, Settings

DT = 1.0 / 60.0


def frame_messages(i: int, throw_id: int = 1, t0: float = 1.0) -> list[tuple[str, float, dict]]:
    """One camera frame's worth of messages (2 detections, measurement, prediction,
    controller, 3 RSI cycles) of a ball falling along z, at run time ``t0 + i/60``."""
    t = t0 + i * DT
    p = np.array([1.5 - 0.05 * i, 0.01 * i, 1.2 - 0.01 * i])
    det = {
        "found": True,
        "u": 320.0 + i,
        "v": 240.0 - i,
        "area": 51.0,
        "aspect": 1.05,
        "roi": [300 + i, 220, 48, 48],
    }
    out = [
        ("/camera/left/detection", t, det),
        ("/camera/right/detection", t, dict(det, u=300.0 + i)),
        (
            "/measurement",
            t,
            {"throw_id": throw_id, "p": p, "cov": np.eye(3).ravel() * 2e-6, "residual_px": 0.4},
        ),
        (
            "/prediction",
            t,
            {
                "throw_id": throw_id,
                "predictor": "ukf",
                "n": i + 1,
                "ok": i >= 2,
                "reason": None if i >= 2 else "too few measurements",
                "position": [0.5, 0.01, 0.45] if i >= 2 else None,
                "velocity": [-3.0, 0.0, -4.0] if i >= 2 else None,
                "time": t0 + 0.8 if i >= 2 else None,
                "cov": (np.eye(7) * 1e-4).ravel() if i >= 2 else None,
            },
        ),
        (
            "/controller",
            t,
            {
                "mode": "tracking",
                "setpoint": [0.5, 0.0, 0.45, 0.0, 0.0],
                "stroke": None
                if i < 2
                else {
                    "t_impact": t0 + 0.8,
                    "t_up": t0 + 0.7,
                    "t_down": t0 + 0.9,
                    "racket_speed": 1.2,
                },
                "pid": np.zeros(2),
            },
        ),
    ]
    for k in range(3):
        rist = [0.5, 0.0, 0.45 + 0.001 * k, 0.1, 0.2 + 0.01 * i, -0.05]
        out.append(
            (
                "/rsi",
                t + k * 0.004,
                {
                    "ipoc": 1000 + 12 * (3 * i + k),
                    "rist": rist,
                    "rkorr": [0.0] * 6,
                    "reply_us": 150.0,
                    "late": False,
                    "delay": 0,
                },
            )
        )
    return out


def run_messages(frames: int = 30) -> list[tuple[str, float, dict]]:
    """A short run using every non-image channel once or more."""
    msgs: list[tuple[str, float, dict]] = [
        ("/mode", 0.5, {"mode": "waiting", "reason": "armed"}),
        ("/params", 0.5, {"params": {"pid_kp": 0.6, "predictor": "ukf"}}),
        ("/throw", 1.0, {"throw_id": 1, "event": "start", "bounces": 0}),
    ]
    for i in range(frames):
        msgs.extend(frame_messages(i))
        msgs.append(
            (
                "/truth",
                1.0 + i * DT,
                {"p": [1.0, 0.0, 1.0], "v": [-3.0, 0.0, 0.0], "spin": [0.0, 10.0, 0.0]},
            )
        )
    t_end = 1.0 + frames * DT
    msgs += [
        ("/throw", t_end, {"throw_id": 1, "event": "caught", "bounces": 1}),
        ("/throw", t_end + 0.3, {"throw_id": 1, "event": "bounce", "bounces": 2}),
        ("/fault", t_end + 0.4, {"fault": "none", "detail": "test"}),
        ("/throw", t_end + 0.5, {"throw_id": 1, "event": "lost", "bounces": 2}),
        ("/throw", t_end + 0.6, {"throw_id": 2, "event": "start", "bounces": 0}),
        ("/throw", t_end + 0.9, {"throw_id": 2, "event": "lost", "bounces": 0}),
    ]
    return msgs


def make_recorder(tmp_path: Path, **overrides) -> Recorder:
    """A recorder flushing every 50 ms; it keeps runs without a throw (most tests here record
    a few messages) unless ``keep_empty=False`` is given."""
    settings = RecordingSettings(
        dir=tmp_path, flush_interval_s=0.05, **{"keep_empty": True, **overrides}
    )
    return Recorder(settings, Settings())


def record_run(tmp_path: Path, messages, **overrides) -> tuple[Recorder, Path]:
    rec = make_recorder(tmp_path, **overrides)
    rec.start()
    try:
        rec.begin_run({"predictor": "ukf", "seed": 3, "odd": object()})
        for channel, t, payload in messages:
            assert rec.record(channel, t, payload)
        rec.end_run()
    finally:
        rec.stop()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    return rec, files[0]


def payloads(msgs) -> list[dict]:
    """The recorded payloads of ``read_all`` messages without the writer's ``t_mono``."""
    return [{k: v for k, v in m[5].items() if k != "t_mono"} for m in msgs]


def read_all(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        msgs = [
            (c.topic, s.name, s.encoding, c.message_encoding, m.log_time, json.loads(m.data))
            for s, c, m in reader.iter_messages(log_time_order=False)
        ]
    return summary, meta, msgs


def _plain(x):
    return json.loads(json.dumps(x, default=lambda o: o.tolist()))


def test_every_channel_round_trips_with_schemas_and_index(tmp_path):
    messages = run_messages()
    rec, path = record_run(tmp_path, messages)
    summary, meta, msgs = read_all(path)

    topics = {m[0] for m in msgs}
    expected = {c for c in RECORDED_CHANNELS if "image" not in c} | set(DERIVED_CHANNELS)
    assert topics == expected
    for topic, name, schema_encoding, encoding, _, _ in msgs:
        expected_name = DERIVED_CHANNELS.get(topic) or schema_name(RECORDED_CHANNELS[topic])
        assert name == expected_name
        assert (schema_encoding, encoding) == ("jsonschema", "json")
    recorded = [m for m in msgs if m[0] in RECORDED_CHANNELS]
    # log times are the wall clock (Unix epoch, ns): the run's clock plus one offset; the
    # run's clock is kept in each message as t_mono
    offset = int(meta[METADATA_RUN]["t_mono_offset_ns"])
    assert [(m[0], m[4], m[5]) for m in recorded] == [
        (c, round(t * 1e9) + offset, {"t_mono": t, **_plain(p)}) for c, t, p in messages
    ]
    today = datetime.now(UTC).date()
    assert datetime.fromtimestamp(recorded[0][4] / 1e9, UTC).date() == today
    assert summary.statistics.message_start_time == recorded[0][4]
    assert rec.stats.written == len(messages)
    assert rec.stats.dropped == rec.stats.invalid == rec.stats.rejected == 0
    assert rec.stats.file is None and not rec.stats.recording

    run = meta[METADATA_RUN]
    assert (run["throws"], run["bounces"], run["recovered"]) == ("2", "2", "false")
    assert json.loads(meta[METADATA_START]["seed"]) == 3
    assert meta[METADATA_START]["predictor"] == "ukf"
    assert meta[METADATA_START]["odd"].startswith("<object")
    info = RecordingStore(tmp_path).list()[0]
    assert info.id == path.stem and (info.throws, info.bounces) == (2, 2)
    assert info.duration_s == pytest.approx((messages[-1][1] - messages[0][1]), abs=1e-6)
    assert summary.statistics.message_count == len(msgs)


def test_scene_and_tf_follow_foxglove_conventions(tmp_path):
    messages = run_messages(frames=10)
    _, path = record_run(tmp_path, messages)
    _, meta, msgs = read_all(path)

    tfs = [(m[4], m[5]) for m in msgs if m[0] == "/tf"]
    offset = int(meta[METADATA_RUN]["t_mono_offset_ns"])
    rsi = [(round(t * 1e9) + offset, p) for c, t, p in messages if c == "/rsi"]
    assert len(tfs) == len(rsi)
    for (log_ns, tf), (rsi_ns, p) in zip(tfs, rsi, strict=True):
        assert log_ns == rsi_ns
        assert tf["timestamp"] == {"sec": log_ns // 10**9, "nsec": log_ns % 10**9}
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "racket")
        q = tf["rotation"]
        assert set(q) == {"x", "y", "z", "w"}
        R = quat_wxyz_to_matrix(xyzw_to_wxyz(np.array([q["x"], q["y"], q["z"], q["w"]])))
        np.testing.assert_allclose(R, abc_to_matrix(*p["rist"][3:]), atol=1e-12)
        assert [tf["translation"][k] for k in "xyz"] == p["rist"][:3]

    measured = [np.asarray(p["p"]) for c, _, p in messages if c == "/measurement"]
    scenes = [
        m[5] for m in msgs if m[0] == "/scene" and any(e["id"] == "ball" for e in m[5]["entities"])
    ]
    assert len(scenes) == len(measured)
    for k, (scene, p) in enumerate(zip(scenes, measured, strict=True)):
        ents = {e["id"]: e for e in scene["entities"]}
        ball = ents["ball"]["spheres"][0]
        np.testing.assert_allclose([ball["pose"]["position"][a] for a in "xyz"], p)
        assert ball["size"]["x"] == pytest.approx(2 * Settings().ball.radius_m)
        assert len(ents["trail"]["lines"][0]["points"]) == k + 1
        assert ents["racket"]["frame_id"] == "racket" and ents["racket"]["frame_locked"]
        assert ("impact" in ents) == (k >= 3)  # the first ok prediction comes after frame 2
    impact = next(
        e for m in msgs if m[0] == "/scene" for e in m[5]["entities"] if e["id"] == "impact"
    )
    np.testing.assert_allclose(
        [impact["cylinders"][0]["pose"]["position"][a] for a in "xyz"], [0.5, 0.01, 0.45]
    )


def test_images_are_compressed_images_every_nth_frame_when_enabled(tmp_path):
    import base64

    import cv2

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 64), dtype=np.uint8) for _ in range(7)]
    rec = make_recorder(tmp_path / "off")
    rec.start()
    rec.begin_run({})
    assert not rec.record_image("left", 1.0, frames[0])  # images off by default
    rec.stop()

    rec = make_recorder(tmp_path / "png", images=True, image_every=3)
    rec.start()
    try:
        rec.begin_run({})
        taken = [rec.record_image("left", 1.0 + k / 60, img) for k, img in enumerate(frames)]
        assert taken == [True, False, False, True, False, False, True]
        assert not rec.record_image("middle", 1.0, frames[0])  # no such camera: rejected
        assert not rec.record_image("right", 1.0, frames[0].astype(np.float32))  # invalid
        first = frames[0].copy()
        frames[0][:] = 0  # the caller reuses its buffer: the recorder took a copy
        rec.end_run()
    finally:
        rec.stop()
    assert (rec.stats.rejected, rec.stats.invalid, rec.stats.written) == (1, 1, 3)
    (path,) = (tmp_path / "png").glob("*.mcap")
    _, meta, msgs = read_all(path)
    images = [m for m in msgs if m[0] == "/camera/left/image"]
    assert {m[1] for m in images} == {"foxglove.CompressedImage"}
    offset = int(meta[METADATA_RUN]["t_mono_offset_ns"])
    for (_, _, _, _, log_ns, msg), k in zip(images, (0, 3, 6), strict=True):
        assert log_ns == round((1.0 + k / 60) * 1e9) + offset
        assert msg["timestamp"] == {"sec": log_ns // 10**9, "nsec": log_ns % 10**9}
        assert (msg["frame_id"], msg["format"]) == ("left", "png")
        decoded = cv2.imdecode(
            np.frombuffer(base64.b64decode(msg["data"]), np.uint8), cv2.IMREAD_UNCHANGED
        )
        np.testing.assert_array_equal(decoded, frames[k] if k else first)


def test_images_wait_in_a_bounded_queue_and_jpeg_is_offered(tmp_path):
    img = np.full((48, 64), 128, np.uint8)
    rec = make_recorder(tmp_path, images=True, image_every=1, image_queue=2, image_format="jpeg")
    rec.begin_run({})  # not started: nothing drains the queue
    assert [rec.record_image("right", 0.1 * k, img) for k in range(4)] == [True, True, False, False]
    assert rec.stats.dropped == 2
    rec.start()
    rec.stop()
    (path,) = tmp_path.glob("*.mcap")
    images = [m for m in read_all(path)[2] if m[0] == "/camera/right/image"]
    assert len(images) == 2 and images[0][5]["format"] == "jpeg"


def test_record_refuses_when_idle_unknown_or_full_and_counts(tmp_path):
    rec = make_recorder(tmp_path, queue_size=100)  # not started: nothing drains the queue
    assert not rec.record("/mode", 0.0, {"mode": "x", "reason": "y"})  # not armed
    rec.begin_run({})
    assert not rec.record("/no/such/channel", 0.0, {})
    accepted = [rec.record("/mode", 0.01 * i, {"mode": "x", "reason": "y"}) for i in range(150)]
    # the begin marker takes one slot in the bounded queue
    assert sum(accepted) == 99 and not any(accepted[99:])
    s = rec.stats
    assert (s.rejected, s.dropped, s.queued) == (1, 51, 100)


def test_bad_messages_are_counted_and_the_writer_survives(tmp_path):
    good = ("/mode", 2.0, {"mode": "waiting", "reason": "ok"})
    circular: dict = {"mode": "x", "reason": "y"}
    circular["self"] = circular
    bad = [
        ("/mode", 1.0, {"mode": "x"}),  # missing reason
        ("/mode", 1e12, {"mode": "x", "reason": "y"}),  # past uint64 nanoseconds
        ("/mode", 1.0, circular),
        ("/mode", float("nan"), {"mode": "x", "reason": "y"}),
        ("/mode", -1.0, {"mode": "x", "reason": "y"}),
        ("/mode", "soon", {"mode": "x", "reason": "y"}),
        ("/mode", 1.0, ["not", "a", "dict"]),
        ("/mode", 1.0, {"mode": object(), "reason": "y"}),
        ("/measurement", 1.0, {"throw_id": 1, "p": [1.0, 2.0], "cov": [0.0] * 9, "residual_px": 0}),
        (
            "/rsi",
            1.0,
            {
                "ipoc": 1,
                "rist": [0.0] * 5,
                "rkorr": [0] * 6,
                "reply_us": 1.0,
                "late": False,
                "delay": 0,
            },
        ),
        ("/throw", 1.0, {"throw_id": 1, "event": "juggled", "bounces": 0}),
    ]
    nan_payload = (
        "/truth",
        3.0,
        {"p": [float("nan"), 0.0, 1.0], "v": np.zeros(3), "spin": np.float32(1.5) * np.ones(3)},
    )
    rec, path = record_run(tmp_path, bad + [good, nan_payload])
    assert rec.stats.invalid == len(bad) and rec.stats.written == 2
    assert "/throw" in rec.stats.last_invalid and "juggled" in rec.stats.last_invalid
    _, _, msgs = read_all(path)
    assert payloads(msgs) == [
        good[2],
        {"p": [None, 0.0, 1.0], "v": [0.0] * 3, "spin": [1.5] * 3},
    ]


def test_a_bug_in_scene_derivation_skips_the_message_not_the_recording(tmp_path, monkeypatch):
    def broken(*args):
        raise RuntimeError("scene bug")

    monkeypatch.setattr(foxglove_scene.SceneBuilder, "on_rsi", staticmethod(broken))
    rsi = next(m for m in frame_messages(0) if m[0] == "/rsi")
    good = ("/mode", 2.0, {"mode": "waiting", "reason": "ok"})
    rec, path = record_run(tmp_path, [rsi, good])
    assert (rec.stats.invalid, rec.stats.written, rec.stats.fault) == (1, 1, None)
    assert rec.stats.last_invalid == "/rsi: scene bug"
    assert [m[0] for m in read_all(path)[2]] == ["/mode"]


def test_rsi_message_of_an_answered_cycle_is_a_valid_rsi_message(tmp_path):
    from hardware.rsi import RobFrame, RsiCycle

    rist = np.array([0.5, 0.0, 0.45, 0.0, 0.1, -0.05])
    korr = np.array([0.01, 0.0, -0.02, 0.0, 0.001, 0.0])
    frame = RobFrame(1012, "KUKA", rist, None, None, None, 3)
    cycle = RsiCycle(2.5, frame, korr, 180.0, False)
    payload = rsi_message(cycle)
    required = set(SCHEMAS["juggler.RsiCycle"]["required"])
    assert set(payload) == required - {"t_mono"}  # the writer adds t_mono
    no_delay = rsi_message(cycle._replace(frame=RobFrame(1024, "", rist, *[None] * 4)))
    assert no_delay["delay"] == -1  # the controller sends no <Delay>
    assert rsi_message(cycle._replace(frame=RobFrame(1036, "", None, *[None] * 4))) is None
    rec, path = record_run(tmp_path, [("/rsi", cycle.t, payload), ("/rsi", 2.512, no_delay)])
    assert (rec.stats.written, rec.stats.invalid) == (2, 0)
    msgs = read_all(path)[2]
    assert [m[0] for m in msgs] == ["/rsi", "/tf", "/rsi", "/tf"]
    assert msgs[0][5] == {
        "t_mono": 2.5,
        "ipoc": 1012,
        "rist": rist.tolist(),
        "rkorr": korr.tolist(),
        "reply_us": 180.0,
        "late": False,
        "delay": 3,
    }
    assert [msgs[1][5]["translation"][k] for k in "xyz"] == rist[:3].tolist()


def test_full_disk_stops_recording_with_a_fault_and_a_new_run_retries(tmp_path, monkeypatch):
    monkeypatch.setattr(run_file, "open_output", lambda path: open("/dev/full", "wb"))
    rec = make_recorder(tmp_path)
    rec.start()
    try:
        rec.begin_run({})
        deadline = time.monotonic() + 5.0
        while rec.stats.fault is None and time.monotonic() < deadline:
            rec.record("/mode", 1.0, {"mode": "x", "reason": "y"})
            time.sleep(0.01)
        s = rec.stats
        assert s.fault is not None and "disk full" in s.fault
        assert not s.recording and s.file is None
        assert not rec.record("/mode", 1.0, {"mode": "x", "reason": "y"})  # no raise, no block

        monkeypatch.undo()
        rec.begin_run({})
        assert rec.record("/mode", 1.0, {"mode": "x", "reason": "y"})
        rec.end_run()
    finally:
        rec.stop()
    assert rec.stats.fault is None
    assert len(list(tmp_path.glob("*.mcap"))) == 1


def test_thread_is_gone_after_stop_and_stop_finishes_an_open_run(tmp_path):
    before = set(threading.enumerate())
    rec = make_recorder(tmp_path)
    rec.start()
    rec.begin_run({})
    rec.record("/mode", 0.1, {"mode": "waiting", "reason": "armed"})
    time.sleep(0.15)
    assert len(list(tmp_path.glob("*" + PART_SUFFIX))) == 1
    rec.stop()
    assert set(threading.enumerate()) == before
    assert not list(tmp_path.glob("*" + PART_SUFFIX))
    (path,) = tmp_path.glob("*.mcap")
    assert payloads(read_all(path)[2]) == [{"mode": "waiting", "reason": "armed"}]
    rec.stop()  # idempotent


def test_two_runs_make_two_files_with_distinct_ids(tmp_path):
    rec = make_recorder(tmp_path)
    rec.start()
    try:
        for run in range(2):
            rec.begin_run({"run": run})
            rec.record("/mode", 0.1, {"mode": "waiting", "reason": f"run {run}"})
            rec.end_run()
    finally:
        rec.stop()
    ids = [i.id for i in RecordingStore(tmp_path).list()]
    assert len(set(ids)) == 2


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
_payloads = st.one_of(
    st.dictionaries(
        st.sampled_from(
            [
                "p",
                "cov",
                "throw_id",
                "event",
                "bounces",
                "rist",
                "mode",
                "reason",
                "image",
                "found",
                "params",
            ]
        ),
        _json_values,
    ),
    _json_values,
)
_channels = st.one_of(
    st.sampled_from(sorted(RECORDED_CHANNELS)),
    st.text(max_size=12),
    st.integers(),
    st.lists(st.integers(), max_size=2),
)
_times = st.one_of(st.floats(), st.integers(-5, 10**12), st.text(max_size=3), st.none())


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(st.tuples(_channels, _times, _payloads), max_size=30))
def test_record_never_raises_and_the_writer_survives_any_input(tmp_path_factory, messages):
    folder = tmp_path_factory.mktemp("fuzz")
    good = ("/mode", 5.0, {"mode": "waiting", "reason": "after the fuzz"})
    rec = make_recorder(folder, images=True)
    rec.start()
    try:
        # anchored as the runtime anchors it: a fuzzed first time past the wall clock's now
        # (1.8e9 s) would otherwise put the run's later, smaller times before the epoch
        rec.begin_run({}, t_run=0.0)
        accepted = sum(bool(rec.record(c, t, p)) for c, t, p in messages)
        assert rec.record(*good)
        rec.end_run()
    finally:
        rec.stop()
    s = rec.stats
    assert s.fault is None and s.dropped == 0
    assert s.written + s.invalid == accepted + 1
    assert s.rejected == len(messages) - accepted
    (path,) = folder.glob("*.mcap")
    assert payloads(read_all(path)[2])[-1] == good[2]


def test_a_disabled_recorder_records_nothing(tmp_path):
    rec = make_recorder(tmp_path, enabled=False)
    rec.start()
    rec.begin_run({})
    assert not rec.record("/mode", 0.1, {"mode": "waiting", "reason": "armed"})
    rec.end_run()
    rec.stop()
    assert not rec.stats.recording and list(tmp_path.iterdir()) == []


def test_end_run_returns_once_the_file_is_listed(tmp_path):
    rec = make_recorder(tmp_path, keep_empty=False)
    store = RecordingStore(tmp_path)
    rec.start()
    try:
        ids = []
        for run in range(3):
            rec.begin_run({"run": run})
            for channel, t, payload in run_messages(frames=5):
                rec.record(channel, t, payload)
            ids.append(rec.end_run())
            # listed the moment end_run returns: "download the newest" gets this run
            assert store.list()[0].id == ids[-1]
            assert not list(tmp_path.glob("*" + PART_SUFFIX))
    finally:
        rec.stop()
    assert sorted(ids) == sorted(i.id for i in store.list()) and len(set(ids)) == 3


def test_a_run_with_no_throw_is_not_kept(tmp_path):
    rec = make_recorder(tmp_path, keep_empty=False)
    rec.start()
    try:
        rec.begin_run({})  # armed, then e-stopped before a throw: a ball on the floor at most
        rec.record("/mode", 0.5, {"mode": "waiting", "reason": "armed"})
        rec.record("/params", 0.5, {"params": {"pid_kp": 0.6}})
        for i in range(3):
            rec.record("/measurement", 0.6 + i / 60, frame_messages(i)[2][2])
        rec.record("/mode", 0.9, {"mode": "e-stopped", "reason": "operator e-stop"})
        assert rec.end_run() is None
        assert rec.stats.discarded == 1
        rec.begin_run({})  # one throw makes it worth keeping
        rec.record("/throw", 1.0, {"throw_id": 1, "event": "start", "bounces": 0})
        kept = rec.end_run()
    finally:
        rec.stop()
    assert [p.name for p in tmp_path.iterdir()] == [f"{kept}.mcap"]
    assert rec.stats.discarded == 1


def test_begin_run_with_the_callers_clock_anchors_log_times_exactly(tmp_path):
    rec = make_recorder(tmp_path)
    rec.start()
    try:
        before = time.time_ns()
        rec.begin_run({}, t_run=100.0)
        after = time.time_ns()
        rec.record("/mode", 103.25, {"mode": "waiting", "reason": "armed"})
        rec.end_run()
    finally:
        rec.stop()
    (path,) = tmp_path.glob("*.mcap")
    _, meta, msgs = read_all(path)
    offset = int(meta[METADATA_RUN]["t_mono_offset_ns"])
    assert before - 100 * 10**9 <= offset <= after - 100 * 10**9
    ((_, _, _, _, log_ns, payload),) = msgs
    assert log_ns == offset + 103_250_000_000 and payload["t_mono"] == 103.25


def test_paced_by_the_loop_the_writer_keeps_up_and_finishes_runs(tmp_path, monkeypatch):
    """With the loop calling idle() after each frame, the writer works only in those gaps
    (a small budget each): every message still lands, in order, and a run still ends."""
    monkeypatch.setattr(writer, "_IDLE_BUDGET_S", 2e-4)  # a few messages per gap
    rec = make_recorder(tmp_path)
    rec.start()
    try:
        rec.begin_run({"paced": True})
        messages = run_messages(frames=60)
        for i in range(0, len(messages), 8):  # one frame's messages, then the loop is idle
            for channel, t, payload in messages[i : i + 8]:
                assert rec.record(channel, t, payload)
            rec.idle()
            time.sleep(0.002)
        deadline = time.monotonic() + 10.0
        while rec.stats.queued and time.monotonic() < deadline:
            rec.idle()
            time.sleep(0.002)
        assert rec.stats.queued == 0
        recording_id = rec.end_run()
    finally:
        rec.stop()
    assert recording_id is not None and rec.stats.dropped == 0
    with open(tmp_path / f"{recording_id}.mcap", "rb") as f:
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages(log_time_order=False)]
    written = [t for t in topics if t in RECORDED_CHANNELS]
    assert written == [channel for channel, _, _ in messages]


def test_encode_json_takes_numpy_and_turns_non_finite_into_null():
    data = encoding_module.encode_json(
        {
            "a": np.array([1.5, np.nan]),
            "b": np.float64(np.inf),
            "c": np.arange(6.0).reshape(2, 3)[:, 0],  # not contiguous: the fallback path
            "d": [np.int64(3), -np.inf],
        }
    )
    assert json.loads(data) == {"a": [1.5, None], "b": None, "c": [0.0, 3.0], "d": [3, None]}
