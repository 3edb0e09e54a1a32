"""The recordings folder: crash recovery (real SIGKILL, every cut point), safe ids, listing,
deletion, and the HTTP router."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi import FastAPI, Header, HTTPException
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from app.api.recordings import make_router
from app.recording.channels import DERIVED_CHANNELS
from app.recording.errors import InvalidRecordingId, RecordingFileError, RecordingNotFound
from app.recording.layout import MCAP_MAGIC, PART_SUFFIX, validate_id
from app.recording.reader import load_recording
from app.recording.store import RecordingStore

from .test_recorder import make_recorder, run_messages

ROOT = Path(__file__).resolve().parent.parent


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [
            (c.topic, m.log_time, m.data)
            for _, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]


def _wait_for_a_flush(rec, before: int) -> None:
    """Until the writer has drained its queue and flushed since the burst began (its file
    was ``before`` bytes then; its flushes are timed: a fixed sleep gives one chunk on a
    loaded machine)."""
    deadline = time.monotonic() + 10.0
    while (rec.stats.queued or rec.stats.bytes == before) and time.monotonic() < deadline:
        time.sleep(0.005)


def _chunked_recording(tmp_path: Path) -> Path:
    """A finished recording with several chunks (the writer flushes between bursts)."""
    rec = make_recorder(tmp_path)
    rec.start()
    try:
        rec.begin_run({"test": "chunks"})
        burst_start = rec.stats.bytes
        for k, (channel, t, payload) in enumerate(run_messages(frames=40)):
            rec.record(channel, t, payload)
            if k % 60 == 59:
                _wait_for_a_flush(rec, burst_start)
                burst_start = rec.stats.bytes
        rec.end_run()
    finally:
        rec.stop()
    (path,) = tmp_path.glob("*.mcap")
    return path


CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from app.recording.writer import Recorder
    from core.settings import RecordingSettings
    from tests.test_recorder import frame_messages

    rec = Recorder(RecordingSettings(dir=Path(sys.argv[1]), flush_interval_s=0.5))
    rec.start()
    rec.begin_run({"child": "sigkill"})
    rec.record("/throw", time.monotonic(), {"throw_id": 7, "event": "start", "bounces": 0})
    print("recording", flush=True)
    i = 0
    while True:
        for channel, t, payload in frame_messages(i, throw_id=7, t0=time.monotonic()):
            rec.record(channel, t, payload)
        i = (i + 1) % 50
        time.sleep(1 / 60)
    """
)


def test_recording_killed_with_sigkill_is_recovered_losing_under_a_second(tmp_path):
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout.readline().strip() == "recording"
        time.sleep(1.8)
        t_kill = time.monotonic()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL
    (part,) = tmp_path.glob("*" + PART_SUFFIX)
    store = RecordingStore(tmp_path)
    assert store.list() == []  # a cut-off file is not listed before recovery

    (report,) = store.recover_incomplete()
    assert report.id == part.name[: -len(PART_SUFFIX)]
    assert report.messages > 100
    assert report.last_log_time_ns / 1e9 >= t_kill - 1.0
    assert not part.exists()

    (info,) = store.list()
    assert info.recovered and info.id == report.id and info.throws == 1
    topics = {t for t, _, _ in _messages(store.path(info.id))}
    assert {"/measurement", "/prediction", "/rsi", "/controller", "/throw"} <= topics
    assert set(DERIVED_CHANNELS) <= topics
    assert store.recover_incomplete() == []  # nothing left to do


def test_recovery_from_any_cut_point_yields_a_valid_prefix(tmp_path):
    source = _chunked_recording(tmp_path / "src")
    original = _messages(source)
    data = source.read_bytes()
    # cuts in the data section (the summary after it repeats the schemas, ~25 kB), and one
    # in the footer; the footer is opcode, length, summary start, summary offset start, crc
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - len(MCAP_MAGIC) - 20)
    cuts = sorted(np.random.default_rng(0).integers(8, summary_start, 12).tolist())
    cuts.append(len(data) - 3)
    recovered_counts = []
    for k, cut in enumerate(cuts):
        folder = tmp_path / f"cut{k}"
        folder.mkdir()
        (folder / f"{source.stem}{PART_SUFFIX}").write_bytes(data[:cut])
        store = RecordingStore(folder)
        store.recover_incomplete()
        files = list(folder.glob("*.mcap"))
        if not files:
            recovered_counts.append(0)
            continue
        got = _messages(files[0])
        assert got == original[: len(got)]
        # the rebuilt summary indexes chunks by channel: topic-filtered reads see them all
        with open(files[0], "rb") as f:
            measurements = [
                m.data
                for _, _, m in make_reader(f).iter_messages(
                    topics=["/measurement"], log_time_order=False
                )
            ]
        assert measurements == [d for t, _, d in got if t == "/measurement"]
        recovered_counts.append(len(got))
        assert store.list()[0].recovered
    assert recovered_counts == sorted(recovered_counts)
    assert recovered_counts[-1] == len(original)  # only the footer was cut
    assert 0 < recovered_counts[len(cuts) // 2] < len(original)


def test_cut_off_mcap_is_repaired_in_place_and_garbage_is_set_aside(tmp_path):
    source = _chunked_recording(tmp_path / "src")
    folder = tmp_path / "rec"
    folder.mkdir()
    data = source.read_bytes()
    (folder / source.name).write_bytes(data[: int(len(data) * 0.7)])
    (folder / f"20200101T000000Z{PART_SUFFIX}").write_bytes(b"")
    (folder / f"20200101T000001Z{PART_SUFFIX}").write_bytes(b"this is not an mcap file" * 10)
    (folder / "notes.txt").write_text("left alone")
    # cut before the first chunk: no complete message
    (folder / f"20200101T000002Z{PART_SUFFIX}").write_bytes(data[:120])
    (folder / "20200101T000003Z.mcap").write_bytes(data[:120])

    reports = RecordingStore(folder).recover_incomplete()
    assert [r.id for r in reports] == [source.stem]
    names = sorted(p.name for p in folder.iterdir())
    assert names == sorted(
        [
            source.name,
            f"20200101T000001Z{PART_SUFFIX}.corrupt",
            "notes.txt",
            "20200101T000003Z.mcap.corrupt",
        ]
    )
    assert RecordingStore(folder).list()[0].recovered


def test_an_unchunked_file_is_recovered_record_by_record(tmp_path):
    from mcap.writer import Writer

    buf = tmp_path / "src.mcap"
    with open(buf, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        ch = w.register_channel("/throw", "json", w.register_schema("x", "jsonschema", b"{}"))
        for i in range(20):
            w.add_message(
                ch,
                10**8 * i,
                json.dumps({"throw_id": i // 10, "event": "start", "bounces": 0}).encode(),
                0,
            )
        w.finish()
    data = buf.read_bytes()
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / f"20260101T000000Z{PART_SUFFIX}").write_bytes(data[: len(data) // 2])
    (report,) = RecordingStore(tmp_path / "rec").recover_incomplete()
    got = _messages(tmp_path / "rec" / "20260101T000000Z.mcap")
    assert 0 < report.messages == len(got) < 20
    assert got == _messages(buf)[: len(got)]


def test_a_part_file_locked_by_a_live_recorder_is_left_alone(tmp_path):
    path = tmp_path / f"20260101T000000Z{PART_SUFFIX}"
    path.write_bytes(b"\x89MCAP0\r\n")
    with open(path, "rb+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        assert RecordingStore(tmp_path).recover_incomplete() == []
    assert path.exists()


@pytest.mark.parametrize(
    "bad",
    [
        "",
        ".",
        "..",
        "../etc/passwd",
        "a/b",
        "a\\b",
        ".hidden",
        "a..b",
        "x" * 129,
        "bad id",
        "nul\x00",
        "ü",
        "-rf",
    ],
)
def test_ids_that_could_leave_the_folder_are_rejected(tmp_path, bad):
    with pytest.raises(InvalidRecordingId, match="invalid recording id"):
        validate_id(bad)
    with pytest.raises(InvalidRecordingId):
        RecordingStore(tmp_path).path(bad)


def test_path_refuses_missing_files_and_symlinks_out_of_the_folder(tmp_path):
    folder = tmp_path / "rec"
    folder.mkdir()
    outside = tmp_path / "secret.mcap"
    outside.write_bytes(b"x")
    (folder / "escape.mcap").symlink_to(outside)
    store = RecordingStore(folder)
    with pytest.raises(RecordingNotFound):
        store.path("escape")
    with pytest.raises(RecordingNotFound):
        store.path("20260101T000000Z")
    assert store.list() == []


def test_load_recording_validates_the_file(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        load_recording(tmp_path / "missing.mcap", ["/measurement"])
    (tmp_path / "text.mcap").write_text("hello")
    with pytest.raises(ValueError, match="not an MCAP file"):
        load_recording(tmp_path / "text.mcap", ["/measurement"])
    source = _chunked_recording(tmp_path / "src")
    full = load_recording(source, ["/measurement"])
    assert full.complete and len(full.messages) == 40
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    partial = load_recording(cut, ["/measurement"])
    assert not partial.complete and partial.messages == full.messages[: len(partial.messages)]


# -- HTTP -------------------------------------------------------------------------------

TOKEN = "recordings-test-token"


def _require_token(authorization: str | None = Header(default=None)) -> None:
    if authorization != f"Bearer {TOKEN}":
        raise HTTPException(401, detail="missing or wrong bearer token")


@pytest.fixture
def client_and_store(tmp_path):
    source = _chunked_recording(tmp_path)
    store = RecordingStore(tmp_path)
    app = FastAPI()
    app.include_router(make_router(store, _require_token))
    with TestClient(app) as client:
        yield client, store, source


def test_api_lists_downloads_and_deletes(client_and_store):
    client, store, source = client_and_store
    listing = client.get("/api/recordings")
    assert listing.status_code == 200
    (item,) = listing.json()
    assert item["id"] == source.stem and item["throws"] == 2 and item["bounces"] == 2
    assert item["size_bytes"] == source.stat().st_size and item["recovered"] is False
    assert item["duration_s"] > 0 and item["start_time"].startswith(source.stem[:4])

    got = client.get(f"/api/recordings/{source.stem}")
    assert got.status_code == 200 and got.content == source.read_bytes()
    assert got.headers["content-type"] == "application/octet-stream"
    assert f'filename="{source.stem}.mcap"' in got.headers["content-disposition"]

    assert client.delete(f"/api/recordings/{source.stem}").status_code == 401
    assert source.exists()
    auth = {"Authorization": f"Bearer {TOKEN}"}
    deleted = client.delete(f"/api/recordings/{source.stem}", headers=auth)
    assert deleted.status_code == 204 and deleted.content == b""
    assert not source.exists() and client.get("/api/recordings").json() == []
    assert client.delete(f"/api/recordings/{source.stem}", headers=auth).status_code == 404


@pytest.mark.parametrize("bad", ["a..b", ".hidden", "bad%20id", "x" * 200, "%2E%2E"])
def test_api_rejects_malformed_ids_with_400_and_unknown_with_404(client_and_store, bad):
    client, _, _ = client_and_store
    r = client.get(f"/api/recordings/{bad}")
    assert r.status_code == 400 and "invalid recording id" in r.json()["detail"]
    r = client.delete(f"/api/recordings/{bad}", headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 400
    r = client.get("/api/recordings/20990101T000000Z")
    assert r.status_code == 404 and "no recording" in r.json()["detail"]


def test_listing_reads_throws_from_files_of_other_tools(tmp_path):
    from mcap.writer import Writer

    with open(tmp_path / "foreign.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/throw", "json", w.register_schema("x", "jsonschema", b"{}"))
        for i, ev in enumerate(["start", "caught", "bounce"]):
            w.add_message(
                ch,
                10**9 * (i + 1),
                json.dumps({"throw_id": 4, "event": ev, "bounces": i}).encode(),
                0,
            )
        w.finish()
    (info,) = RecordingStore(tmp_path).list()
    assert (info.id, info.throws, info.bounces, info.recovered) == ("foreign", 1, 2, False)
    assert info.duration_s == pytest.approx(2.0)


@pytest.fixture(scope="module")
def valid_bytes(tmp_path_factory) -> bytes:
    return _chunked_recording(tmp_path_factory.mktemp("valid")).read_bytes()


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_damaged_files_never_crash_recovery_or_reading(tmp_path_factory, valid_bytes, data):
    """Random bytes, or a real recording with a slice overwritten and maybe cut: recovery
    and reading either succeed or raise their own error, and whatever is recovered reads
    back (a damaged file that still has its footer is listed as it is, not recovered)."""
    if data.draw(st.booleans()):
        blob = data.draw(st.sampled_from([b"", MCAP_MAGIC])) + data.draw(st.binary(max_size=300))
    else:
        start = data.draw(st.integers(0, len(valid_bytes) - 1))
        junk = data.draw(st.binary(min_size=1, max_size=64))
        blob = valid_bytes[:start] + junk + valid_bytes[start + len(junk) :]
        blob = blob[: data.draw(st.integers(start, len(blob)))]
    folder = tmp_path_factory.mktemp("damaged")
    (folder / f"20260101T000000Z{PART_SUFFIX}").write_bytes(blob)
    (folder / "20260101T000001Z.mcap").write_bytes(blob)
    try:
        load_recording(folder / "20260101T000001Z.mcap", ["/measurement", "/throw"])
    except RecordingFileError:
        pass
    store = RecordingStore(folder)
    store.recover_incomplete()
    recovered = [info for info in store.list() if info.recovered]
    for info in recovered:
        _messages(store.path(info.id))
