"""Recordings against Foxglove's official JSON schemas (``tests/data/foxglove-jsonschema``,
Foxglove's published files): in a live run's recording every ``foxglove.*`` message
validates, the embedded schemas are the official ones, every ``juggler.*`` message
validates against the schema embedded with it, and log times are today's wall clock."""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft7Validator, Draft202012Validator
from mcap.reader import make_reader

from app.config import load_settings
from app.recording.store import RecordingStore
from app.runtime import Runtime
from app.state import Mode

from .test_recorder import make_recorder, run_messages

OFFICIAL = Path(__file__).parent / "data" / "foxglove-jsonschema"


def _official(schema_name: str) -> dict:
    return json.loads((OFFICIAL / f"{schema_name.removeprefix('foxglove.')}.json").read_text())


def validate_recording(path: Path) -> dict[str, int]:
    """Validate every message of ``path``; returns the number of messages per schema name.
    ``foxglove.*`` against Foxglove's official schema (draft 7, as published), the others
    against the schema embedded in the file (draft 2020-12, as declared)."""
    counts: dict[str, int] = {}
    validators: dict[str, Draft7Validator | Draft202012Validator] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            if schema.name not in validators:
                embedded = json.loads(schema.data)
                if schema.name.startswith("foxglove."):
                    official = _official(schema.name)
                    assert embedded == official, f"{schema.name}: not the official schema"
                    validators[schema.name] = Draft7Validator(official)
                else:
                    Draft202012Validator.check_schema(embedded)
                    validators[schema.name] = Draft202012Validator(embedded)
            payload = json.loads(message.data)
            errors = sorted(validators[schema.name].iter_errors(payload), key=str)
            assert not errors, f"{channel.topic} ({schema.name}): {errors[0].message}"
            counts[schema.name] = counts.get(schema.name, 0) + 1
    return counts


@pytest.fixture(scope="module")
def live_recording(tmp_path_factory) -> tuple[Path, float, float]:
    """A live run on the simulated rig (arm, one throw, a hit, disarm), recorded with
    images on; also the wall-clock time just before arming and just after disarming."""
    folder = tmp_path_factory.mktemp("live")
    rt = Runtime(
        load_settings(
            None,
            {
                "sim.auto_throw": False,
                "robot.rsi.listen_port": 0,
                "robot.rsi.responder": "thread",
                "recordings.dir": str(folder),
                "recordings.images": True,
                "safety.watchdog_s": 2.0,
            },
        )
    )
    rt.start()
    try:
        assert rt.wait_ready(10.0) == ()
        before = time.time()
        rt.arm()
        deadline = time.monotonic() + 5.0
        while rt.state().mode is not Mode.WAITING and time.monotonic() < deadline:
            time.sleep(0.01)
        rt.throw()
        deadline = time.monotonic() + 5.0
        while rt.sim.snapshot().racket_hits < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        rt.disarm()
        after = time.time()
        # disarm returned: the run's file is already listed
        listed = RecordingStore(folder).list()
    finally:
        rt.stop()
    assert len(listed) == 1 and listed[0].throws == 1
    return RecordingStore(folder).path(listed[0].id), before, after


def test_a_live_recording_validates_against_the_official_foxglove_schemas(live_recording):
    path, _, _ = live_recording
    counts = validate_recording(path)
    assert counts["foxglove.SceneUpdate"] > 10 and counts["foxglove.FrameTransform"] > 10
    for name in ("juggler.Measurement", "juggler.ImpactPrediction", "juggler.RsiCycle"):
        assert counts[name] > 5, name


def test_a_live_recording_shows_todays_date_in_the_mcap_reader(live_recording):
    path, before, after = live_recording
    with open(path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        first = next(iter(reader.iter_messages()))[2]
    start, end = stats.message_start_time / 1e9, stats.message_end_time / 1e9
    assert before - 0.5 <= start <= end <= after + 0.5
    assert datetime.fromtimestamp(start, UTC).date() == datetime.now(UTC).date()
    # the run's monotonic clock rides along in each message
    payload = json.loads(first.data)
    assert 0.0 < payload["t_mono"] < 3600.0


def test_images_and_every_channel_validate(tmp_path):
    rng = np.random.default_rng(1)
    rec = make_recorder(tmp_path, images=True, image_every=2)
    rec.start()
    try:
        rec.begin_run({})
        for channel, t, payload in run_messages(frames=12):
            assert rec.record(channel, t, payload)
            if channel == "/measurement":
                for camera in ("left", "right"):
                    image = rng.integers(0, 256, (48, 64), dtype=np.uint8)
                    rec.record_image(camera, t, image)
        rec.end_run()
    finally:
        rec.stop()
    assert rec.stats.invalid == rec.stats.dropped == 0
    (path,) = tmp_path.glob("*.mcap")
    counts = validate_recording(path)
    assert counts["foxglove.CompressedImage"] == 12  # every 2nd of 12 frames, two cameras
    assert set(counts) >= {
        "juggler.Detection",
        "juggler.ControllerOutput",
        "juggler.ThrowEvent",
        "juggler.Truth",
        "juggler.Params",
        "juggler.Fault",
        "juggler.ModeChange",
        "foxglove.SceneUpdate",
        "foxglove.FrameTransform",
    }
