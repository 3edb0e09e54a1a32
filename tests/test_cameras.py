"""Camera pairs: frames, pairing by trigger time, desync fault and recovery, the live
simulated pair's lifecycle, OpenCV replay of rendered videos. GenICam: test_cameras_genicam.py."""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.physics import FlightModel, propagate
from core.settings import Settings
from core.throws import sample_throw
from core.vision import StereoPipeline
from hardware.cameras import (
    CameraError,
    CameraImage,
    CameraPair,
    FramePairer,
    OpenCvCameraPair,
    SimulatedCameraPair,
    StereoFrame,
    open_camera_pair,
)

PERIOD = 1 / 60


def _img(value: int = 0) -> np.ndarray:
    return np.full((4, 4), value, np.uint8)


def test_stereo_frame_is_immutable() -> None:
    f = StereoFrame(0.0, 0, (_img(), _img()), (0, 0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.counter = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        f.left[0, 0] = 1


def test_pairer_pairs_by_time_whatever_the_arrival_order(rng: np.random.Generator) -> None:
    pairer = FramePairer(PERIOD)
    left = [CameraImage(0, k, k * PERIOD, _img(k)) for k in range(50)]
    right = [CameraImage(1, k + 7, k * PERIOD, _img(k)) for k in range(50)]
    # interleave the two in-order streams randomly, the right camera up to 3 frames late
    out, i, j = [], 0, 0
    while i < 50 or j < 50:
        take_left = j >= 50 or (i < 50 and (i <= j + int(rng.integers(0, 3))))
        if take_left:
            out += pairer.push(left[i])
            i += 1
        else:
            out += pairer.push(right[j])
            j += 1
    assert len(out) == 50
    assert all(f.left[0, 0] == f.right[0, 0] for f in out)
    assert [f.counters for f in out] == [(k, k + 7) for k in range(50)]
    assert pairer.desyncs == 0 and pairer.dropped == 0


def test_pairer_detects_a_missed_trigger_within_one_frame() -> None:
    pairer = FramePairer(PERIOD)
    for k in range(5):
        assert len(pairer.push(CameraImage(0, k, k * PERIOD, _img(k)))) == 0
        assert len(pairer.push(CameraImage(1, k, k * PERIOD, _img(k)))) == 1
    # the right camera misses trigger 5: its counter does not advance
    assert pairer.push(CameraImage(0, 5, 5 * PERIOD, _img(5))) == []
    assert pairer.push(CameraImage(0, 6, 6 * PERIOD, _img(6))) == []
    got = pairer.push(CameraImage(1, 5, 6 * PERIOD, _img(6)))  # its next frame is trigger 6
    assert len(got) == 1 and got[0].left[0, 0] == got[0].right[0, 0] == 6
    assert pairer.dropped == 1 and pairer.desyncs == 1
    assert len(pairer.push(CameraImage(0, 7, 7 * PERIOD, _img(7)))) == 0
    assert len(pairer.push(CameraImage(1, 6, 7 * PERIOD, _img(7)))) == 1  # re-locked
    assert pairer.desyncs == 1


def test_pairer_bounds_its_memory_when_one_camera_is_silent() -> None:
    pairer = FramePairer(PERIOD, max_pending=4)
    for k in range(100):
        pairer.push(CameraImage(0, k, k * PERIOD, _img()))
    assert pairer.dropped == 96
    with pytest.raises(ValueError, match="camera index"):
        pairer.push(CameraImage(2, 0, 0.0, _img()))


def _throw_states(settings: Settings, n: int, seed: int) -> list[np.ndarray]:
    model = FlightModel.from_settings(settings.ball, settings.air)
    state = sample_throw(np.random.default_rng(seed), model, np.array([0.5, 0.0]), 0.45).state
    out = []
    for _ in range(n):
        out.append(state.copy())
        state = propagate(state, PERIOD, model, h=PERIOD / 2)
    return out


def test_desync_fault_is_detected_recovered_and_never_triangulated_wrongly() -> None:
    settings = Settings()
    pair = SimulatedCameraPair(settings, np.random.default_rng(1))
    pipe = StereoPipeline(pair.rig, settings.camera_rig, settings.ball.radius_m)
    states = _throw_states(settings, 40, seed=2)
    frames: list[tuple[StereoFrame, np.ndarray]] = []
    for k, state in enumerate(states):
        if k in (10, 25):
            pair.inject("desync", camera=k % 2)
        for f in pair.capture(k * PERIOD, state):
            frames.append((f, states[int(round(f.t_trigger / PERIOD))]))
    stats = pair.stats
    assert stats.desyncs == 2 and stats.dropped == 2
    assert len(frames) == 38  # the two triggers with a missing image are the only losses
    for f, truth in frames:
        m = pipe.process(f.left, f.right, truth[:3])
        assert m is not None and np.linalg.norm(m.p_world - truth[:3]) < 5e-3


def test_arrival_order_pairing_would_have_been_wrong() -> None:
    """The same fault, paired naively by arrival: every later pair mixes two triggers."""
    settings = Settings()
    pair = SimulatedCameraPair(settings, np.random.default_rng(1))
    pipe = StereoPipeline(pair.rig, settings.camera_rig, settings.ball.radius_m)
    states = _throw_states(settings, 12, seed=2)
    lefts = [pair.render(k * PERIOD, s).left for k, s in enumerate(states)]
    rights = [pair.render(k * PERIOD, s).right for k, s in enumerate(states) if k != 5]
    errors = []
    for k, (a, b) in enumerate(zip(lefts, rights, strict=False)):
        m = pipe.process(a, b, None)
        errors.append(np.inf if m is None else np.linalg.norm(m.p_world - states[k][:3]))
    assert max(errors[:5]) < 5e-3
    assert min(errors[5:]) > 2e-2  # bad positions, or rejected; never right again


def test_random_drops_are_counted_and_pairs_stay_consistent() -> None:
    settings = Settings()
    rig_s = settings.camera_rig.model_copy(update={"drop_probability": 0.2})
    pair = SimulatedCameraPair(
        settings.model_copy(update={"camera_rig": rig_s}), np.random.default_rng(4)
    )
    n = 200
    frames = [f for k in range(n) for f in pair.capture(k * PERIOD, None)]
    stats = pair.stats
    assert 0 < len(frames) < n
    # unseen: losses before a camera's first frame (no counter yet) and the last trigger's
    # frame still waiting for its partner
    unseen = 2 * n - 2 * len(frames) - stats.dropped
    assert 0 <= unseen <= 3
    assert stats.desyncs == 0  # transport losses leave the counters in step
    assert all(f.counters[0] == f.counters[1] for f in frames)


def test_render_is_repeatable_per_seed() -> None:
    settings = Settings()
    state = np.array([1.0, 0.0, 1.0, -3.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    a = SimulatedCameraPair(settings, np.random.default_rng(9)).render(0.5, state)
    b = SimulatedCameraPair(settings, np.random.default_rng(9)).render(0.5, state)
    assert a.counter == 30 and a.counters == (30, 30)
    np.testing.assert_array_equal(a.left, b.left)
    assert a.left.dtype == np.uint8 and a.left.shape == (480, 640)
    noise = a.left[:100, :100].astype(float)
    assert noise.std() == pytest.approx(settings.camera_rig.noise_dn, rel=0.3)


def test_live_simulated_pair_lifecycle() -> None:
    settings = Settings()
    ball = np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    before = set(threading.enumerate())
    pair = open_camera_pair(settings, ball_at=lambda t: ball)
    assert isinstance(pair, CameraPair)
    pair.start()
    try:
        got = [pair.read(1.0) for _ in range(6)]
        assert all(f is not None for f in got)
        times = [f.t_trigger for f in got if f is not None]
        assert all(b > a for a, b in zip(times, times[1:], strict=False))
        pair.inject("desync")
        time.sleep(0.2)
        assert pair.stats.desyncs == 1
        assert pair.stats.frames >= 6 and pair.stats.fps > 0.0
    finally:
        pair.stop()
    assert set(threading.enumerate()) <= before
    with pytest.raises(ValueError, match="unknown camera fault"):
        pair.inject("melt")


def test_live_pair_survives_a_failing_world() -> None:
    calls = []

    def ball_at(t: float):
        calls.append(t)
        if len(calls) % 2:
            raise RuntimeError("world broke")
        return None

    pair = SimulatedCameraPair(Settings(), np.random.default_rng(0), ball_at=ball_at)
    pair.start()
    try:
        assert pair.read(1.0) is not None  # every other trigger still delivers
        assert pair.read(1.0) is not None
    finally:
        pair.stop()


def test_one_shot_transport_drop_is_counted_without_desync() -> None:
    pair = SimulatedCameraPair(Settings(), np.random.default_rng(0))
    for k in range(5):
        pair.capture(k * PERIOD, None)
    pair.inject("drop", camera=1)
    got = [f for k in range(5, 10) for f in pair.capture(k * PERIOD, None)]
    stats = pair.stats
    assert len(got) == 4 and stats.dropped == 2 and stats.desyncs == 0


def _write_video(path: Path, images: list[np.ndarray], fps: float) -> None:
    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (640, 480), isColor=False
    )
    assert writer.isOpened()
    for img in images:
        writer.write(img)
    writer.release()


def test_opencv_pair_replays_rendered_videos(tmp_path: Path) -> None:
    settings = Settings()
    pair = SimulatedCameraPair(settings, np.random.default_rng(5))
    states = _throw_states(settings, 30, seed=6)
    frames = [pair.render(k * PERIOD, s) for k, s in enumerate(states)]
    _write_video(tmp_path / "left.avi", [f.left for f in frames], 60.0)
    _write_video(tmp_path / "right.avi", [f.right for f in frames], 60.0)
    before = set(threading.enumerate())
    video = OpenCvCameraPair((str(tmp_path / "left.avi"), str(tmp_path / "right.avi")), 60.0)
    video.start()
    pipe = StereoPipeline(pair.rig, settings.camera_rig, settings.ball.radius_m)
    replayed = []
    try:
        while (f := video.read(2.0)) is not None:
            replayed.append(f)
    finally:
        video.stop()
    assert video.finished and video.error is None
    assert set(threading.enumerate()) <= before
    assert len(replayed) == 30 and video.stats.frames == 30
    for k, f in enumerate(replayed):
        np.testing.assert_array_equal(f.left, frames[k].left)  # FFV1 is lossless
        assert f.t_trigger == pytest.approx(k * PERIOD, abs=1e-3)
        m = pipe.process(f.left, f.right, None)
        assert m is not None and np.linalg.norm(m.p_world - states[k][:3]) < 5e-3


def test_opencv_pair_rejects_bad_sources(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="no such video file"):
        OpenCvCameraPair((str(tmp_path / "nope.avi"), str(tmp_path / "nope2.avi")), 60.0).start()
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video at all")
    with pytest.raises(CameraError, match="cannot open"):
        OpenCvCameraPair((str(junk), str(junk)), 60.0).start()


def test_to_mono8_converts_or_refuses() -> None:
    from hardware.cameras import to_mono8

    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 200  # red
    assert to_mono8(bgr).shape == (4, 5) and 50 < int(to_mono8(bgr)[0, 0]) < 70
    assert to_mono8(np.zeros((4, 5, 1), np.uint8)).shape == (4, 5)
    with pytest.raises(CameraError, match="8-bit"):
        to_mono8(np.zeros((4, 5), np.uint16))
    with pytest.raises(CameraError, match="shape"):
        to_mono8(np.zeros((4, 5, 2), np.uint8))


# --- the renderer against the image's specification ---------------------------------------

EDGE_PX = 1.2  # the soft edge's width, px


class _SpecRenderer:
    """The rendered image as specified, in plain numpy over the whole frame: every layer
    (visible distractor, the ball) is a float32 image of DN above the background, ``acc``
    their pixelwise max, and ``out = uint8(clip(acc + bg + noise, 0, 255) + 0.5)`` in
    float32, ``noise`` a crop at a random offset of a float32 bank drawn first. Random
    draws per frame: one uniform per distractor (shown if ≥ its flicker), the bank, the
    offset (x, y)."""

    def __init__(self, camera, rng, noise_dn, background_dn, ball_level_dn, distractors):
        self.camera, self.rng, self.distractors = camera, rng, distractors
        self.bg, self.level = float(background_dn), float(ball_level_dn)
        h, w = camera.height, camera.width
        self.noise = rng.normal(0.0, noise_dn, size=(4, h + 64, w + 64)).astype(np.float32)
        self.X = np.arange(w, dtype=np.float64)[None, :]
        self.Y = np.arange(h, dtype=np.float64)[:, None]

    def distractor_layer(self, d) -> np.ndarray:
        dx, dy = self.X - d.centre_px[0], self.Y - d.centre_px[1]
        c, s = np.cos(d.angle_rad), np.sin(d.angle_rad)
        u, v = c * dx + s * dy, -s * dx + c * dy
        if d.kind == "glint":
            dist = np.hypot(dx, dy) - d.size_px
        elif d.kind == "streak":
            dist = np.maximum(np.abs(u) - 0.5 * d.size_px, np.abs(v) - 0.7)
        else:  # wedge: apex at +u, base at -u
            r = d.size_px
            dist = np.maximum(-u - 0.5 * r, np.abs(v) - 0.5 * (0.5 * r - u))
        return (d.level_dn * np.clip(0.5 - dist / EDGE_PX, 0.0, 1.0)).astype(np.float32)

    def ball_layer(self, samples, radius_m) -> np.ndarray | None:
        cam = self.camera
        if samples is None or len(samples) == 0 or np.any(cam.to_cam(samples)[:, 2] <= 0.05):
            return None
        R = cam.T_world_cam[:3, :3]
        centres = cam.project(samples)  # radius through the lens model: mean of two edges
        radii = 0.5 * (
            np.linalg.norm(cam.project(samples + radius_m * R[:, 0]) - centres, axis=1)
            + np.linalg.norm(cam.project(samples + radius_m * R[:, 1]) - centres, axis=1)
        )
        if not np.all(np.isfinite(centres)):
            return None
        cover = np.zeros((cam.height, cam.width))
        for (cx, cy), r in zip(centres, radii, strict=True):
            cover += np.clip(0.5 + (r - np.hypot(self.X - cx, self.Y - cy)) / EDGE_PX, 0.0, 1.0)
        return (cover * ((self.level - self.bg) / len(centres))).astype(np.float32)

    def render(self, samples, radius_m) -> np.ndarray:
        h, w = self.camera.height, self.camera.width
        acc = np.zeros((h, w), np.float32)
        for d in self.distractors:
            if self.rng.random() >= d.flicker:
                acc = np.maximum(acc, self.distractor_layer(d))
        ball = self.ball_layer(samples, radius_m)
        if ball is not None:
            acc = np.maximum(acc, ball)
        k = int(self.rng.integers(4))
        ox, oy = (int(v) for v in self.rng.integers(0, 64, size=2))
        img = acc + np.float32(self.bg) + self.noise[k, oy : oy + h, ox : ox + w]
        return (np.clip(img, 0.0, 255.0) + 0.5).astype(np.uint8)


def _samples_at(cam, px: tuple[float, float], depth_m: float, smear_px: float, k: int):
    """(k, 3) world centres at ``depth_m`` along the ray of pixel ``px``, spread over about
    ``smear_px`` along the image's diagonal."""
    c, d = cam.rays_world(np.array([px]))
    centre = c + depth_m * d[0]
    step = (cam.T_world_cam[:3, 0] + cam.T_world_cam[:3, 1]) * depth_m / cam.K[0, 0]
    return centre + np.linspace(-0.5, 0.5, k)[:, None] * smear_px / np.sqrt(2) * step


def _spec_scenes(cam) -> list[tuple[str, np.ndarray | None]]:
    behind = _samples_at(cam, (320.0, 240.0), 1.5, 6.0, 4)
    behind[-1] = cam.T_world_cam[:3, 3] + 0.03 * cam.T_world_cam[:3, 2]  # 3 cm ahead
    return [
        ("middle", _samples_at(cam, (321.3, 237.8), 2.0, 4.0, 5)),
        ("still", _samples_at(cam, (200.6, 300.2), 1.4, 0.0, 1)),
        ("fast smear", _samples_at(cam, (400.2, 150.7), 1.8, 14.0, 24)),
        ("close", _samples_at(cam, (300.0, 260.0), 0.25, 3.0, 3)),
        ("left edge", _samples_at(cam, (1.5, 200.4), 2.0, 6.0, 6)),
        ("corner", _samples_at(cam, (637.2, 478.6), 1.6, 5.0, 4)),
        ("outside", _samples_at(cam, (-60.0, 240.0), 2.0, 3.0, 3)),
        ("absent", None),
        ("no samples", np.zeros((0, 3))),
        ("behind", behind),
        ("middle again", _samples_at(cam, (100.1, 80.9), 3.0, 2.0, 3)),
    ]


@pytest.mark.parametrize("distractors", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_renderer_draws_the_specified_image_to_the_bit(seed: int, distractors: bool) -> None:
    from hardware.cameras import CameraRenderer, make_distractors

    settings = Settings()
    rs = settings.camera_rig
    cam = SimulatedCameraPair(settings, np.random.default_rng(0)).rig.cameras[seed % 2]
    made = []
    for cls in (CameraRenderer, _SpecRenderer):
        rng = np.random.default_rng(seed)
        ds = make_distractors(rng, cam.width, cam.height) if distractors else ()
        made.append(cls(cam, rng, rs.noise_dn, rs.background_dn, rs.ball_level_dn, ds))
    fast, spec = made
    for name, samples in _spec_scenes(cam):
        got = fast.render(samples, settings.ball.radius_m)
        want = spec.render(samples, settings.ball.radius_m)
        assert got.dtype == np.uint8 and got.shape == (cam.height, cam.width)
        diff = np.count_nonzero(got != want)
        assert diff == 0, f"{name}: {diff} pixels differ from the specification"
        lit = np.count_nonzero(want > 60)
        if name in ("middle", "still", "fast smear", "close", "left edge", "corner"):
            assert lit > 10, name  # the scene does show a ball
    assert fast.rng.random() == spec.rng.random()  # the same random draws, in order


def test_renderer_ball_pixels_are_those_of_the_lens_model() -> None:
    from hardware.cameras import CameraRenderer
    from hardware.cameras._render import _ball_pixels

    settings = Settings()
    cam = SimulatedCameraPair(settings, np.random.default_rng(0)).rig.left
    renderer = CameraRenderer(cam, np.random.default_rng(0), 2.0, 12.0, 230.0)
    R = cam.T_world_cam[:3, :3]
    for name, samples in _spec_scenes(cam)[:7]:
        want_c, want_r = renderer.ball_samples_px(samples, 0.02)
        got_c, got_r = np.empty((len(samples), 2)), np.empty(len(samples))
        _ball_pixels(
            cam.to_cam(samples),
            cam.to_cam(samples + 0.02 * R[:, 0]),
            cam.to_cam(samples + 0.02 * R[:, 1]),
            cam.K,
            cam.dist,
            got_c,
            got_r,
        )
        np.testing.assert_array_equal(got_c, want_c, err_msg=name)
        np.testing.assert_array_equal(got_r, want_r, err_msg=name)
