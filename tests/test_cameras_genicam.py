"""GenICam camera pairs: the device-to-host clock and the frame count on their own, the pair's
threads against cameras in memory (pairing, triggers, a camera lost and found, lifecycle), the
install hints, and the Aravis backend against two emulated GigE Vision cameras.

The emulated cameras (Debian's ``arv-fake-gv-camera-0.8``) run with the pair in a private
network namespace (``tests/genicam_emulator.py``; needs root, as in CI). Without Aravis, the
emulator or the namespace those tests skip loudly — unless ``REQUIRE_ARAVIS=1`` (CI), where
that is a failure.
"""

from __future__ import annotations

import json
import math
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from core.settings import CameraRigSettings, Settings
from hardware.cameras import CameraError, GenICamCameraPair, open_camera_pair
from hardware.cameras._genicam import DeviceClock, FrameCounter, Grab, HarvestersBackend

# --- the device clock and the frame count -------------------------------------------------


def test_device_clock_follows_a_drifting_camera_through_delays_and_stalls() -> None:
    """20 minutes at 60 Hz of a camera clock 1000 s ahead and 80 ppm slow (the hard direction:
    the least delayed arrival then ages in the window), arrivals delayed by 1 ms plus random
    transport, and a host stalled for half a second every minute: every frame lands within
    0.4 ms of its true time plus the least delay. A first-frame offset (a naive mapping) ends
    up ~100 ms off."""
    rate, drift, min_delay = 60.0, -80e-6, 1e-3
    n = int(1200 * rate)
    t_true = np.arange(n) / rate  # host times of the exposures
    t_device = 1000.0 + t_true * (1.0 + drift)
    delay = min_delay + np.random.default_rng(0).exponential(2e-3, n)
    delay[np.arange(n) % 3600 < 30] += 0.5  # a stalled host reads late
    clock = DeviceClock(window_s=4.0)
    t_host = np.array(
        [clock.to_host(d, t + dl) for d, t, dl in zip(t_device, t_true, delay, strict=True)]
    )
    settled = t_true > 4.0
    assert np.max(np.abs(t_host - (t_true + min_delay))[settled]) < 0.4e-3
    naive = t_device + (t_true[0] + delay[0] - t_device[0])
    assert abs(naive[-1] - (t_true[-1] + min_delay)) > 0.05


def test_device_clock_starts_over_when_the_camera_clock_goes_back() -> None:
    clock = DeviceClock()
    for k in range(100):
        clock.to_host(50.0 + k / 60, 10.0 + k / 60 + 0.002)
    # the camera restarted: its clock counts from 0 again, the host's goes on
    t = clock.to_host(0.0, 12.0)
    assert t == pytest.approx(12.0)
    assert clock.offset == pytest.approx(12.0)
    clock.reset()
    assert clock.offset is None


def test_frame_counter_unwraps_gige_block_ids_and_goes_on_after_a_reopen() -> None:
    counter = FrameCounter()
    ids = [65533, 65534, 65535, 1, 2, 4]  # 0 is never sent; 3 was lost
    counts = [counter.next(i) for i in ids]
    assert counts == [65533, 65534, 65535, 65536, 65537, 65539]
    counter.resume()  # reopened: the camera numbers anew
    assert counter.next(7) == 65540
    assert counter.next(8) == 65541
    assert counter.next(2) == 65542  # a restarted count, not a wrap
    wide = FrameCounter()  # 64-bit ids (GigE Vision 2, USB3 Vision) never wrap
    assert [wide.next(i) for i in (70000, 70001, 70003)] == [70000, 70001, 70003]


# --- the pair against cameras in memory ---------------------------------------------------


class FakeCamera:
    """A camera in memory: a frame on every slot of the host's ``1/rate`` grid (buffered: a
    late reader gets the slots it missed at once), or on each software trigger; its own clock
    ``offset`` s ahead of the host's, 16-bit frame ids from ``first_id``."""

    def __init__(self, world: FakeCameras, serial: str, rig: CameraRigSettings) -> None:
        self.world, self.serial, self.rig = world, serial, rig
        self.offset = world.offsets[serial]
        self.frame_id = world.first_id
        self.triggers: queue.Queue[float] = queue.Queue()
        self.started = self.closed = False
        self._paced = threading.Event()
        self._slot: int | None = None

    def _grab(self, t_host: float) -> Grab:
        self.frame_id = self.frame_id % 0xFFFF + 1
        size = self.world.image_size or (self.rig.height, self.rig.width)
        image = np.full(size, self.frame_id % 256, np.uint8)
        return Grab(self.frame_id, t_host + self.offset, 0.0, image)

    def start(self) -> None:
        self.started = True

    def grab(self, timeout_s: float) -> Grab | None:
        if self.serial in self.world.unplugged:
            self._paced.wait(timeout_s)
            return None
        if self.rig.trigger == "software":
            try:
                return self._grab(self.triggers.get(timeout=timeout_s))
            except queue.Empty:
                return None
        period = 1.0 / self.rig.rate_hz
        if self._slot is None:
            self._slot = math.ceil(time.monotonic() / period)
        t = self._slot * period  # one grid for both cameras, like one trigger line
        self._slot += 1
        self._paced.wait(max(0.0, t - time.monotonic()))
        return self._grab(t)

    def trigger(self) -> None:
        if self.serial in self.world.unplugged:
            raise CameraError("TriggerSoftware", "write_register timeout")
        self.world.triggered[self.serial] += 1
        self.triggers.put(time.monotonic())

    def alive(self) -> bool:
        return self.serial not in self.world.unplugged

    def close(self) -> None:
        self.closed = True


class FakeCameras:
    """The backend: cameras ``serials``, each may be unplugged and plugged in again."""

    name = "Fake"

    def __init__(self, serials: tuple[str, ...], first_id: int = 65530) -> None:
        self.serials = serials
        self.first_id = first_id
        self.offsets = {s: 1000.0 * (i + 1) for i, s in enumerate(serials)}
        self.unplugged: set[str] = set()
        self.opened: list[FakeCamera] = []
        self.triggered = dict.fromkeys(serials, 0)
        self.image_size: tuple[int, int] | None = None
        self.refuse: tuple[str, str] | None = None  # a CameraError's where and problem

    def discover(self) -> list[str]:
        return [s for s in self.serials if s not in self.unplugged]

    def open(self, serial: str, rig: CameraRigSettings) -> FakeCamera:
        if self.refuse is not None:
            raise CameraError(*self.refuse)
        camera = FakeCamera(self, serial, rig)
        self.opened.append(camera)
        return camera

    def close(self) -> None:
        pass


def genicam_rig(**kw) -> CameraRigSettings:
    values = {"source": "genicam", "devices": ("L", "R"), "rate_hz": 50.0, "trigger": "free"}
    return CameraRigSettings(**(values | kw))


def pair_threads() -> list[str]:
    return [th.name for th in threading.enumerate() if th.name.startswith("genicam")]


def wait_until(condition, timeout_s: float = 10.0, pair: GenICamCameraPair | None = None) -> bool:
    """Polls ``condition`` (draining the pair's frames meanwhile) until true or timed out."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        if pair is not None:
            pair.read(0.02)
        else:
            time.sleep(0.02)
    return True


def read_pairs(pair: GenICamCameraPair, n: int, timeout_s: float = 10.0) -> list:
    frames, deadline = [], time.monotonic() + timeout_s
    while len(frames) < n and time.monotonic() < deadline:
        frame = pair.read(0.2)
        if frame is not None:
            frames.append(frame)
    return frames


def assert_counts_increase(frames: list) -> None:
    for cam in (0, 1):
        counts = [f.counters[cam] for f in frames]
        assert all(b > a for a, b in zip(counts, counts[1:], strict=False)), counts
    times = [f.t_trigger for f in frames]
    assert all(b > a for a, b in zip(times, times[1:], strict=False))


@pytest.mark.parametrize("trigger", ["free", "hardware", "software"])
def test_pair_delivers_paired_frames_across_the_id_wrap(trigger: str) -> None:
    cameras = FakeCameras(("L", "R", "X"))
    # software: the two triggers are two calls, a busy host may part them by milliseconds
    rate = 20.0 if trigger == "software" else 50.0
    pair = GenICamCameraPair(genicam_rig(trigger=trigger, rate_hz=rate), backend=cameras)
    pair.start()
    try:
        frames = read_pairs(pair, 15)
        stats = pair.stats
    finally:
        pair.stop()
    assert len(frames) == 15
    assert_counts_increase(frames)
    assert max(f.counters[0] for f in frames) > 0xFFFF  # counted on through 65535 → 1
    assert frames[0].left.shape == (480, 640) and not frames[0].left.flags.writeable
    assert stats.problem is None and stats.desyncs == 0
    # the cameras' clocks are 1000 s and 2000 s ahead: both mapped onto the host's
    assert abs(frames[-1].t_trigger - time.monotonic()) < 5.0
    assert [c.serial for c in cameras.opened] == ["L", "R"]
    assert all(c.started and c.closed for c in cameras.opened)
    if trigger == "software":
        assert cameras.triggered["L"] >= 15 and cameras.triggered["R"] >= 15
    assert pair_threads() == []


def test_absent_camera_names_the_setting_and_lists_what_was_found() -> None:
    cameras = FakeCameras(("L", "X", "Y"))
    pair = GenICamCameraPair(genicam_rig(), backend=cameras)
    with pytest.raises(CameraError) as err:
        pair.start()
    message = str(err.value)
    assert "camera right (camera_rig.devices[1] = 'R')" in message
    assert "found: L, X, Y" in message
    assert cameras.opened == [] and pair_threads() == []


def test_a_camera_that_refuses_the_settings_fails_start_and_is_released() -> None:
    cameras = FakeCameras(("L", "R"))
    cameras.refuse = ("camera_rig.width = 6000", "the camera takes 16–2048 px in steps of 16")
    with pytest.raises(
        CameraError, match=r"camera left \(camera_rig.devices\[0\] = 'L'\): camera_rig.width"
    ):
        GenICamCameraPair(genicam_rig(), backend=cameras).start()
    with pytest.raises(CameraError, match="both cameras have serial 'L'"):
        GenICamCameraPair(genicam_rig(devices=("L", "L")), backend=cameras)


@pytest.mark.parametrize("trigger", ["free", "software"])
def test_unplugged_camera_is_reported_reopened_and_pairs_again(trigger: str) -> None:
    cameras = FakeCameras(("L", "R"))
    pair = GenICamCameraPair(genicam_rig(trigger=trigger), backend=cameras)
    pair.start()
    try:
        before = read_pairs(pair, 5)
        cameras.unplugged.add("R")
        assert wait_until(lambda: pair.stats.problem is not None, pair=pair)
        problem = pair.stats.problem
        assert "camera right (camera_rig.devices[1] = 'R')" in problem
        assert "reconnecting" in problem
        assert wait_until(lambda: "retrying" in (pair.stats.problem or ""), pair=pair)
        assert "no Fake camera has this serial (found: L)" in pair.stats.problem
        cameras.unplugged.clear()
        assert wait_until(lambda: pair.stats.problem is None, pair=pair)
        after = read_pairs(pair, 5)
    finally:
        pair.stop()
    assert len(before) == 5 and len(after) == 5
    assert_counts_increase(before + after)
    assert [c.serial for c in cameras.opened] == ["L", "R", "R"]
    assert all(c.closed for c in cameras.opened)  # the lost one too
    assert pair.stats.dropped > 0  # the left camera's frames had no partner meanwhile
    assert pair_threads() == []


def test_a_library_surprise_in_a_camera_thread_reopens_the_camera() -> None:
    cameras = FakeCameras(("L", "R"))
    pair = GenICamCameraPair(genicam_rig(), backend=cameras)
    pair.start()
    try:
        read_pairs(pair, 3)
        right = cameras.opened[1]

        def broken(timeout_s: float) -> Grab | None:
            raise TypeError("a binding returned the wrong type")

        right.grab = broken
        assert wait_until(lambda: len(cameras.opened) == 3, pair=pair)
        assert len(read_pairs(pair, 5)) == 5
    finally:
        pair.stop()
    assert right.closed and pair_threads() == []


def test_frames_of_another_size_are_a_problem_not_a_pair() -> None:
    cameras = FakeCameras(("L", "R"))
    cameras.image_size = (240, 320)
    pair = GenICamCameraPair(genicam_rig(), backend=cameras)
    pair.start()
    try:
        assert wait_until(lambda: pair.stats.problem is not None, pair=pair)
        assert "320×240 images, camera_rig.width/height say 640×480" in pair.stats.problem
        assert pair.stats.frames == 0
    finally:
        pair.stop()
    assert pair_threads() == []


# --- what to install ----------------------------------------------------------------------


def test_aravis_backend_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    from hardware.cameras import _aravis

    monkeypatch.setitem(sys.modules, "gi", None)  # PyGObject not installed
    with pytest.raises(CameraError, match=r"pip install 'juggler\[aravis\]'.*gir1\.2-aravis-0\.8"):
        GenICamCameraPair(genicam_rig(genicam_backend="aravis"))
    monkeypatch.undo()
    if _gi_importable():
        import gi

        def no_aravis(namespace: str, version: str) -> None:
            raise ValueError(f"Namespace {namespace} not available")

        monkeypatch.setattr(gi, "require_version", no_aravis)
        with pytest.raises(CameraError, match="apt install gir1.2-aravis-0.8"):
            _aravis.AravisBackend()


def test_harvesters_backend_names_the_producer_setting(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="needs camera_rig.genicam_cti_file"):
        HarvestersBackend(None)
    with pytest.raises(CameraError, match="genicam_cti_file = '.*nope.cti': no such file"):
        HarvestersBackend(tmp_path / "nope.cti")
    cti = tmp_path / "vendor.cti"
    cti.write_bytes(b"")
    try:
        import harvesters  # noqa: F401
    except ModuleNotFoundError:
        with pytest.raises(CameraError, match=r"pip install 'juggler\[genicam\]'"):
            HarvestersBackend(cti)
    settings = Settings().model_copy(
        update={"camera_rig": Settings().camera_rig.model_copy(update={"source": "genicam"})}
    )
    with pytest.raises(CameraError, match="genicam_cti_file"):
        open_camera_pair(settings)


# --- the Aravis backend against two emulated GigE Vision cameras --------------------------

RUNNER = Path(__file__).with_name("genicam_emulator.py")


def _gi_importable() -> bool:
    try:
        import gi  # noqa: F401
    except ModuleNotFoundError:
        return False
    return True


def _emulation_missing() -> str | None:
    if shutil.which("arv-fake-gv-camera-0.8") is None:
        return "no arv-fake-gv-camera-0.8 (apt install aravis-tools)"
    try:
        from hardware.cameras._aravis import AravisBackend

        AravisBackend()
    except CameraError as exc:
        return str(exc)
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs unshare (util-linux) and ip (iproute2)"
    probe = subprocess.run(["unshare", "--net", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"cannot make a private network namespace (unshare --net: {probe.stderr.strip()})"
    return None


@pytest.fixture(scope="module")
def emulated() -> dict:
    """One run of the emulated rig (``tests/genicam_emulator.py tests``), ~20 s."""
    missing = _emulation_missing()
    if missing is not None:
        message = f"EMULATED GENICAM CAMERAS NOT RUN: {missing}"
        if os.environ.get("REQUIRE_ARAVIS") == "1":
            pytest.fail(message + " and REQUIRE_ARAVIS=1")
        warnings.warn(message, stacklevel=1)
        pytest.skip(message)
    run = subprocess.run(
        ["unshare", "--net", sys.executable, str(RUNNER), "tests"],
        capture_output=True,
        text=True,
        timeout=180,
    )
    if run.returncode != 0:
        pytest.fail(f"the emulated rig failed (rc {run.returncode}):\n{run.stderr[-4000:]}")
    return json.loads(run.stdout.splitlines()[-1])


def _assert_increasing(result: dict) -> None:
    for cam in (0, 1):
        counts = [c[cam] for c in result["counters"]]
        assert all(b > a for a, b in zip(counts, counts[1:], strict=False)), counts
    t = result["t"]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))


def _assert_nothing_left(result: dict) -> None:
    assert result["threads_after"] == []
    before, after = result["native_threads"]  # Aravis' own threads included
    assert after <= before


def test_emulated_free_running_cameras_deliver_pairs(emulated: dict) -> None:
    free = emulated["free"]
    assert free["pairs"] == 20 and free["shapes"] == [[240, 320, 240, 320]]
    _assert_increasing(free)
    assert free["stats"]["problem"] is None and free["stats"]["desyncs"] == 0
    rate = (len(free["t"]) - 1) / (free["t"][-1] - free["t"][0])
    assert 20.0 < rate < 34.0  # AcquisitionFrameRate 30 (the emulator's default is 25)
    _assert_nothing_left(free)


def test_emulated_software_trigger_paces_both_cameras(emulated: dict) -> None:
    soft = emulated["software"]
    assert soft["pairs"] == 20
    _assert_increasing(soft)
    assert soft["stats"]["problem"] is None
    # triggered at 20 Hz; free-running the emulator would give 25 (it checks for triggers on
    # its 25 Hz tick, so single intervals are 40 or 80 ms)
    rate = (len(soft["t"]) - 1) / (soft["t"][-1] - soft["t"][0])
    assert 12.0 < rate < 22.5
    _assert_nothing_left(soft)


def test_emulated_absent_serial_lists_the_cameras_found(emulated: dict) -> None:
    error = emulated["absent"]["error"]
    assert "camera right (camera_rig.devices[1] = 'NO-SUCH-CAMERA')" in error
    assert "found: JUGGLER-L, JUGGLER-R" in error
    assert emulated["absent"]["threads_after"] == []


def test_emulated_hardware_trigger_without_a_signal_says_what_to_check(emulated: dict) -> None:
    """The emulator has no trigger input: configured for Line0, it sends nothing, and the
    pair says so (while the camera still answers: nothing to reconnect)."""
    stats = emulated["hardware"]["stats"]
    assert stats["frames"] == 0
    assert "is the trigger signal on Line0 (camera_rig.trigger_line) running?" in stats["problem"]
    assert "reconnecting" not in stats["problem"]
    assert emulated["hardware"]["threads_after"] == []


def test_emulated_camera_refuses_settings_it_cannot_take(emulated: dict) -> None:
    refused = emulated["refused"]
    assert refused["trigger_line"] == (
        "camera_rig.trigger_line = 'Line3': the camera's trigger sources are Line0, Software"
    )
    assert refused["width"].startswith("camera_rig.width = 4096: the camera takes ")


def test_emulated_camera_killed_is_reported_and_recovers_when_restarted(emulated: dict) -> None:
    unplug = emulated["unplug"]
    assert unplug["before"] == 10
    assert unplug["problem"] is not None
    assert "camera right (camera_rig.devices[1] = 'JUGGLER-R')" in unplug["problem"]
    after = unplug["after"]
    assert after["pairs"] == 5 and after["shapes"] == [[240, 320, 240, 320]]
    _assert_increasing(after)
    assert unplug["stats"]["problem"] is None
    _assert_nothing_left(unplug)
