"""The recorded channels are defined once (``app.recording.channels``): the schema in every
file is the one derived from the channel's type, what the loop records fits it, reading
validates through it; recordings made before the package existed still read and recover; a
corrupt chunk ends the salvage before it; the recorder's fault is worded once."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from app.recording import channels, errors, run_file
from app.recording.channels import RECORDED_CHANNELS, SCHEMAS, schema_name
from app.recording.layout import PART_SUFFIX
from app.recording.reader import load_recording, measurements_by_throw
from app.recording.store import RecordingStore
from core.errors import JugglerError
from core.events import THROW_EVENTS

from .conftest import record_batch_run
from .test_recorder import make_recorder, run_messages

# written by the recorder of commit 073c4e6 (before app/recording/; tests/data/README.md)
BEFORE = Path(__file__).parent / "data" / "recording-073c4e6.mcap"


def _schemas_in(path: Path) -> dict[str, dict]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return {s.name: json.loads(s.data) for s in summary.schemas.values()}


def test_each_channels_schema_is_derived_from_its_type_and_is_valid_json_schema():
    for topic, message in RECORDED_CHANNELS.items():
        schema = SCHEMAS[schema_name(message)]
        Draft202012Validator.check_schema(schema)
        # every field of the type is required, plus the writer's t_mono
        assert schema["required"] == ["t_mono", *message.__annotations__], topic
    event = SCHEMAS["juggler.ThrowEvent"]["properties"]["event"]
    assert event["enum"] == [k.value for k in THROW_EVENTS]


def test_what_the_batch_loop_records_fits_its_types_and_reads_back(tmp_path):
    rec = record_batch_run(tmp_path, seed=2, until_s=1.6, label="channels")
    assert rec.stats.invalid == rec.stats.rejected == 0
    (path,) = tmp_path.glob("*.mcap")
    embedded = _schemas_in(path)
    for name, schema in embedded.items():
        assert schema == SCHEMAS[name], name
    loaded = load_recording(path, RECORDED_CHANNELS)
    assert loaded.complete and loaded.invalid == {} and loaded.undecodable == 0
    topics = {topic for topic, _, _ in loaded.messages}
    assert {"/measurement", "/prediction", "/controller", "/mode", "/throw"} <= topics
    validators = {name: Draft202012Validator(s) for name, s in embedded.items()}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if schema.name.startswith("juggler."):
                errors_ = list(validators[schema.name].iter_errors(json.loads(message.data)))
                assert not errors_, f"{channel.topic}: {errors_[0].message}"


def test_reading_validates_through_the_channel_types(tmp_path):
    rec = make_recorder(tmp_path)
    rec.start()
    try:
        rec.begin_run({})
        for channel, t, payload in run_messages(frames=3):
            rec.record(channel, t, payload)
        # the writer checks only what it needs; reading checks the whole type
        rec.record(
            "/measurement", 2.0, {"throw_id": 1.5, "p": [1, 2, 3], "cov": [0] * 9, "residual_px": 0}
        )
        rec.end_run()
    finally:
        rec.stop()
    (path,) = tmp_path.glob("*.mcap")
    loaded = load_recording(path, ["/measurement", "/throw"])
    assert loaded.invalid == {"/measurement": 1}
    by_throw, malformed = measurements_by_throw(loaded)
    assert malformed == 1 and len(by_throw[1]) == 3
    throws = [p for topic, _, p in loaded.messages if topic == "/throw"]
    assert throws[0] == {"throw_id": 1, "event": "start", "bounces": 0}
    assert "t_mono" not in throws[0]  # the run time is the tuple's, not the payload's
    with pytest.raises(errors.InvalidMessage, match=r"event: .*\(got 'juggled'\)"):
        channels.validate("/throw", {"throw_id": 1, "event": "juggled", "bounces": 0})


def test_a_recording_made_before_the_package_replays_lists_and_recovers(tmp_path):
    from app.cli import main

    loaded = load_recording(BEFORE, RECORDED_CHANNELS)
    assert loaded.complete and loaded.invalid == {} and loaded.undecodable == 0
    by_throw, malformed = measurements_by_throw(loaded)
    assert malformed == 0 and list(by_throw) == [1] and len(by_throw[1]) > 50
    out = tmp_path / "replay.json"
    assert main(["replay", str(BEFORE), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["throws"] == 1 and result["compared_flights"] >= 1
    assert result["max_final_dx_m"] < 1e-5  # the same predictor on the same measurements

    folder = tmp_path / "folder"
    folder.mkdir()
    shutil.copy(BEFORE, folder / BEFORE.name)
    (info,) = RecordingStore(folder).list()
    assert (info.throws, info.bounces, info.recovered) == (1, 1, False)

    # cut off as a crash would leave it: salvaged chunk by chunk, a prefix of the original
    data = BEFORE.read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / f"20261216T085211Z{PART_SUFFIX}").write_bytes(data[: len(data) * 3 // 4])
    (report,) = RecordingStore(cut).recover_incomplete()
    recovered = load_recording(cut / "20261216T085211Z.mcap", RECORDED_CHANNELS)
    assert recovered.complete and 0 < report.messages
    whole = [(c, t) for c, t, _ in loaded.messages]
    assert [(c, t) for c, t, _ in recovered.messages] == whole[: len(recovered.messages)]


def test_a_corrupt_chunk_ends_the_salvage_before_it(tmp_path):
    from tests.test_recordings import _chunked_recording, _messages

    source = _chunked_recording(tmp_path / "src")
    with open(source, "rb") as f:
        chunks = sorted(
            make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset
        )
    assert len(chunks) >= 3
    second = chunks[1]
    data = bytearray(source.read_bytes())
    # a flipped byte in the second chunk's compressed data (its last bytes: not its header)
    data[second.chunk_start_offset + second.chunk_length - 5] ^= 0xFF
    folder = tmp_path / "rec"
    folder.mkdir()
    (folder / f"{source.stem}{PART_SUFFIX}").write_bytes(bytes(data[: len(data) - 100]))
    (report,) = RecordingStore(folder).recover_incomplete()
    got = _messages(folder / source.name)
    original = _messages(source)
    with open(source, "rb") as f:
        in_first = sum(
            1
            for _, _, m in make_reader(f).iter_messages(log_time_order=False)
            if chunks[0].message_start_time <= m.log_time <= chunks[0].message_end_time
        )
    assert report.messages == len(got) and got == original[: len(got)]
    assert 0 < len(got) <= in_first < len(original)


def test_the_errors_have_the_products_root_and_keep_their_builtin_bases():
    assert issubclass(errors.RecordingFileError, JugglerError)
    assert issubclass(errors.RecordingFileError, ValueError)
    assert issubclass(errors.InvalidRecordingId, JugglerError)
    assert issubclass(errors.InvalidRecordingId, ValueError)
    assert issubclass(errors.RecordingNotFound, JugglerError)
    assert issubclass(errors.RecordingNotFound, LookupError)
    assert issubclass(errors.InvalidMessage, JugglerError)
    assert issubclass(errors.InvalidMessage, ValueError)


def test_a_full_disk_is_reported_once_as_recording_stopped(tmp_path, monkeypatch):
    from app.config import load_settings
    from app.runtime import Runtime

    monkeypatch.setattr(run_file, "open_output", lambda path: open("/dev/full", "wb"))
    rt = Runtime(
        load_settings(
            None,
            {
                "sim.auto_throw": False,
                "robot.rsi.listen_port": 0,
                "recordings.dir": str(tmp_path),
                "safety.watchdog_s": 2.0,
            },
        )
    )
    rt.start()
    try:
        assert rt.wait_ready(10.0) == ()
        rt.arm()
        deadline = time.monotonic() + 5.0
        while rt.recorder.stats.fault is None and time.monotonic() < deadline:
            time.sleep(0.01)
        fault = rt.recorder.stats.fault
        assert fault is not None and fault.startswith("disk full: ")
        shown: list[str] = []
        while not shown and time.monotonic() < deadline + 5.0:  # the next published state
            shown = [f for f in rt.state().faults if "disk full" in f]
            time.sleep(0.01)
        assert shown == [f"recording stopped: {fault}"]
    finally:
        rt.stop()
