"""Files (issue 14, item 5): nothing follows a link planted in the calibration folder — not an
upload, not the listing, not a lookup — and a cut-off recording in a full folder is kept
untouched, named as waiting for space, and recovered once there is room.
"""

import errno
import hashlib
import logging
import os
import shutil
import threading
from collections import namedtuple

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.auth import ApiToken
from app.recording.store import RecordingStore
from app.runtime import Runtime
from app.server import create_app
from core.settings import Settings

TOKEN = ApiToken("files-test-token-0123456789", "settings")
AUTH = {"Authorization": f"Bearer {TOKEN.value}"}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("files")
    s = Settings()
    s = s.model_copy(
        update={
            "server": s.server.model_copy(
                update={"calibration_dir": tmp / "calibration", "allowed_hosts": ("testserver",)}
            ),
            "robot": s.robot.model_copy(
                update={"rsi": s.robot.rsi.model_copy(update={"listen_port": 0})}
            ),
            "recordings": s.recordings.model_copy(update={"dir": tmp / "recordings"}),
            "sim": s.sim.model_copy(update={"auto_throw": False}),
        }
    )
    (tmp / "calibration").mkdir()
    with TestClient(create_app(Runtime(s), token=TOKEN, scene=False)) as c:
        c.folder = tmp / "calibration"
        c.outside = tmp / "outside"
        c.outside.mkdir()
        yield c


def _png(seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (24, 24), dtype=np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


def _name(png: bytes, camera: str = "left") -> str:
    return f"{camera}-{hashlib.sha256(png).hexdigest()[:16]}.png"


def _upload(client, png: bytes):
    return client.post(
        "/api/calibration/images",
        data={"camera": "left"},
        files={"file": ("a.png", png, "image/png")},
        headers=AUTH,
    )


def test_an_upload_never_writes_through_a_planted_link(client):
    png = _png(1)
    victim = client.outside / "victim.txt"
    victim.write_text("precious\n")
    link = client.folder / _name(png)
    link.symlink_to(victim)  # another local user planted it, guessing the next image's name
    try:
        r = _upload(client, png)
        assert r.status_code == 409 and "not an image file" in r.json()["detail"], r.text
        assert victim.read_text() == "precious\n"
        assert link.is_symlink() and os.readlink(link) == str(victim)
    finally:
        link.unlink()
    # nothing of the attempt is left behind (the temporary file is gone)
    assert sorted(p.name for p in client.folder.iterdir()) == []


def test_a_dangling_link_is_not_followed_to_create_a_file_elsewhere(client):
    png = _png(2)
    target = client.outside / "created-by-upload.png"
    link = client.folder / _name(png)
    link.symlink_to(target)
    try:
        assert _upload(client, png).status_code == 409
        assert not target.exists()
    finally:
        link.unlink()


def test_an_upload_is_stored_whole_as_a_regular_file_once(client):
    png = _png(3)
    r = _upload(client, png)
    assert r.status_code == 201
    path = client.folder / r.json()["name"]
    assert path.is_file() and not path.is_symlink() and path.read_bytes() == png
    again = _upload(client, png)  # the same image: already there, nothing rewritten
    assert again.status_code == 200 and again.json() == r.json()
    assert [p.name for p in client.folder.iterdir()] == [path.name]
    path.unlink()


def test_the_listing_and_lookups_do_not_follow_links(client):
    big = client.outside / "big.bin"
    big.write_bytes(b"x" * 123_457)
    links = {
        "left-0123456789abcdef.png": big,  # would report the target's size
        "left-00000000000000ff.png": client.outside,  # a folder
        "right-aaaaaaaaaaaaaaaa.png": client.outside / "missing",  # dangling
    }
    for name, target in links.items():
        (client.folder / name).symlink_to(target)
    try:
        assert client.get("/api/calibration/images").json() == []
        assert client.get("/api/calibration").json()["images"] == []
        for name in links:
            r = client.delete(f"/api/calibration/images/{name}", headers=AUTH)
            assert r.status_code == 404, name
            r = client.post("/api/calibration/camera", json={"images": [name]}, headers=AUTH)
            assert r.status_code == 404, name  # a calibration never reads through a link
            assert (client.folder / name).is_symlink()
    finally:
        for name in links:
            (client.folder / name).unlink()


# -- recovery of a cut-off recording in a full folder ------------------------------------------

Usage = namedtuple("Usage", "total used free")


def _cut_off(folder):
    from tests.test_recordings import _chunked_recording

    whole = _chunked_recording(folder.parent / f"source-{folder.name}")
    data = whole.read_bytes()
    folder.mkdir(parents=True, exist_ok=True)
    part = folder / f"{whole.stem}.mcap.part"
    part.write_bytes(data[: len(data) * 2 // 3])  # what a crash leaves
    return part


def _full(free_bytes: int):
    real = shutil.disk_usage

    def usage(path):
        u = real(path)
        return Usage(u.total, u.total - free_bytes, free_bytes)

    return usage


def test_a_full_folder_keeps_the_cut_off_recording_and_says_it_waits(tmp_path, monkeypatch, caplog):
    part = _cut_off(tmp_path / "recordings")
    before = part.read_bytes()
    store = RecordingStore(tmp_path / "recordings")
    monkeypatch.setattr(shutil, "disk_usage", _full(4096))
    with caplog.at_level(logging.WARNING, logger="app.recording"):
        assert store.recover_incomplete() == []
    (waiting,) = store.waiting
    assert waiting.name == part.name and waiting.free_bytes == 4096
    assert waiting.needed_bytes >= len(before)
    assert f"{part.name} waits for free space" in caplog.text and "MB are free" in caplog.text
    assert part.read_bytes() == before  # untouched
    assert sorted(p.name for p in part.parent.iterdir()) == [part.name]  # no partial copy
    monkeypatch.undo()  # room again
    (report,) = store.recover_incomplete()
    assert store.waiting == () and report.messages > 0 and not part.exists()


def test_a_folder_that_fills_up_during_recovery_loses_nothing(tmp_path, monkeypatch, caplog):
    from app.recording import salvage

    part = _cut_off(tmp_path / "recordings")
    before = part.read_bytes()
    real = salvage.salvage_chunks

    def disk_full(source, out_path, recovered_from):
        out_path.write_bytes(b"\x89MCAP0\r\n partial")  # some of the copy made it
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(salvage, "salvage_chunks", disk_full)
    store = RecordingStore(tmp_path / "recordings")
    with caplog.at_level(logging.WARNING, logger="app.recording"):
        assert store.recover_incomplete() == []
    assert [w.name for w in store.waiting] == [part.name]
    assert "waits for free space" in caplog.text
    assert part.read_bytes() == before
    assert sorted(p.name for p in part.parent.iterdir()) == [part.name]
    monkeypatch.setattr(salvage, "salvage_chunks", real)
    assert len(store.recover_incomplete()) == 1 and store.waiting == ()


def test_the_server_retries_until_there_is_room(tmp_path, monkeypatch):
    from app.server import recover_recordings

    part = _cut_off(tmp_path / "recordings")
    store = RecordingStore(tmp_path / "recordings")
    real = shutil.disk_usage
    calls = []

    def usage(path):  # full for the first three looks, then room
        calls.append(path)
        return _full(0)(path) if len(calls) <= 3 else real(path)

    monkeypatch.setattr(shutil, "disk_usage", usage)
    stop = threading.Event()
    th = threading.Thread(target=recover_recordings, args=(store, stop, 0.02))
    th.start()
    th.join(timeout=30)
    assert not th.is_alive()
    assert not part.exists() and [i.recovered for i in store.list()] == [True]
    # and it stops waiting when the server stops
    part2 = _cut_off(tmp_path / "recordings2")
    store2 = RecordingStore(part2.parent)
    monkeypatch.setattr(shutil, "disk_usage", _full(0))
    th = threading.Thread(target=recover_recordings, args=(store2, stop, 60.0))
    th.start()
    stop.set()
    th.join(timeout=5)
    assert not th.is_alive() and part2.exists()
